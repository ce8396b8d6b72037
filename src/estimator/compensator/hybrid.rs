//! The field calibration, then a heading-residual model on what it leaves.
//!
//! # Model
//! ```text
//! ψ_f = field(x)                       the field model's heading (field.rs)
//! ψ   = residual(x with raw = ψ_f)     a heading-to-heading model (paper or deviation5)
//! ```
//!
//! The field model fits hard and soft iron and the current coefficients
//! against the WMM field turned by the reference attitude; what it cannot
//! represent (a mounting yaw it confounds, a declination error, whatever the
//! physics lacks) shows up as a heading-dependent error of `ψ_f`, which the
//! residual model learns against the same reference. Both are trained on the
//! same sample: the field model first, then the residual model on the field
//! model's updated prediction, the one `predict` will give it.
//!
//! # Gating
//! The field model's χ² gate on the 3-D residual is in charge: a sample it
//! refuses (or skips: no position, non-finite input) trains neither model.
//! The residual model's own gate is opened wide (`gate_sigma` at its
//! maximum), so a sample is not refused twice by two different tests.
//!
//! # Variance
//! From the residual model, which sees the field model's errors in its
//! innovations, floored at `sigma_floor_deg`².

use serde::{Deserialize, Serialize};

use super::field::{Calibration, FieldModel};
use super::{CompInput, Compensator, Estimate, ModelState, RestoreError, TrainOutcome};
use super::{CompensatorConfig, ModelKind, Uncertainty};
use crate::estimator::angle;
use crate::estimator::config_check::ConfigError;

const KEY: &str = "compensator.hybrid";

/// Which heading model learns what the field calibration leaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResidualKind {
    /// The paper's network (`[compensator.paper]`, gate opened).
    #[default]
    Paper,
    /// The five-term deviation curve (`[compensator.deviation5]`, gate opened).
    Deviation5,
    /// The residual network (`[compensator.residual]`, gate opened): it also
    /// sees tilt, current and the field's departure from the WMM. Better
    /// than `Paper` on the bundled copter, figure eight and codelever 1831
    /// logs, much worse on the short shared SITL logs (README), so not the
    /// default.
    Residual,
}

/// `[compensator.hybrid]`. The field model takes `[compensator.field]`, the
/// residual model its own section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HybridConfig {
    pub residual: ResidualKind,
    /// Floor of the reported standard deviation, degrees.
    pub sigma_floor_deg: f64,
}

impl Default for HybridConfig {
    fn default() -> Self {
        HybridConfig {
            residual: ResidualKind::default(),
            sigma_floor_deg: 0.2,
        }
    }
}

impl HybridConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// The first bad value, with its full key and what would be accepted.
    pub fn validate(&self) -> Result<(), ConfigError> {
        crate::estimator::config_check::check_range(
            &format!("{KEY}.sigma_floor_deg"),
            self.sigma_floor_deg,
            1e-4,
            90.0,
        )
    }
}

/// Largest gate the residual models accept: in effect, no gate.
const OPEN_GATE_SIGMA: f64 = 1e6;

/// The residual stage's configuration: its model and section, gate opened.
fn residual_config(cfg: &CompensatorConfig) -> CompensatorConfig {
    let mut r = cfg.clone();
    match cfg.hybrid.residual {
        ResidualKind::Paper => {
            r.model = ModelKind::Paper;
            r.paper.gate_sigma = OPEN_GATE_SIGMA;
        }
        ResidualKind::Deviation5 => {
            r.model = ModelKind::Deviation5;
            r.deviation5.gate_sigma = OPEN_GATE_SIGMA;
        }
        ResidualKind::Residual => {
            r.model = ModelKind::Residual;
            r.residual.gate_sigma = OPEN_GATE_SIGMA;
        }
    }
    r
}

/// The field calibration followed by a heading-residual model.
pub struct Hybrid {
    field: FieldModel,
    residual: Box<dyn Compensator>,
    sigma_floor_deg: f64,
}

impl Hybrid {
    pub fn new(cfg: &CompensatorConfig) -> Hybrid {
        let residual = super::build(&residual_config(cfg));
        Hybrid {
            field: FieldModel::new(&cfg.field),
            residual,
            sigma_floor_deg: cfg.hybrid.sigma_floor_deg,
        }
    }

    /// Both stages from a saved state, each checked against the settings
    /// it would be built with now.
    ///
    /// # Errors
    /// A stage is invalid, of another kind or built with other settings.
    pub fn restore(cfg: &CompensatorConfig, saved: HybridState) -> Result<Hybrid, RestoreError> {
        if !saved.field.is_valid() {
            return Err(RestoreError::Invalid("hybrid"));
        }
        if saved.field.config() != &cfg.field {
            return Err(RestoreError::OtherSettings("hybrid"));
        }
        let residual = super::restore(&residual_config(cfg), *saved.residual)?;
        Ok(Hybrid {
            field: saved.field,
            residual,
            sigma_floor_deg: cfg.hybrid.sigma_floor_deg,
        })
    }

    pub fn field(&self) -> &FieldModel {
        &self.field
    }

    /// `x` as the residual model sees it: the field model's heading as its
    /// raw heading; `None` when the field model has no finite heading.
    fn residual_input(&self, x: &CompInput) -> Option<CompInput> {
        let f = self.field.predict(x);
        f.heading_rad.is_finite().then_some(CompInput {
            raw_heading_rad: f.heading_rad,
            ..*x
        })
    }
}

impl Compensator for Hybrid {
    fn name(&self) -> &'static str {
        "hybrid"
    }

    fn predict(&self, x: &CompInput) -> Estimate {
        let Some(xr) = self.residual_input(x) else {
            return Estimate {
                heading_rad: f64::NAN,
                variance_rad2: f64::INFINITY,
            };
        };
        let r = self.residual.predict(&xr);
        Estimate {
            heading_rad: r.heading_rad,
            variance_rad2: r
                .variance_rad2
                .max(self.sigma_floor_deg.to_radians().powi(2)),
        }
    }

    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
        let before = self.predict(x).heading_rad;
        let innovation_rad = angle::diff(reference_rad, before);
        if !self.field.train(x, reference_rad).accepted {
            return TrainOutcome {
                innovation_rad,
                accepted: false,
            };
        }
        let accepted = match self.residual_input(x) {
            Some(xr) => self.residual.train(&xr, reference_rad).accepted,
            None => false,
        };
        TrainOutcome {
            innovation_rad,
            accepted,
        }
    }

    /// The residual net's, plus the field calibration's parameter share
    /// under it: what the field fit does not know at this input the
    /// residual net, trained on its output, has not seen either.
    fn predicted_uncertainty(&self, x: &CompInput) -> Uncertainty {
        let Some(xr) = self.residual_input(x) else {
            return Uncertainty {
                parameter_rad2: f64::INFINITY,
                noise_rad2: 0.0,
            };
        };
        let field = self
            .field
            .parameter_variance_rad2(x)
            .unwrap_or(std::f64::consts::PI.powi(2) / 3.0);
        let r = self.residual.predicted_uncertainty(&xr);
        Uncertainty {
            parameter_rad2: r.parameter_rad2 + field,
            noise_rad2: r.noise_rad2,
        }
    }

    fn calibration(&self) -> Option<Calibration> {
        self.field.learned()
    }

    fn save(&self) -> ModelState {
        ModelState::Hybrid(HybridState {
            field: self.field.clone(),
            residual: Box::new(self.residual.save()),
        })
    }

    fn frozen(&self) -> Box<dyn Compensator> {
        Box::new(Hybrid {
            field: self.field.clone(),
            residual: self.residual.frozen(),
            sigma_floor_deg: self.sigma_floor_deg,
        })
    }
}

/// The saved hybrid: both stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HybridState {
    field: FieldModel,
    residual: Box<ModelState>,
}

impl HybridState {
    pub fn field(&self) -> &FieldModel {
        &self.field
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::heading;
    use crate::estimator::rng::SplitMix64;

    const NED: [f64; 3] = [240.0, 50.0, -520.0];
    const HARD: [f64; 3] = [80.0, -60.0, 40.0];
    const SOFT: [[f64; 3]; 3] = [[1.06, 0.04, 0.02], [0.04, 0.95, -0.03], [0.02, -0.03, 1.01]];

    /// A vehicle whose magnetometer is mounted `mount` off in yaw, seen by a
    /// reference that is `ref_bias` off: the field model alone cannot
    /// represent a reference bias, the residual can.
    fn sample(roll: f64, pitch: f64, yaw: f64, rng: &mut SplitMix64) -> CompInput {
        let b = heading::ned_to_body(NED, roll, pitch, yaw);
        let m: [f64; 3] = std::array::from_fn(|r| {
            (0..3).map(|c| SOFT[r][c] * b[c]).sum::<f64>() + HARD[r] + rng.normal()
        });
        let decl = NED[1].atan2(NED[0]);
        CompInput {
            t_s: 0.0,
            raw_heading_rad: angle::wrap_pi(heading::magnetic_heading(m, roll, pitch) + decl),
            roll_rad: roll,
            pitch_rad: pitch,
            field_body_mgauss: m,
            current_a: None,
            declination_rad: decl,
            earth_field_ned_mgauss: Some(NED),
        }
    }

    fn cfg(residual: ResidualKind) -> CompensatorConfig {
        CompensatorConfig {
            // The link layer alone: with the default 6 hidden neurons this
            // 400 s run ends at 0.79° (field 0.76°): at the default random
            // walk the hidden layer learns slower than the field fit moves.
            residual: crate::estimator::compensator::residual::ResidualConfig {
                hidden: 0,
                ..Default::default()
            },
            model: ModelKind::Hybrid,
            hybrid: HybridConfig {
                residual,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    #[test]
    fn learns_iron_and_a_heading_error_the_field_model_cannot_represent() {
        for kind in [
            ResidualKind::Paper,
            ResidualKind::Deviation5,
            ResidualKind::Residual,
        ] {
            let mut h = Hybrid::new(&cfg(kind));
            let mut rng = SplitMix64::new(21);
            // The "true" heading the reference reports differs from the one
            // the field rotates with by a heading-dependent 2 sin ψ degrees.
            let bias = |yaw: f64| 2f64.to_radians() * yaw.sin();
            for k in 0..8000 {
                let t = k as f64 * 0.05;
                let (roll, pitch) = (0.3 * (0.7 * t).sin(), 0.2 * (0.4 * t).cos());
                let yaw = angle::wrap_pi(0.2 * t);
                let x = CompInput {
                    t_s: t,
                    ..sample(roll, pitch, yaw, &mut rng)
                };
                h.train(&x, angle::wrap_pi(yaw + bias(yaw)));
            }
            let (mut hyb, mut fld) = (0.0, 0.0);
            for k in 0..360 {
                let yaw = (k as f64 - 179.5).to_radians();
                let x = sample(0.1, -0.05, yaw, &mut rng);
                let want = angle::wrap_pi(yaw + bias(yaw));
                let e = h.predict(&x);
                assert!(e.variance_rad2.is_finite() && e.variance_rad2 > 0.0);
                hyb += angle::diff(e.heading_rad, want).powi(2) / 360.0;
                fld += angle::diff(h.field().predict(&x).heading_rad, want).powi(2) / 360.0;
            }
            let (hyb, fld) = (hyb.sqrt().to_degrees(), fld.sqrt().to_degrees());
            assert!(
                hyb < 0.6 && hyb < 0.6 * fld,
                "{kind:?}: hybrid {hyb}° field {fld}°"
            );
        }
    }

    #[test]
    fn what_the_field_gate_refuses_trains_neither_model() {
        let mut h = Hybrid::new(&cfg(ResidualKind::Deviation5));
        let mut rng = SplitMix64::new(22);
        for k in 0..3000 {
            let t = k as f64 * 0.05;
            let (roll, pitch, yaw) = (
                0.3 * (0.7 * t).sin(),
                0.2 * (0.4 * t).cos(),
                angle::wrap_pi(0.2 * t),
            );
            h.train(&sample(roll, pitch, yaw, &mut rng), yaw);
        }
        let mut x = sample(0.1, 0.1, 1.0, &mut rng);
        let before = h.predict(&x);
        x.field_body_mgauss[0] += 300.0;
        assert!(!h.train(&x, 1.0).accepted);
        x.field_body_mgauss[0] -= 300.0;
        assert_eq!(h.predict(&x), before);
        x.raw_heading_rad = f64::NAN;
        assert!(!h.train(&x, 1.0).accepted);
        assert!(!h.predict(&x).heading_rad.is_finite());
    }

    #[test]
    fn config_errors_name_the_key() {
        assert!(HybridConfig::default().validate().is_ok());
        let bad = HybridConfig {
            sigma_floor_deg: 0.0,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "compensator.hybrid.sigma_floor_deg = 0: must be between 0.0001 and 90"
        );
    }
}
