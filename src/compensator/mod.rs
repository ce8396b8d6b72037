//! Compensators: models that map what the magnetometer says to the heading the
//! GPS-aided autopilot would report. Pure estimators: no I/O, no MAVLink.
//!
//! Each model sits behind [`Compensator`], so replay, the live bridge and the
//! evaluation harness can swap them by configuration.

pub mod paper;
pub mod raw;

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
}

/// A heading with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Compensated true heading, (−π, π].
    pub heading_rad: f64,
    /// Variance of `heading_rad`, rad².
    pub variance_rad2: f64,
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

    /// Everything the model learned, for the saved state.
    fn save(&self) -> ModelState;
}

/// A saved model, tagged by the model's name so that a model added later is
/// one more variant and a file names what it holds.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "model", content = "state", rename_all = "snake_case")]
pub enum ModelState {
    Raw(raw::RawModel),
    /// Checked on the way in by `PaperNet`'s validating `TryFrom`.
    Paper(paper::PaperNet),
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
        }
    }
}

/// The saved model as the configuration's model, learned state kept.
///
/// # Errors
/// The saved model is another kind, or was built with other settings.
pub fn restore(
    cfg: &crate::config::CompensatorConfig,
    saved: ModelState,
) -> Result<Box<dyn Compensator>, RestoreError> {
    use crate::config::ModelKind;
    match (cfg.model, saved) {
        (ModelKind::Raw, ModelState::Raw(m)) if m.is_valid() => Ok(Box::new(m)),
        (ModelKind::Raw, ModelState::Raw(_)) => Err(RestoreError::Invalid("raw")),
        (ModelKind::Paper, ModelState::Paper(m)) if m.config() == &cfg.paper => Ok(Box::new(m)),
        (ModelKind::Paper, ModelState::Paper(_)) => Err(RestoreError::OtherSettings("paper")),
        (kind, saved) => Err(RestoreError::OtherModel {
            saved: saved.name(),
            configured: build(&crate::config::CompensatorConfig {
                model: kind,
                ..cfg.clone()
            })
            .name(),
        }),
    }
}

/// The model the configuration chooses, untrained.
pub fn build(cfg: &crate::config::CompensatorConfig) -> Box<dyn Compensator> {
    match cfg.model {
        crate::config::ModelKind::Raw => Box::new(raw::RawModel::default()),
        crate::config::ModelKind::Paper => Box::new(paper::PaperNet::new(&cfg.paper)),
    }
}
