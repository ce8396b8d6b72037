//! The compass error EKF3 learns while GPS aids it.

use super::{finite_or, MAX_COEFFS};
use crate::estimator::angle::wrap_pi;

/// The compass error EKF3 absorbs into its field states while GPS aids it,
/// as coefficients of `1, cos ψ, sin ψ, cos 2ψ, sin 2ψ`.
///
/// A least-mean-squares relaxation rather than a Kalman filter, because
/// what limits EKF3's learning is not measurement noise that averages away:
/// the field states only move as far as GPS velocity pulls the yaw off the
/// compass, so learning goes at a rate set by the manoeuvring and, in gentle
/// driving, is still far from done after ten minutes.
#[derive(Debug, Clone)]
pub(super) struct CompassBiasLearner {
    theta: [f64; MAX_COEFFS],
    /// Learning-rate share of each coefficient.
    share: [f64; MAX_COEFFS],
}

impl CompassBiasLearner {
    pub(super) fn new(second_harmonic_share: f64) -> Self {
        let s2 = finite_or(second_harmonic_share, 0.0).clamp(0.0, 1.0);
        CompassBiasLearner {
            theta: [0.0; MAX_COEFFS],
            share: [1.0, 1.0, 1.0, s2, s2],
        }
    }

    fn basis(yaw_rad: f64) -> [f64; MAX_COEFFS] {
        let (s1, c1) = yaw_rad.sin_cos();
        let (s2, c2) = (2.0 * yaw_rad).sin_cos();
        [1.0, c1, s1, c2, s2]
    }

    /// The learned compass error at a heading.
    pub(super) fn correction(&self, yaw_rad: f64) -> f64 {
        let h = Self::basis(yaw_rad);
        (0..MAX_COEFFS)
            .filter(|&i| self.share[i] > 0.0)
            .map(|i| h[i] * self.theta[i])
            .sum()
    }

    /// One step towards explaining `error_rad` at this heading; `gain` is
    /// the learning rate times the time the sample stands for, below 1.
    pub(super) fn learn(&mut self, yaw_rad: f64, error_rad: f64, gain: f64) {
        let h = Self::basis(yaw_rad);
        let residual = wrap_pi(error_rad - self.correction(yaw_rad));
        let g = finite_or(gain, 0.0).clamp(0.0, 0.5);
        for i in 0..MAX_COEFFS {
            self.theta[i] = (self.theta[i] + g * self.share[i] * h[i] * residual).clamp(-1.0, 1.0);
        }
    }
}
