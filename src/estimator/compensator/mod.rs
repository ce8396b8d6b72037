//! Compensators: models that map what the magnetometer says to the heading the
//! GPS-aided autopilot would report. Pure estimators: no I/O, no MAVLink.
//!
//! Each model sits behind [`Compensator`], so replay, the live bridge and the
//! evaluation harness can swap them by configuration.

pub mod deviation;
pub mod field;
pub mod gate;
pub mod hybrid;
pub mod paper;
pub mod raw;
pub mod residual;
pub mod wls;

use serde::{Deserialize, Serialize};

use deviation::DeviationConfig;
use field::FieldConfig;
use hybrid::HybridConfig;
use paper::PaperConfig;
use residual::ResidualConfig;

/// The compensator models a config can choose.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// The raw heading, uncompensated (a baseline).
    Raw,
    /// The paper's network: heading in, heading out, trained by a global EKF.
    Paper,
    /// The classical five-term deviation curve, fitted by recursive least squares.
    Deviation5,
    /// Online 3-D field calibration (hard, soft iron, current) against the
    /// WMM field: the default, best in `magbridge evaluate` over the bundled
    /// and the shared logs (README, Accuracy).
    #[default]
    Field,
    /// The field calibration, then a heading-residual model on what it leaves.
    Hybrid,
    /// A wrap-safe network correcting the raw heading from its harmonics, tilt,
    /// the field's departure from the WMM and the current (decoupled EKF).
    Residual,
}

impl ModelKind {
    /// Every model, for listings and `evaluate`'s default.
    pub const ALL: &'static [ModelKind] = &[
        ModelKind::Raw,
        ModelKind::Paper,
        ModelKind::Deviation5,
        ModelKind::Field,
        ModelKind::Hybrid,
        ModelKind::Residual,
    ];

    /// The name used in config files and reports.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Raw => "raw",
            ModelKind::Paper => "paper",
            ModelKind::Deviation5 => "deviation5",
            ModelKind::Field => "field",
            ModelKind::Hybrid => "hybrid",
            ModelKind::Residual => "residual",
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CompensatorConfig {
    pub model: ModelKind,
    pub paper: PaperConfig,
    pub deviation5: DeviationConfig,
    pub field: FieldConfig,
    pub hybrid: HybridConfig,
    pub residual: ResidualConfig,
}

/// One magnetometer sample, tilt-compensated and with its context, as a
/// compensator sees it. Angles in radians, NED / body FRD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompInput {
    /// Message time of the magnetometer sample, seconds on the core's clock.
    pub t_s: f64,
    /// Raw true heading: tilt-compensated magnetic heading plus declination, in (−π, π].
    pub raw_heading_rad: f64,
    /// Roll and pitch used for the tilt compensation (interpolated ATTITUDE).
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// The (optionally denoised) field in body axes, milligauss.
    pub field_body_mgauss: [f64; 3],
    /// Battery current where the autopilot reports it.
    pub current_a: Option<f64>,
    /// Declination added to the magnetic heading to make `raw_heading_rad`.
    pub declination_rad: f64,
    /// The Earth's field where the vehicle is (WMM, north/east/down, mG), its
    /// horizontal part turned to `declination_rad` when that is configured;
    /// `None` without a position. Models of the field itself need it.
    pub earth_field_ned_mgauss: Option<[f64; 3]>,
}

/// A heading with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Compensated true heading, (−π, π].
    pub heading_rad: f64,
    /// Variance of `heading_rad`, rad².
    pub variance_rad2: f64,
}

/// What a model predicts of its heading's error at one input, rad².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uncertainty {
    /// What the model does not know here: its parameter covariance carried
    /// to the heading (`J P Jᵀ`).
    pub parameter_rad2: f64,
    /// What it cannot know: the noise floor its training measured (the
    /// reference's noise, interference it does not model).
    pub noise_rad2: f64,
}

impl Uncertainty {
    /// The heading variance predicted: both parts.
    pub fn variance_rad2(&self) -> f64 {
        self.parameter_rad2 + self.noise_rad2
    }
}

/// What one training step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainOutcome {
    /// Reference minus prediction before the update, wrapped to (−π, π].
    pub innovation_rad: f64,
    /// False when the sample was rejected (gated) and the model left unchanged.
    pub accepted: bool,
}

/// A model that learns online and predicts a heading with its variance.
pub trait Compensator: Send {
    /// Short model name, as used in config and reports (`"paper"`).
    fn name(&self) -> &'static str;

    /// The compensated heading for `x`, without learning from it.
    fn predict(&self, x: &CompInput) -> Estimate;

    /// Learns from one sample and its reference heading (ATTITUDE.yaw while
    /// GPS is healthy).
    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome;

    /// The heading variance the model predicts at `x` from what it has
    /// learned, in its two parts: its parameter covariance carried to the
    /// heading (`J P Jᵀ`, `J` the Jacobian of the heading with respect to the
    /// parameters at this input), and the noise floor training measured.
    /// Readiness judges by the first, input by input: small where the model
    /// has learned, large where it has not been. The default takes all of
    /// `predict`'s variance as the parameters' share.
    fn predicted_uncertainty(&self, x: &CompInput) -> Uncertainty {
        Uncertainty {
            parameter_rad2: self.predict(x).variance_rad2,
            noise_rad2: 0.0,
        }
    }

    /// What a model of the field has learned about the magnetometer; `None`
    /// for models of the heading alone.
    fn calibration(&self) -> Option<field::Calibration> {
        None
    }

    /// Everything the model learned, for the saved state.
    fn save(&self) -> ModelState;

    /// An independent copy, frozen as the model is now.
    fn frozen(&self) -> Box<dyn Compensator>;
}

/// A saved model, tagged by the model's name so that a model added later is
/// one more variant and a file names what it holds.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "model", content = "state", rename_all = "snake_case")]
pub enum ModelState {
    Raw(raw::RawModel),
    /// Checked on the way in by `PaperNet`'s validating `TryFrom`.
    Paper(paper::PaperNet),
    Deviation5(deviation::DeviationCurve),
    Field(field::FieldModel),
    Hybrid(hybrid::HybridState),
    Residual(residual::ResidualNet),
}

impl ModelState {
    /// The field calibration in it: the `field` model's, or the one inside
    /// `hybrid`.
    pub fn field(&self) -> Option<&field::FieldModel> {
        match self {
            ModelState::Field(f) => Some(f),
            ModelState::Hybrid(h) => Some(h.field()),
            _ => None,
        }
    }
}

/// A saved model that does not fit the configuration.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RestoreError {
    #[error("the saved model is {saved:?}, the configuration asks for {configured:?}")]
    OtherModel {
        saved: &'static str,
        configured: &'static str,
    },
    #[error("the saved {0} model is not valid")]
    Invalid(&'static str),
    #[error("the saved {0} model was trained with other settings ([compensator.{0}] changed)")]
    OtherSettings(&'static str),
}

impl ModelState {
    pub fn name(&self) -> &'static str {
        match self {
            ModelState::Raw(_) => "raw",
            ModelState::Paper(_) => "paper",
            ModelState::Deviation5(_) => "deviation5",
            ModelState::Field(_) => "field",
            ModelState::Hybrid(_) => "hybrid",
            ModelState::Residual(_) => "residual",
        }
    }
}

/// The saved model as the configuration's model, learned state kept.
///
/// # Errors
/// The saved model is another kind, or was built with other settings.
pub fn restore(
    cfg: &CompensatorConfig,
    saved: ModelState,
) -> Result<Box<dyn Compensator>, RestoreError> {
    match (cfg.model, saved) {
        (ModelKind::Raw, ModelState::Raw(m)) if m.is_valid() => Ok(Box::new(m)),
        (ModelKind::Raw, ModelState::Raw(_)) => Err(RestoreError::Invalid("raw")),
        (ModelKind::Paper, ModelState::Paper(m)) if m.config() == &cfg.paper => Ok(Box::new(m)),
        (ModelKind::Paper, ModelState::Paper(_)) => Err(RestoreError::OtherSettings("paper")),
        (ModelKind::Deviation5, ModelState::Deviation5(m)) if !m.is_valid() => {
            Err(RestoreError::Invalid("deviation5"))
        }
        (ModelKind::Deviation5, ModelState::Deviation5(m)) if m.config() == &cfg.deviation5 => {
            Ok(Box::new(m))
        }
        (ModelKind::Deviation5, ModelState::Deviation5(_)) => {
            Err(RestoreError::OtherSettings("deviation5"))
        }
        (ModelKind::Field, ModelState::Field(m)) if !m.is_valid() => {
            Err(RestoreError::Invalid("field"))
        }
        (ModelKind::Field, ModelState::Field(m)) if m.config() == &cfg.field => Ok(Box::new(m)),
        (ModelKind::Field, ModelState::Field(_)) => Err(RestoreError::OtherSettings("field")),
        (ModelKind::Residual, ModelState::Residual(m)) if !m.is_valid() => {
            Err(RestoreError::Invalid("residual"))
        }
        (ModelKind::Residual, ModelState::Residual(m)) if m.config() == &cfg.residual => {
            Ok(Box::new(m))
        }
        (ModelKind::Residual, ModelState::Residual(_)) => {
            Err(RestoreError::OtherSettings("residual"))
        }
        (ModelKind::Hybrid, ModelState::Hybrid(h)) => {
            Ok(Box::new(hybrid::Hybrid::restore(cfg, h)?))
        }
        (kind, saved) => Err(RestoreError::OtherModel {
            saved: saved.name(),
            configured: build(&CompensatorConfig {
                model: kind,
                ..cfg.clone()
            })
            .name(),
        }),
    }
}

/// The model the configuration chooses, untrained.
pub fn build(cfg: &CompensatorConfig) -> Box<dyn Compensator> {
    match cfg.model {
        ModelKind::Raw => Box::new(raw::RawModel::default()),
        ModelKind::Paper => Box::new(paper::PaperNet::new(&cfg.paper)),
        ModelKind::Deviation5 => Box::new(deviation::DeviationCurve::new(&cfg.deviation5)),
        ModelKind::Field => Box::new(field::FieldModel::new(&cfg.field)),
        ModelKind::Hybrid => Box::new(hybrid::Hybrid::new(cfg)),
        ModelKind::Residual => Box::new(residual::ResidualNet::new(&cfg.residual)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trained(model: ModelKind) -> (CompensatorConfig, Box<dyn Compensator>, CompInput) {
        let cfg = CompensatorConfig {
            model,
            ..Default::default()
        };
        let mut c = build(&cfg);
        let ned = [240.0, 50.0, -520.0];
        let mut x = CompInput {
            t_s: 0.0,
            raw_heading_rad: 0.0,
            roll_rad: 0.05,
            pitch_rad: -0.03,
            field_body_mgauss: [0.0; 3],
            current_a: Some(3.0),
            declination_rad: 0.2,
            earth_field_ned_mgauss: Some(ned),
        };
        for k in 0..2000 {
            let yaw = crate::estimator::angle::wrap_pi(k as f64 * 0.01);
            x.t_s = k as f64 * 0.1;
            x.field_body_mgauss =
                crate::estimator::heading::ned_to_body(ned, x.roll_rad, x.pitch_rad, yaw);
            x.field_body_mgauss[0] += 40.0;
            x.raw_heading_rad = crate::estimator::angle::wrap_pi(yaw + 0.1 * yaw.sin());
            c.train(&x, yaw);
        }
        (cfg, c, x)
    }

    #[test]
    fn every_model_survives_its_saved_state_and_refuses_another_kind() {
        for &kind in ModelKind::ALL {
            let (cfg, c, x) = trained(kind);
            let json = serde_json::to_string(&c.save()).unwrap();
            let back: ModelState = serde_json::from_str(&json).unwrap();
            assert_eq!(back.name(), c.name());
            assert!(
                json.contains(&format!("\"model\":\"{}\"", c.name())),
                "{json:.80}"
            );
            let restored = restore(&cfg, back.clone()).unwrap();
            assert_eq!(restored.predict(&x), c.predict(&x), "{}", c.name());
            let other = *ModelKind::ALL.iter().find(|k| **k != kind).unwrap();
            let other_cfg = CompensatorConfig {
                model: other,
                ..cfg.clone()
            };
            assert!(matches!(
                restore(&other_cfg, back),
                Err(RestoreError::OtherModel { .. })
            ));
        }
    }

    #[test]
    fn a_saved_fit_that_does_not_hold_together_is_invalid() {
        for kind in [ModelKind::Field, ModelKind::Deviation5] {
            let (cfg, c, _) = trained(kind);
            let mut value = serde_json::to_value(c.save()).unwrap();
            value["state"]["fit"]["info"][0][0] = serde_json::json!(-1.0);
            let bad: ModelState = serde_json::from_value(value).unwrap();
            assert!(matches!(restore(&cfg, bad), Err(RestoreError::Invalid(_))));
        }
    }

    /// A level vehicle facing one way (±1° of yaw, 1 mG of field noise, hard
    /// iron the model must learn) for 150 s at 10 Hz: the sample at `yaw`.
    fn facing_one_way(
        yaw: f64,
        t_s: f64,
        rng: &mut crate::estimator::rng::SplitMix64,
    ) -> CompInput {
        use crate::estimator::{angle, heading};
        const NED: [f64; 3] = [240.0, 50.0, -520.0];
        let b = heading::ned_to_body(NED, 0.0, 0.0, yaw);
        let hard = [80.0, -60.0, 40.0];
        let m: [f64; 3] = std::array::from_fn(|r| b[r] + hard[r] + rng.normal());
        let decl = NED[1].atan2(NED[0]);
        CompInput {
            t_s,
            raw_heading_rad: angle::wrap_pi(heading::magnetic_heading(m, 0.0, 0.0) + decl),
            roll_rad: 0.0,
            pitch_rad: 0.0,
            field_body_mgauss: m,
            current_a: None,
            declination_rad: decl,
            earth_field_ned_mgauss: Some(NED),
        }
    }

    #[test]
    fn given_a_model_trained_facing_one_way_then_its_predicted_sigma_is_small_there_and_large_where_it_has_not_been(
    ) {
        let mut rng = crate::estimator::rng::SplitMix64::new(1);
        for &kind in ModelKind::ALL.iter().filter(|k| **k != ModelKind::Raw) {
            let mut c = build(&CompensatorConfig {
                model: kind,
                ..Default::default()
            });
            for k in 0..1500 {
                let yaw = 0.3 + 0.02 * rng.normal();
                c.train(&facing_one_way(yaw, k as f64 * 0.1, &mut rng), yaw);
            }
            let sigma_deg = |off_deg: f64, rng: &mut crate::estimator::rng::SplitMix64| {
                let x = facing_one_way(0.3 + off_deg.to_radians(), 150.0, rng);
                c.predicted_uncertainty(&x)
                    .parameter_rad2
                    .sqrt()
                    .to_degrees()
            };
            let here = sigma_deg(0.0, &mut rng);
            assert!(
                here < 1.0,
                "{}: σ {here:.2}° where it was trained",
                c.name()
            );
            // Past 1.5 × readiness's 3°: heading withheld there.
            for off in [90.0, 180.0, -90.0] {
                let there = sigma_deg(off, &mut rng);
                assert!(
                    there > 4.5,
                    "{}: σ {there:.2}° at {off}° from where it was trained",
                    c.name()
                );
            }
        }
    }
}
