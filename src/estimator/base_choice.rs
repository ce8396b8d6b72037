//! Which yaw carries the fused heading while GPS is healthy: the autopilot's
//! or the gyro's.
//!
//! The fused heading is the compensated magnetometer heading averaged over
//! seconds on top of a base yaw that is right over those seconds. ATTITUDE's
//! yaw usually is; but with gentle driving it keeps much of the compass's
//! heading-dependent error, which changes as the vehicle turns, and the
//! average then lags it by degrees. The gyro (its bias learned against the
//! reference) does not turn with the compass; a drifting bias is its own
//! weakness. Each is scored by how far its yaw change over a window departs
//! from the compensated heading's change over the same window: the
//! compensated heading's own error is in both scores alike, so the lower
//! score is the better base. Hysteresis keeps the choice from flickering.

use std::collections::VecDeque;

use crate::estimator::angle;

/// A change error counts at most this much: one glitch does not decide.
const MAX_ERROR_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseChoiceConfig {
    /// Span of the yaw changes compared, s.
    pub window_s: f64,
    /// Memory of the mean squares, s.
    pub memory_s: f64,
    /// Compared changes needed (after forgetting) before the gyro is chosen.
    pub min_pairs: f64,
    /// The gyro takes over when its mean square is below this share of
    /// ATTITUDE's, and hands back when it is above it by as much.
    pub switch_ratio: f64,
}

impl Default for BaseChoiceConfig {
    fn default() -> Self {
        BaseChoiceConfig {
            window_s: 10.0,
            memory_s: 60.0,
            min_pairs: 100.0,
            switch_ratio: 0.5,
        }
    }
}

/// Scores the two base yaws against the compensated heading.
#[derive(Debug, Clone)]
pub struct BaseChoice {
    config: BaseChoiceConfig,
    /// `(t, compensated, attitude)` of recent samples.
    history: VecDeque<(f64, f64, f64)>,
    /// Mean squares of the change errors, rad²: ATTITUDE's, the gyro's.
    ms_rad2: [f64; 2],
    pairs: f64,
    last_t_s: Option<f64>,
    gyro: bool,
}

impl Default for BaseChoice {
    fn default() -> Self {
        BaseChoice::new(BaseChoiceConfig::default())
    }
}

impl BaseChoice {
    pub fn new(config: BaseChoiceConfig) -> Self {
        BaseChoice {
            config,
            history: VecDeque::new(),
            ms_rad2: [0.0; 2],
            pairs: 0.0,
            last_t_s: None,
            gyro: false,
        }
    }

    /// One magnetometer sample at `t_s`: its compensated heading, ATTITUDE's
    /// yaw at the same time, and the gyro's yaw change between two times
    /// (`None` outside its history).
    pub fn observe(
        &mut self,
        t_s: f64,
        compensated_rad: f64,
        attitude_yaw_rad: f64,
        gyro_increment: impl Fn(f64, f64) -> Option<f64>,
    ) {
        if !(t_s.is_finite() && compensated_rad.is_finite() && attitude_yaw_rad.is_finite()) {
            return;
        }
        if self.history.back().is_some_and(|&(t0, _, _)| t_s <= t0) {
            return;
        }
        let w = self.config.window_s;
        // The sample nearest a window before, within a tenth of it.
        while self.history.get(1).is_some_and(|&(t, _, _)| t_s - t >= w) {
            self.history.pop_front();
        }
        let old = self
            .history
            .front()
            .copied()
            .filter(|&(t, _, _)| (t_s - t - w).abs() <= 0.1 * w);
        self.history
            .push_back((t_s, compensated_rad, attitude_yaw_rad));
        let Some((t0, c0, a0)) = old else { return };
        let Some(g) = gyro_increment(t0, t_s).filter(|g| g.is_finite()) else {
            return;
        };
        let dc = angle::diff(compensated_rad, c0);
        let da = angle::diff(attitude_yaw_rad, a0);
        let cap = MAX_ERROR_RAD;
        let errors =
            [angle::diff(da, dc), angle::diff(angle::wrap_pi(g), dc)].map(|e| e.clamp(-cap, cap));
        let keep = self
            .last_t_s
            .map_or(0.0, |t| (-(t_s - t) / self.config.memory_s.max(1e-3)).exp());
        self.last_t_s = Some(t_s);
        self.pairs = self.pairs * keep + 1.0;
        for (ms, e) in self.ms_rad2.iter_mut().zip(errors) {
            *ms = *ms * keep + (1.0 - keep) * e * e;
        }
        if self.pairs < self.config.min_pairs {
            return;
        }
        let [att, gyro] = self.ms_rad2;
        let r = self.config.switch_ratio;
        if !self.gyro && gyro < r * att {
            self.gyro = true;
        } else if self.gyro && gyro * r > att {
            self.gyro = false;
        }
    }

    /// Whether the gyro should carry the fused heading.
    pub fn gyro_preferred(&self) -> bool {
        self.gyro
    }

    /// RMS change errors of ATTITUDE and of the gyro, degrees, once scored.
    pub fn scores_deg(&self) -> Option<(f64, f64)> {
        (self.pairs >= self.config.min_pairs).then(|| {
            (
                self.ms_rad2[0].sqrt().to_degrees(),
                self.ms_rad2[1].sqrt().to_degrees(),
            )
        })
    }

    /// GPS was lost or the vehicle rebooted: start the scores again.
    pub fn reset(&mut self) {
        *self = BaseChoice::new(self.config);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::rng::SplitMix64;

    /// A vehicle turning gently back and forth; the compensated heading is
    /// the truth plus 1° of noise; ATTITUDE carries `att_err(yaw)`; the
    /// gyro's increments are off by `gyro_bias` rad/s.
    fn run(att_err: impl Fn(f64) -> f64, gyro_bias: f64) -> BaseChoice {
        let mut c = BaseChoice::default();
        let mut rng = SplitMix64::new(7);
        let yaw = |t: f64| 1.5 * (t / 15.0).sin();
        for k in 0..3000 {
            let t = f64::from(k) * 0.1;
            let truth = yaw(t);
            let comp = truth + 1f64.to_radians() * rng.normal();
            let att = truth + att_err(truth);
            c.observe(t, comp, att, |t0, t1| {
                Some(yaw(t1) - yaw(t0) + gyro_bias * (t1 - t0))
            });
        }
        c
    }

    #[test]
    fn given_attitude_keeping_the_compass_error_when_turning_then_the_gyro_is_chosen() {
        let c = run(|y| 6f64.to_radians() * y.sin(), 1e-4);
        assert!(c.gyro_preferred(), "{:?}", c.scores_deg());
    }

    #[test]
    fn given_a_good_attitude_and_a_drifting_gyro_when_turning_then_attitude_is_kept() {
        let c = run(|_| 0.0, 2e-3);
        assert!(!c.gyro_preferred(), "{:?}", c.scores_deg());
        let (att, gyro) = c.scores_deg().unwrap();
        assert!(att < gyro, "{att} {gyro}");
    }

    #[test]
    fn given_bad_inputs_when_observed_then_nothing_changes_or_panics() {
        let mut c = BaseChoice::default();
        c.observe(f64::NAN, 0.0, 0.0, |_, _| Some(0.0));
        c.observe(1.0, f64::INFINITY, 0.0, |_, _| Some(0.0));
        c.observe(1.0, 0.0, 0.0, |_, _| None);
        c.observe(0.5, 0.0, 0.0, |_, _| Some(f64::NAN));
        // Time running backwards is not a sample.
        c.observe(0.2, 0.0, 0.0, |_, _| Some(0.0));
        assert_eq!(c.history.len(), 1);
        assert!(!c.gyro_preferred());
        assert!(c.scores_deg().is_none());
    }
}
