//! Whether the autopilot's yaw is fit to train on: jumps of ATTITUDE's yaw
//! that its own rates do not explain ([`ReferenceGuard`]), and GPS positions
//! that jump further than the vehicle could have gone ([`PositionGuard`]),
//! after which the GPS-aided yaw is not trusted for a while.

use std::collections::VecDeque;

use crate::estimator::angle;
use crate::estimator::heading;

/// Judges ATTITUDE's yaw as a training reference. A yaw increment between two
/// ATTITUDEs that the autopilot's own rates (the yaw angle's rate from
/// `yawspeed` and `pitchspeed` at that roll and pitch, integrated by the
/// trapezoid rule) do not explain is a jump of the reference, not of the
/// vehicle: a glitch, or a reset of the autopilot's yaw. The time around it
/// is suspect (no training). A jump that is not undone is a lasting step; a
/// ready model's predictions (the magnetometer's view) then decide whether
/// the step is followed (the autopilot corrected its yaw towards the
/// magnetometer) or taken out of the reference from then on (it did not: the
/// vehicle did not turn, the gyro and the magnetometer agree on that).
#[derive(Debug, Clone, Default)]
pub struct ReferenceGuard {
    /// The previous ATTITUDE: core time, yaw, yaw rate.
    last: Option<(f64, f64, f64)>,
    /// Core-time windows (from, to) around jumps: no training inside.
    suspect: VecDeque<(f64, f64)>,
    /// Steps taken out of ATTITUDE.yaw before it is trained on, rad.
    correction_rad: f64,
    /// A lasting step being judged.
    judging: Option<StepJudgement>,
}

#[derive(Debug, Clone, Copy)]
struct StepJudgement {
    step_rad: f64,
    votes: u32,
    /// Squared disagreement of the model with the reference with the step
    /// followed, and with it taken out.
    se_follow: f64,
    se_ignore: f64,
}

impl ReferenceGuard {
    /// Increments over longer gaps are not judged: the rate may have changed.
    const MAX_DT_S: f64 = 1.0;
    /// Unexplained yaw allowed: this, plus half the increment the rate explains.
    const TOLERANCE_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;
    /// Magnetometer samples a lasting step is judged on.
    pub const VOTES: u32 = 20;
    const MAX_WINDOWS: usize = 16;

    /// An ATTITUDE at core time `t_s`: the unexplained part of its yaw
    /// increment when that is a jump. `hold_s` extends the suspect time past
    /// it (samples may use an attitude up to that old).
    pub fn on_attitude(&mut self, t_s: f64, yaw: f64, rate: f64, hold_s: f64) -> Option<f64> {
        let last = self.last.replace((t_s, yaw, rate));
        let (t0, yaw0, rate0) = last?;
        let dt = t_s - t0;
        if !(dt > 0.0 && dt <= Self::MAX_DT_S && rate.is_finite() && rate0.is_finite()) {
            return None;
        }
        let explained = 0.5 * (rate + rate0) * dt;
        let unexplained = angle::diff(angle::diff(yaw, yaw0), explained);
        if unexplained.abs() <= Self::TOLERANCE_RAD + 0.5 * explained.abs() {
            return None;
        }
        if self.suspect.len() == Self::MAX_WINDOWS {
            self.suspect.pop_front();
        }
        self.suspect.push_back((t0, t_s + hold_s));
        Some(unexplained)
    }

    /// A jump of `step` rad: judged while `ready` (there is a model to judge
    /// with), else followed at once. A jump that undoes the one being judged
    /// (a glitch) ends the judgement.
    pub fn on_jump(&mut self, step: f64, ready: bool) {
        let pending = self.judging.map_or(0.0, |j| j.step_rad);
        let total = angle::wrap_pi(pending + step);
        self.judging = (ready && total.abs() > Self::TOLERANCE_RAD).then_some(StepJudgement {
            step_rad: total,
            votes: 0,
            se_follow: 0.0,
            se_ignore: 0.0,
        });
    }

    /// Whether `t_s` lies in the time around a jump (windows a minute old are dropped).
    pub fn suspect(&mut self, t_s: f64) -> bool {
        while self.suspect.front().is_some_and(|w| w.1 < t_s - 60.0) {
            self.suspect.pop_front();
        }
        self.suspect.iter().any(|&(a, b)| t_s > a && t_s <= b)
    }

    /// The reference to train on for a sample at `t_s` whose attitude yaw is
    /// `yaw` and whose prediction (before training) is `predicted`; `None`
    /// while the reference is suspect or a step is being judged. A finished
    /// judgement is returned as `(step, followed)`.
    pub fn reference(
        &mut self,
        t_s: f64,
        yaw: f64,
        predicted: f64,
    ) -> (Option<f64>, Option<(f64, bool)>) {
        if self.suspect(t_s) {
            return (None, None);
        }
        let Some(mut j) = self.judging else {
            return (Some(angle::wrap_pi(yaw - self.correction_rad)), None);
        };
        if predicted.is_finite() {
            let follow = angle::diff(yaw - self.correction_rad, predicted);
            let ignore = angle::diff(yaw - self.correction_rad - j.step_rad, predicted);
            j.se_follow += follow * follow;
            j.se_ignore += ignore * ignore;
            j.votes += 1;
        }
        if j.votes < Self::VOTES {
            self.judging = Some(j);
            return (None, None);
        }
        self.judging = None;
        let followed = j.se_follow <= j.se_ignore;
        if !followed {
            self.correction_rad = angle::wrap_pi(self.correction_rad + j.step_rad);
        }
        (None, Some((j.step_rad, followed)))
    }
}

/// The last position report: core time, latitude, longitude (degrees).
#[derive(Debug, Clone, Copy)]
struct Fix {
    t_s: f64,
    lat_deg: f64,
    lon_deg: f64,
}

/// Fastest a vehicle is taken to move between position reports (a fast
/// fixed-wing), and what two reports of one place may differ by (GPS noise,
/// the EKF's position against the receiver's).
const MAX_SPEED_M_S: f64 = 150.0;
const POSITION_SLACK_M: f64 = 100.0;
/// Training stays off this long after a position jump: the autopilot's yaw
/// leans on GPS and may have been pulled by it.
pub const GPS_JUMP_HOLD_S: f64 = 2.0;

/// Which report a position came in: each is compared with its own previous one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PositionSource {
    /// GPS_RAW_INT: the receiver's own fix.
    GpsRaw = 0,
    /// GLOBAL_POSITION_INT: the autopilot's fused position.
    GlobalPosition = 1,
}

/// A position further from its source's previous report than the vehicle
/// could have gone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionJump {
    pub distance_m: f64,
    pub dt_s: f64,
}

/// Tells a GPS that claims a fix while its positions jump.
#[derive(Debug, Clone)]
pub struct PositionGuard {
    /// The previous report of each [`PositionSource`].
    last_fix: [Option<Fix>; 2],
    /// No training on samples up to this core time: positions were jumping.
    suspect_until_s: f64,
}

impl Default for PositionGuard {
    fn default() -> Self {
        PositionGuard {
            last_fix: [None; 2],
            suspect_until_s: f64::NEG_INFINITY,
        }
    }
}

impl PositionGuard {
    /// A position reported at core time `t_s`: to be used, or a jump, which
    /// also makes the time up to [`GPS_JUMP_HOLD_S`] later suspect. A position
    /// that stays where it jumped to is taken at its second report.
    ///
    /// # Errors
    /// The position jumped (a NaN position counts as one).
    pub fn check(
        &mut self,
        source: PositionSource,
        t_s: f64,
        lat_deg: f64,
        lon_deg: f64,
    ) -> Result<(), PositionJump> {
        let fix = Fix {
            t_s,
            lat_deg,
            lon_deg,
        };
        let Some(last) = self.last_fix[source as usize].replace(fix) else {
            return Ok(());
        };
        let dt_s = (t_s - last.t_s).max(0.0);
        let distance_m = heading::distance_m(last.lat_deg, last.lon_deg, lat_deg, lon_deg);
        if distance_m <= MAX_SPEED_M_S * dt_s + POSITION_SLACK_M {
            return Ok(());
        }
        self.suspect_until_s = t_s + GPS_JUMP_HOLD_S;
        Err(PositionJump { distance_m, dt_s })
    }

    /// Whether a sample at core time `t_s` falls in the hold after a jump.
    pub fn suspect(&self, t_s: f64) -> bool {
        t_s <= self.suspect_until_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn given_a_one_sample_yaw_glitch_then_the_time_around_it_is_not_trained_on() {
        let mut g = ReferenceGuard::default();
        let deg = f64::to_radians;
        // Turning at 10°/s, ATTITUDE at 10 Hz; the sample at 1.0 s reads 60° off.
        let mut jumps = Vec::new();
        for k in 0..20 {
            let t = k as f64 * 0.1;
            let yaw = deg(10.0 * t) + if k == 10 { deg(60.0) } else { 0.0 };
            if let Some(j) = g.on_attitude(t, yaw, deg(10.0), 0.6) {
                jumps.push(j);
                g.on_jump(j, true);
            }
        }
        assert_eq!(jumps.len(), 2);
        assert!((jumps[0] - deg(60.0)).abs() < 1e-9 && (jumps[1] + deg(60.0)).abs() < 1e-9);
        // Undone: nothing left to judge, no correction.
        assert!(g.judging.is_none() && g.correction_rad == 0.0);
        assert_eq!(g.reference(0.85, 0.0, 0.0).0, Some(0.0));
        for t in [0.95, 1.0, 1.05, 1.6] {
            assert_eq!(g.reference(t, 0.0, 0.0).0, None, "{t}");
        }
        assert!(g.reference(1.75, 0.3, 0.3).0.is_some());
    }

    #[test]
    fn given_a_lasting_step_the_magnetometer_decides_whether_it_is_followed() {
        let deg = f64::to_radians;
        for (model_agrees_with_new_yaw, followed) in [(false, false), (true, true)] {
            let mut g = ReferenceGuard::default();
            g.on_attitude(0.0, deg(30.0), 0.0, 0.6);
            let jump = g.on_attitude(0.1, deg(120.0), 0.0, 0.6).unwrap();
            g.on_jump(jump, true);
            let predicted = if model_agrees_with_new_yaw {
                deg(120.0)
            } else {
                deg(30.0)
            };
            let mut verdict = None;
            for k in 0..ReferenceGuard::VOTES {
                let (r, v) = g.reference(1.0 + k as f64 * 0.1, deg(120.0), predicted);
                assert_eq!(r, None);
                verdict = verdict.or(v);
            }
            let (step, f) = verdict.unwrap();
            assert!((step - deg(90.0)).abs() < 1e-9);
            assert_eq!(f, followed);
            let r = g.reference(5.0, deg(120.0), predicted).0.unwrap();
            let want = if followed { deg(120.0) } else { deg(30.0) };
            assert!((r - want).abs() < 1e-9, "{}", r.to_degrees());
        }
    }

    #[test]
    fn given_a_position_a_kilometre_off_when_it_stays_there_then_it_is_a_jump_once() {
        let mut g = PositionGuard::default();
        let src = PositionSource::GpsRaw;
        assert_eq!(g.check(src, 10.0, 47.0, 8.0), Ok(()));
        assert_eq!(g.check(src, 11.0, 47.0, 8.0001), Ok(()));
        assert!(!g.suspect(11.0));
        // 0.01° of latitude is 1.1 km: more than 150 m/s for 1 s plus 100 m.
        let jump = g.check(src, 12.0, 47.01, 8.0001).unwrap_err();
        assert!((jump.distance_m - 1112.0).abs() < 5.0, "{jump:?}");
        assert_eq!(jump.dt_s, 1.0);
        assert!(g.suspect(12.0) && g.suspect(14.0) && !g.suspect(14.01));
        // The other source has its own previous report.
        assert_eq!(
            g.check(PositionSource::GlobalPosition, 12.0, 47.01, 8.0001),
            Ok(())
        );
        // Where it jumped to, it is taken at its second report.
        assert_eq!(g.check(src, 13.0, 47.01, 8.0001), Ok(()));
        assert!(g.check(src, 14.0, f64::NAN, 8.0).is_err());
    }
}
