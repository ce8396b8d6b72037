//! The yaw the fused heading is carried with between magnetometer samples.
//!
//! While GPS is healthy that is ATTITUDE.yaw itself: the autopilot's yaw is
//! then the GPS-aided reference the model trains on. Without GPS the
//! autopilot's yaw is no longer held: its EKF pulls it towards whatever
//! still aids it (an uncalibrated compass, or nothing, so that its gyro bias
//! walks), and when GPS returns it swings back. Those corrections are not
//! motion. The gyro measures motion: between two ATTITUDEs it explains the
//! yaw increment `½ (ψ̇₀ + ψ̇₁) Δt` (the yaw angle's rate from `yawspeed` and
//! `pitchspeed` at that roll and pitch). How far the trapezoid can be off is
//! bounded by how much the rate changed, `|ψ̇₁ − ψ̇₀| Δt`; the part of
//! ATTITUDE's increment beyond that bound is the estimator's correction, and
//! is not followed.
//!
//! When GPS comes back the autopilot swings its yaw back onto it within
//! seconds, however the vehicle moves: until GPS is trusted again the yaw
//! is carried with the gyro alone.
//!
//! The propagated yaw is `ψ_att + d`: `d` gathers what was not followed. It
//! is constant while GPS is healthy (but for a jump of the autopilot's yaw,
//! a reset, which is checked too), so the fusion's offset to it is learned
//! as before.

use crate::estimator::angle;

/// Increments over longer gaps carry ATTITUDE's yaw as it is: the rate may
/// have changed in between, nothing bounds the gyro's error.
const MAX_DT_S: f64 = 1.0;

/// How far ATTITUDE's yaw increments are followed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Check {
    /// As they are (GPS is healthy: ATTITUDE is the reference).
    Follow,
    /// Up to what the gyro explains and the trapezoid's bound.
    Bounded,
    /// The gyro's trapezoid alone.
    Gyro,
}

#[derive(Debug, Clone, Default)]
pub struct YawPropagation {
    /// The previous ATTITUDE: time, yaw, yaw angle rate.
    last: Option<(f64, f64, f64)>,
    /// Propagated yaw minus ATTITUDE.yaw, rad.
    d_rad: f64,
}

impl YawPropagation {
    /// An ATTITUDE at `t_s` with `yaw` and the yaw angle's rate `rate`,
    /// its increment followed as `check` says.
    pub fn on_attitude(&mut self, t_s: f64, yaw: f64, rate: f64, check: Check) {
        let last = self.last.replace((t_s, yaw, rate));
        let Some((t0, yaw0, rate0)) = last else {
            return;
        };
        let dt = t_s - t0;
        if !(check != Check::Follow
            && dt > 0.0
            && dt <= MAX_DT_S
            && rate.is_finite()
            && rate0.is_finite())
        {
            return;
        }
        let explained = 0.5 * (rate0 + rate) * dt;
        let unexplained = angle::diff(angle::diff(yaw, yaw0), explained);
        let bound = match check {
            Check::Gyro => 0.0,
            _ => (rate - rate0).abs() * dt,
        };
        let followed = unexplained.clamp(-bound, bound);
        if followed.is_finite() {
            self.d_rad = angle::wrap_pi(self.d_rad + followed - unexplained);
        }
    }

    /// The propagated yaw when ATTITUDE's is `attitude_yaw_rad`.
    pub fn yaw(&self, attitude_yaw_rad: f64) -> f64 {
        angle::wrap_pi(attitude_yaw_rad + self.d_rad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    /// A vehicle whose yaw is `truth(t)` and yaw rate `rate(t)`, ATTITUDE
    /// at 10 Hz for 60 s, its yaw off the motion by `correction(t)`: the
    /// propagated yaw's error against the motion at the end.
    fn run(
        check: Check,
        truth: impl Fn(f64) -> f64,
        rate: impl Fn(f64) -> f64,
        correction: impl Fn(f64) -> f64,
    ) -> f64 {
        let mut p = YawPropagation::default();
        let mut err = 0.0;
        for k in 0..=600 {
            let t = k as f64 * 0.1;
            let att = angle::wrap_pi(truth(t) + correction(t));
            p.on_attitude(t, att, rate(t), check);
            err = angle::diff(p.yaw(att), angle::wrap_pi(truth(t)));
        }
        err
    }

    #[test]
    fn without_gps_the_estimators_slow_pull_is_not_followed() {
        // Turning at 3°/s; 0.08°/s of drift for 60 s: 4.8° in ATTITUDE, none in the gyro.
        let (truth, rate) = (|t: f64| deg(3.0) * t, |_| deg(3.0));
        let drift = |t: f64| deg(0.08) * t;
        assert!(run(Check::Bounded, truth, rate, drift).abs() < deg(0.01));
        assert!((run(Check::Follow, truth, rate, drift) - deg(4.8)).abs() < deg(0.01));
    }

    #[test]
    fn where_the_rate_changes_the_attitudes_increments_are_followed() {
        // A copter yawing back and forth by ±90°, its rate changing by up to
        // 9°/s between samples: the trapezoid's errors add up, ATTITUDE
        // (integrated by the autopilot at its own rate) is believed instead.
        let (truth, rate) = (|t: f64| -deg(90.0) * t.cos(), |t: f64| deg(90.0) * t.sin());
        let mut gyro = 0.0;
        for k in 0..600 {
            let (t0, t1) = (k as f64 * 0.1, (k + 1) as f64 * 0.1);
            gyro += 0.5 * (rate(t0) + rate(t1)) * 0.1;
        }
        let gyro_err = angle::diff(gyro - deg(90.0), truth(60.0));
        assert!(gyro_err.abs() > deg(0.1), "{}", gyro_err.to_degrees());
        let e = run(Check::Bounded, truth, rate, |_| 0.0);
        assert!(e.abs() < deg(0.01), "{}", e.to_degrees());
    }

    #[test]
    fn a_gap_or_a_rate_no_gyro_gives_carries_the_attitude_as_it_is() {
        let mut p = YawPropagation::default();
        p.on_attitude(0.0, 0.0, 0.0, Check::Gyro);
        p.on_attitude(2.0, deg(10.0), 0.0, Check::Gyro);
        p.on_attitude(2.1, deg(20.0), f64::NAN, Check::Gyro);
        assert_eq!(p.yaw(deg(20.0)), deg(20.0));
    }
}
