//! The error processes: the simulated gyro's bias walk and drift, and the model's
//! Gauss–Markov errors.

use super::{finite_or, MAX_STEP_S};
use crate::estimator::rng::SplitMix64;

/// A gyro bias for the simulator: an initial offset per axis, a random
/// walk and ArduPilot SITL's drift, seeded. Add [`GyroBias::rad_s`] to the
/// true body rates.
#[derive(Debug, Clone)]
pub struct GyroBias {
    bias_rad_s: [f64; 3],
    walk_rad_s_sqrt_s: f64,
    drift: Option<SitlDrift>,
    t_s: f64,
    rng: SplitMix64,
}

/// SITL's `gyro_drift()`: the same offset on all three axes, growing by
/// `SIM_DRIFT_SPEED` (°/s per minute) for `SIM_DRIFT_TIME` minutes, then
/// falling back to zero as long: a triangle with a period of twice that.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SitlDrift {
    pub speed_deg_s_per_min: f64,
    pub time_min: f64,
}

impl SitlDrift {
    /// SITL's defaults: `SIM_DRIFT_SPEED = 0.05`, `SIM_DRIFT_TIME = 5`.
    pub const DEFAULT: SitlDrift = SitlDrift {
        speed_deg_s_per_min: 0.05,
        time_min: 5.0,
    };

    /// The offset `t_s` after the simulator started, rad/s.
    pub fn rad_s(&self, t_s: f64) -> f64 {
        let (speed, half) = (self.speed_deg_s_per_min, self.time_min);
        if !(speed.is_finite() && half.is_finite() && half > 0.0 && t_s.is_finite()) {
            return 0.0;
        }
        let minutes = (t_s / 60.0).rem_euclid(2.0 * half);
        let ramp = if minutes < half {
            minutes
        } else {
            2.0 * half - minutes
        };
        (ramp * speed).to_radians()
    }
}

impl GyroBias {
    /// A walk on which the model, on set 2 with nothing sent, drifts as
    /// SITL's EKF3 was measured to (12.5° RMS in 120 s). SITL's gyro itself
    /// is [`SitlDrift`]; on it the model keeps its bias better than SITL's
    /// EKF3 did (about 2° RMS in the same 120 s): the harsher walk is kept
    /// for that test and for the closed loop's harsh-gyro case.
    pub const SITL_WALK_RAD_S_SQRT_S: f64 = 4.5e-4;

    pub fn new(initial_sigma_rad_s: f64, walk_rad_s_sqrt_s: f64, seed: u64) -> GyroBias {
        let mut rng = SplitMix64::new(seed);
        let s = finite_or(initial_sigma_rad_s, 0.0).abs();
        let bias_rad_s = [s * rng.normal(), s * rng.normal(), s * rng.normal()];
        GyroBias {
            bias_rad_s,
            walk_rad_s_sqrt_s: finite_or(walk_rad_s_sqrt_s, 0.0).abs(),
            drift: None,
            t_s: 0.0,
            rng,
        }
    }

    /// SITL's gyro: its triangle drift and no walk.
    pub fn sitl(drift: SitlDrift, seed: u64) -> GyroBias {
        GyroBias {
            drift: Some(drift),
            ..GyroBias::new(0.0, 0.0, seed)
        }
    }

    /// Advances the walk and the drift by `dt_s` (ignored unless finite and
    /// positive).
    pub fn step(&mut self, dt_s: f64) -> [f64; 3] {
        if dt_s.is_finite() && dt_s > 0.0 {
            let dt_s = dt_s.min(MAX_STEP_S);
            self.t_s += dt_s;
            let k = self.walk_rad_s_sqrt_s * dt_s.sqrt();
            for b in &mut self.bias_rad_s {
                *b += k * self.rng.normal();
            }
        }
        self.rad_s()
    }

    pub fn rad_s(&self) -> [f64; 3] {
        let d = self.drift.map_or(0.0, |d| d.rad_s(self.t_s));
        self.bias_rad_s.map(|b| b + d)
    }
}

/// First-order Gauss–Markov process stepped exactly for any dt.
#[derive(Debug, Clone, Copy)]
pub(super) struct GaussMarkov {
    pub(super) value: f64,
}

impl GaussMarkov {
    pub(super) fn step(&mut self, sigma: f64, tau_s: f64, dt_s: f64, rng: &mut SplitMix64) {
        let a = (-dt_s / tau_s.max(1e-3)).exp();
        self.value = self.value * a + sigma * (1.0 - a * a).max(0.0).sqrt() * rng.normal();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn given_sitls_defaults_when_time_passes_then_the_drift_rises_for_five_minutes_and_falls_back()
    {
        let d = SitlDrift::DEFAULT;
        let deg = |t: f64| d.rad_s(t).to_degrees();
        assert!(deg(0.0).abs() < 1e-12);
        assert!((deg(60.0) - 0.05).abs() < 1e-9);
        assert!((deg(300.0) - 0.25).abs() < 1e-9);
        assert!((deg(420.0) - 0.15).abs() < 1e-9);
        assert!(deg(600.0).abs() < 1e-9);
        assert!((deg(660.0) - 0.05).abs() < 1e-9);
        assert_eq!(d.rad_s(f64::NAN), 0.0);
    }

    #[test]
    fn given_sitls_gyro_when_stepped_then_every_axis_carries_the_same_drift() {
        let mut g = GyroBias::sitl(SitlDrift::DEFAULT, 7);
        let mut b = [0.0; 3];
        for _ in 0..6000 {
            b = g.step(0.02);
        }
        let expected = SitlDrift::DEFAULT.rad_s(120.0);
        for axis in b {
            assert!((axis - expected).abs() < 1e-9, "{b:?}");
        }
        // A step that is not a step changes nothing.
        assert_eq!(g.step(f64::NAN), b);
        assert_eq!(g.step(-1.0), b);
    }
}
