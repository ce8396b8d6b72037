//! The error processes: the simulated gyro's bias walk and the model's
//! Gauss–Markov errors.

use super::{finite_or, MAX_STEP_S};
use crate::estimator::rng::SplitMix64;

/// A gyro bias for the simulator: an initial offset per axis and a random
/// walk, seeded. Add [`GyroBias::rad_s`] to the true body rates.
#[derive(Debug, Clone)]
pub struct GyroBias {
    bias_rad_s: [f64; 3],
    walk_rad_s_sqrt_s: f64,
    rng: SplitMix64,
}

impl GyroBias {
    /// ArduPilot SITL's gyro as EKF3 experienced it: with only the gyro for
    /// 120 s its yaw drifted 12.5° RMS.
    pub const SITL_WALK_RAD_S_SQRT_S: f64 = 4.5e-4;

    pub fn new(initial_sigma_rad_s: f64, walk_rad_s_sqrt_s: f64, seed: u64) -> GyroBias {
        let mut rng = SplitMix64::new(seed);
        let s = finite_or(initial_sigma_rad_s, 0.0).abs();
        let bias_rad_s = [s * rng.normal(), s * rng.normal(), s * rng.normal()];
        GyroBias {
            bias_rad_s,
            walk_rad_s_sqrt_s: finite_or(walk_rad_s_sqrt_s, 0.0).abs(),
            rng,
        }
    }

    /// Advances the walk by `dt_s` (ignored unless finite and positive).
    pub fn step(&mut self, dt_s: f64) -> [f64; 3] {
        if dt_s.is_finite() && dt_s > 0.0 {
            let k = self.walk_rad_s_sqrt_s * dt_s.min(MAX_STEP_S).sqrt();
            for b in &mut self.bias_rad_s {
                *b += k * self.rng.normal();
            }
        }
        self.bias_rad_s
    }

    pub fn rad_s(&self) -> [f64; 3] {
        self.bias_rad_s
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
