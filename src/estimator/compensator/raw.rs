//! The raw heading, uncompensated: the baseline every model must beat.

use super::{CompInput, Compensator, Estimate, ModelState, TrainOutcome};
use crate::estimator::angle;

/// Passes the raw heading through; its variance is the running mean square of
/// the errors it made against the reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RawModel {
    mean_sq_rad2: f64,
    samples: u64,
}

impl Default for RawModel {
    fn default() -> Self {
        RawModel {
            // (10°)² until there is evidence: a typical raw error.
            mean_sq_rad2: 10f64.to_radians().powi(2),
            samples: 0,
        }
    }
}

impl RawModel {
    /// A saved model can be trusted: a finite, non-negative variance.
    pub fn is_valid(&self) -> bool {
        self.mean_sq_rad2.is_finite() && self.mean_sq_rad2 >= 0.0
    }
}

impl Compensator for RawModel {
    fn name(&self) -> &'static str {
        "raw"
    }

    fn predict(&self, x: &CompInput) -> Estimate {
        Estimate {
            heading_rad: angle::wrap_pi(x.raw_heading_rad),
            variance_rad2: self.mean_sq_rad2,
        }
    }

    fn save(&self) -> ModelState {
        ModelState::Raw(self.clone())
    }

    fn frozen(&self) -> Box<dyn Compensator> {
        Box::new(self.clone())
    }

    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
        let e = angle::diff(reference_rad, x.raw_heading_rad);
        if !e.is_finite() {
            return TrainOutcome {
                innovation_rad: e,
                accepted: false,
            };
        }
        self.samples += 1;
        let w = (1.0 / self.samples as f64).max(0.01);
        self.mean_sq_rad2 += w * (e * e - self.mean_sq_rad2);
        TrainOutcome {
            innovation_rad: e,
            accepted: true,
        }
    }
}
