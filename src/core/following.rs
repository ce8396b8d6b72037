//! Whether the autopilot uses our heading, sans-I/O: after the switch to the
//! outage source set (ArduPilot) or the first heading of an outage (PX4), its
//! ATTITUDE yaw should follow what we send. After [`SETTLE_S`] it is judged
//! over windows of [`WINDOW_S`]: following when at least [`SHARE`] of the
//! attitudes are within 2·max(σ, 5°) of the heading we sent at their time
//! (5° is EKF3's floor on the yaw noise, whatever σ we send).

use std::collections::VecDeque;

use crate::estimator::angle;

pub const SETTLE_S: f64 = 5.0;
pub const WINDOW_S: f64 = 10.0;
pub const SHARE: f64 = 0.8;
/// EKF3 treats no heading as better than 5°.
pub const SIGMA_FLOOR_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;
/// An attitude is compared with a heading sent at most this far from it.
pub const MAX_PAIRING_S: f64 = 0.25;
/// A window with fewer comparisons than this says nothing (nothing was sent).
pub const MIN_PAIRS: u32 = 10;

const KEEP_SENT: usize = 64;

#[derive(Debug, Clone, Default)]
pub struct FollowingCheck {
    started_s: Option<f64>,
    /// (time, yaw, σ) of the headings sent recently.
    sent: VecDeque<(f64, f64, f64)>,
    window_start_s: f64,
    within: u32,
    total: u32,
    verdict: Option<bool>,
}

impl FollowingCheck {
    /// Starts judging from `t_s` (a second start while running is ignored).
    pub fn start(&mut self, t_s: f64) {
        if self.started_s.is_some() {
            return;
        }
        self.started_s = Some(t_s);
        self.window_start_s = t_s + SETTLE_S;
        self.within = 0;
        self.total = 0;
    }

    /// Stops judging (GPS is back): the verdict is unknown again.
    pub fn stop(&mut self) {
        *self = FollowingCheck::default();
    }

    pub fn running(&self) -> bool {
        self.started_s.is_some()
    }

    /// `Some(true)` following, `Some(false)` not, `None` not judged.
    pub fn verdict(&self) -> Option<bool> {
        self.verdict
    }

    pub fn on_sent(&mut self, t_s: f64, yaw_rad: f64, variance_rad2: f64) {
        if !t_s.is_finite() || !yaw_rad.is_finite() {
            return;
        }
        let sigma = if variance_rad2.is_finite() && variance_rad2 > 0.0 {
            variance_rad2.sqrt()
        } else {
            SIGMA_FLOOR_RAD
        };
        if self.sent.len() == KEEP_SENT {
            self.sent.pop_front();
        }
        self.sent.push_back((t_s, yaw_rad, sigma));
    }

    /// An ATTITUDE yaw at `t_s`; returns the new verdict when a window closes.
    pub fn on_attitude(&mut self, t_s: f64, yaw_rad: f64) -> Option<bool> {
        self.started_s?;
        if !t_s.is_finite() || !yaw_rad.is_finite() || t_s < self.window_start_s {
            return None;
        }
        if let Some(&(_, sent, sigma)) = self
            .sent
            .iter()
            .filter(|s| (s.0 - t_s).abs() <= MAX_PAIRING_S)
            .min_by(|a, b| (a.0 - t_s).abs().total_cmp(&(b.0 - t_s).abs()))
        {
            self.total += 1;
            if angle::diff(yaw_rad, sent).abs() <= 2.0 * sigma.max(SIGMA_FLOOR_RAD) {
                self.within += 1;
            }
        }
        if t_s - self.window_start_s < WINDOW_S {
            return None;
        }
        let judged = (self.total >= MIN_PAIRS)
            .then(|| f64::from(self.within) >= SHARE * f64::from(self.total));
        self.window_start_s = t_s;
        self.within = 0;
        self.total = 0;
        if judged.is_some() {
            self.verdict = judged;
        }
        judged
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sends `ours(t)` and receives `theirs(t)` at 10 Hz from 0 to `until_s`.
    fn run(
        until_s: f64,
        ours: impl Fn(f64) -> f64,
        theirs: impl Fn(f64) -> f64,
    ) -> (FollowingCheck, Vec<(f64, bool)>) {
        let mut c = FollowingCheck::default();
        c.start(0.0);
        let mut verdicts = Vec::new();
        for k in 0..=(until_s * 10.0) as u32 {
            let t = f64::from(k) * 0.1;
            c.on_sent(t, ours(t), f64::to_radians(2.0).powi(2));
            if let Some(v) = c.on_attitude(t + 0.01, theirs(t)) {
                verdicts.push((t, v));
            }
        }
        (c, verdicts)
    }

    #[test]
    fn given_an_autopilot_that_follows_then_the_verdict_is_following_after_15_s() {
        let ours = |t: f64| (0.3 * t).sin() * 2.0;
        // Within 4°, EKF3's lag included.
        let (c, v) = run(30.0, ours, |t| {
            ours(t) + f64::to_radians(4.0) * (t * 0.7).cos()
        });
        assert_eq!(c.verdict(), Some(true));
        assert_eq!(v.first().map(|x| x.1), Some(true));
        assert!((v[0].0 - 15.0).abs() < 0.2, "{v:?}");
    }

    #[test]
    fn given_an_autopilot_on_its_compass_then_not_following() {
        let ours = |t: f64| 1.0 + 0.01 * t;
        // 15° off most of the time (beyond 2·5°), close a tenth of it.
        let theirs = |t: f64| {
            if (t as u32).is_multiple_of(10) {
                ours(t)
            } else {
                ours(t) + f64::to_radians(15.0)
            }
        };
        let (c, v) = run(30.0, ours, theirs);
        assert_eq!(c.verdict(), Some(false));
        assert!(v.iter().all(|x| !x.1), "{v:?}");
    }

    #[test]
    fn given_no_headings_sent_then_nothing_is_judged() {
        let mut c = FollowingCheck::default();
        c.start(0.0);
        for k in 0..300 {
            assert_eq!(c.on_attitude(f64::from(k) * 0.1, 0.0), None);
        }
        assert_eq!(c.verdict(), None);
        // Not started: nothing either.
        let mut idle = FollowingCheck::default();
        idle.on_sent(20.0, 0.0, 0.01);
        assert_eq!(idle.on_attitude(20.0, 3.0), None);
    }

    #[test]
    fn the_comparison_wraps_at_180_degrees_and_stop_forgets() {
        let (mut c, _) = run(20.0, |_| 3.1, |_| -3.1);
        assert_eq!(c.verdict(), Some(true), "3.1 and -3.1 rad are 4.7° apart");
        c.stop();
        assert_eq!((c.verdict(), c.running()), (None, false));
        c.on_sent(f64::NAN, 0.0, 0.0);
        assert_eq!(c.on_attitude(f64::NAN, 0.0), None);
    }
}
