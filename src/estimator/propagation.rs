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
//!
//! What was not followed may have been motion: a turn that stops between
//! two ATTITUDEs leaves the trapezoid off by more than its bound (a copter's
//! snap turn, ATTITUDE at 5 Hz). Until the fusion's offset has taken the
//! magnetometer's word for it, that is an error of the track. The fusion's
//! offset takes in a step of the track over its τ, so what is left of the
//! parts not followed is their sum, each decayed `e^(−Δt/τ)`; its square is
//! the track's variance. Summed with their signs: an ATTITUDE's own noise,
//! not followed, telescopes to the last message's, not a walk.
//!
//! Without GPS, though, the autopilot may be fusing our heading: then its
//! yaw follows what we sent, and any part of its increments we follow feeds
//! our own corrections back into the track we correct (a loop whose gain the
//! check's bound sets, largest while the turn rate changes). [`BaseTrack`]
//! therefore carries the yaw with the gyro alone from the moment GPS stops
//! being healthy ([`crate::estimator::gyro_yaw`], its bias learned while GPS
//! was good), anchored to the propagated yaw then so that the track is
//! continuous, and hands back to ATTITUDE, again continuously, once GPS is
//! healthy.

use crate::estimator::angle;
use crate::estimator::gyro_yaw::YawAt;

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
    /// The fusion's time constant, s: how long an error of the track lasts.
    tau_s: f64,
    /// Σ of what was not followed, each decayed over τ to `unfollowed_t_s`, rad.
    unfollowed_rad: f64,
    unfollowed_t_s: f64,
}

impl YawPropagation {
    /// The time constant of the fusion the track carries, s.
    pub fn set_tau_s(&mut self, tau_s: f64) {
        self.tau_s = tau_s;
    }

    /// The variance at `t_s` of what the track did not follow of ATTITUDE's
    /// increments, as far as the fusion still holds it, rad².
    pub fn unfollowed_variance_rad2(&self, t_s: f64) -> f64 {
        self.unfollowed_at(t_s).powi(2)
    }

    /// What the fusion still holds at `t_s` of the parts not followed, rad.
    fn unfollowed_at(&self, t_s: f64) -> f64 {
        let dt = (t_s - self.unfollowed_t_s).max(0.0);
        if self.tau_s > 0.0 {
            self.unfollowed_rad * (-dt / self.tau_s).exp()
        } else {
            0.0
        }
    }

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
            self.unfollowed_rad = self.unfollowed_at(t_s) + unexplained - followed;
            self.unfollowed_t_s = self.unfollowed_t_s.max(t_s);
        }
    }

    /// The propagated yaw when ATTITUDE's is `attitude_yaw_rad`.
    pub fn yaw(&self, attitude_yaw_rad: f64) -> f64 {
        angle::wrap_pi(attitude_yaw_rad + self.d_rad)
    }

    /// Makes the propagated yaw `yaw_rad` where ATTITUDE's is `attitude_yaw_rad`:
    /// what was not followed before is not in it.
    pub fn rebase(&mut self, attitude_yaw_rad: f64, yaw_rad: f64) {
        let d = angle::diff(yaw_rad, attitude_yaw_rad);
        if d.is_finite() {
            self.d_rad = d;
            self.unfollowed_rad = 0.0;
        }
    }
}

/// Anchors older than this are moved up (to a time the gyro's history still
/// holds, a little before the newest).
const REANCHOR_AFTER_S: f64 = 20.0;
const REANCHOR_LAG_S: f64 = 5.0;

/// The yaw the fused heading is carried with: the propagated ATTITUDE yaw
/// while GPS is healthy, the gyro's from the moment it is not.
#[derive(Debug, Clone, Default)]
pub struct BaseTrack {
    pub propagation: YawPropagation,
    /// The gyro's starting point while it carries the track.
    anchor: Option<YawAt>,
}

impl BaseTrack {
    /// A track carried for a fusion of time constant `tau_s`.
    pub fn new(tau_s: f64) -> Self {
        let mut b = Self::default();
        b.set_tau_s(tau_s);
        b
    }

    pub fn set_tau_s(&mut self, tau_s: f64) {
        self.propagation.set_tau_s(tau_s);
    }

    /// Whether the gyro carries the track.
    pub fn on_gyro(&self) -> bool {
        self.anchor.is_some()
    }

    /// The track at `t_s` when ATTITUDE's yaw there is `attitude_yaw_rad`;
    /// `carry` is the gyro's (see [`crate::estimator::gyro_yaw::GyroYaw::carry`]).
    /// Where the gyro does not reach, the propagated ATTITUDE yaw.
    pub fn yaw(
        &self,
        t_s: f64,
        attitude_yaw_rad: f64,
        carry: impl Fn(YawAt, f64) -> Option<YawAt>,
    ) -> f64 {
        self.yaw_by(t_s, attitude_yaw_rad, carry).0
    }

    /// [`Self::yaw`], and whether the gyro carried it (it may not reach `t_s`).
    pub fn yaw_by(
        &self,
        t_s: f64,
        attitude_yaw_rad: f64,
        carry: impl Fn(YawAt, f64) -> Option<YawAt>,
    ) -> (f64, bool) {
        self.anchor.and_then(|a| carry(a, t_s)).map_or_else(
            || (self.propagation.yaw(attitude_yaw_rad), false),
            |y| (y.yaw_rad, true),
        )
    }

    /// GPS stopped being healthy: from `t_s` (ATTITUDE's yaw then
    /// `attitude_yaw_rad`) the gyro carries the track.
    pub fn to_gyro(&mut self, t_s: f64, attitude_yaw_rad: f64) {
        if self.anchor.is_none() && t_s.is_finite() {
            self.anchor = Some(YawAt {
                t_s,
                yaw_rad: self.propagation.yaw(attitude_yaw_rad),
                variance_rad2: 0.0,
            });
        }
    }

    /// GPS is healthy again: ATTITUDE carries the track from where the gyro left it.
    pub fn to_attitude(
        &mut self,
        t_s: f64,
        attitude_yaw_rad: f64,
        carry: impl Fn(YawAt, f64) -> Option<YawAt>,
    ) {
        // Where the gyro did not reach, the propagated yaw carried the track
        // and stays as it is.
        if let Some(y) = self.anchor.take().and_then(|a| carry(a, t_s)) {
            self.propagation.rebase(attitude_yaw_rad, y.yaw_rad);
        }
    }

    /// Keeps the anchor within the gyro's history through a long outage.
    pub fn maintain(&mut self, now_s: f64, carry: impl Fn(YawAt, f64) -> Option<YawAt>) {
        let Some(a) = self.anchor else { return };
        if now_s - a.t_s > REANCHOR_AFTER_S {
            if let Some(moved) = carry(a, now_s - REANCHOR_LAG_S) {
                self.anchor = Some(moved);
            }
        }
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
    fn given_a_turn_that_stops_between_two_attitudes_when_not_followed_then_the_track_says_how_unsure_it_is(
    ) {
        let mut p = YawPropagation::default();
        p.set_tau_s(10.0);
        // At rest, then 20° further 0.2 s later and at rest again: the rates
        // at both ends explain nothing, the turn is not followed.
        p.on_attitude(0.0, 0.0, 0.0, Check::Bounded);
        p.on_attitude(0.2, deg(20.0), 0.0, Check::Bounded);
        assert!((p.yaw(deg(20.0)) - 0.0).abs() < 1e-12);
        let v = p.unfollowed_variance_rad2(0.2);
        assert!((v - deg(20.0).powi(2)).abs() < 1e-12, "{v}");
        // The fusion forgets the track's error as its offset does.
        let later = p.unfollowed_variance_rad2(10.2);
        assert!((later / v - (-2.0f64).exp()).abs() < 1e-9);
        // Increments the rates explain add nothing.
        p.on_attitude(0.3, deg(21.0), deg(10.0), Check::Bounded);
        p.on_attitude(0.4, deg(22.0), deg(10.0), Check::Bounded);
        let kept = p.unfollowed_variance_rad2(0.4);
        assert!(kept <= v && kept > 0.9 * v, "{kept} vs {v}");
        // An ATTITUDE's own noise, not followed, is not a walk: it leaves
        // the last message's noise, not the sum of their squares.
        let mut n = YawPropagation::default();
        n.set_tau_s(10.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(5);
        let mut noise = 0.0;
        for k in 0..200 {
            noise = deg(0.1) * rng.normal();
            n.on_attitude(f64::from(k) * 0.05, noise, 0.0, Check::Bounded);
        }
        let left = n.unfollowed_variance_rad2(9.95).sqrt();
        assert!(left < deg(0.5), "{}°", left.to_degrees());
        assert!((angle::diff(n.yaw(noise), 0.0)).abs() < deg(0.5));
        // Followed as they are, nothing is left out.
        let mut f = YawPropagation::default();
        f.set_tau_s(10.0);
        f.on_attitude(0.0, 0.0, 0.0, Check::Follow);
        f.on_attitude(0.2, deg(20.0), 0.0, Check::Follow);
        assert_eq!(f.unfollowed_variance_rad2(0.2), 0.0);
    }

    #[test]
    fn a_gap_or_a_rate_no_gyro_gives_carries_the_attitude_as_it_is() {
        let mut p = YawPropagation::default();
        p.on_attitude(0.0, 0.0, 0.0, Check::Gyro);
        p.on_attitude(2.0, deg(10.0), 0.0, Check::Gyro);
        p.on_attitude(2.1, deg(20.0), f64::NAN, Check::Gyro);
        assert_eq!(p.yaw(deg(20.0)), deg(20.0));
    }

    /// A gyro that turns at 1°/s from t = 0: the increment between two times.
    fn gyro(a: YawAt, t: f64) -> Option<YawAt> {
        Some(YawAt {
            t_s: t,
            yaw_rad: angle::wrap_pi(a.yaw_rad + deg(1.0) * (t - a.t_s)),
            variance_rad2: a.variance_rad2,
        })
    }

    #[test]
    fn given_gps_lost_when_attitude_follows_what_we_send_then_the_track_ignores_it() {
        let mut b = BaseTrack::default();
        b.propagation
            .on_attitude(0.0, deg(10.0), deg(1.0), Check::Follow);
        b.to_gyro(0.0, deg(10.0));
        assert!(b.on_gyro());
        // ATTITUDE wanders 5° off the motion: the track moves with the gyro only.
        for k in 1..=100 {
            let t = f64::from(k) * 0.1;
            let att = deg(10.0 + t + 0.5 * t);
            b.propagation.on_attitude(t, att, deg(1.0), Check::Bounded);
            assert!(angle::diff(b.yaw(t, att, gyro), deg(10.0 + t)).abs() < 1e-9);
        }
        // Back on ATTITUDE, continuous at the hand-over.
        let att = deg(25.0);
        let before = b.yaw(10.0, att, gyro);
        b.to_attitude(10.0, att, gyro);
        assert!(!b.on_gyro());
        assert!(angle::diff(b.yaw(10.0, att, gyro), before).abs() < 1e-12);
    }

    #[test]
    fn given_a_long_outage_when_maintained_then_the_anchor_moves_up_without_a_step() {
        let mut b = BaseTrack::default();
        b.to_gyro(0.0, 0.0);
        let before = b.yaw(100.0, 0.0, gyro);
        b.maintain(100.0, gyro);
        assert!(angle::diff(b.yaw(100.0, 0.0, gyro), before).abs() < 1e-12);
        assert_eq!(b.yaw(100.0, 0.0, |_, _| None), 0.0, "no gyro: ATTITUDE");
    }
}
