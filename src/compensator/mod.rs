//! Compensators: models that map what the magnetometer says to the heading the
//! GPS-aided autopilot would report. Pure estimators: no I/O, no MAVLink.
//!
//! Each model sits behind [`Compensator`], so replay, the live bridge and the
//! evaluation harness can swap them by configuration.

pub mod deviation;
pub mod field;
pub mod hybrid;
pub mod paper;
pub mod raw;
pub mod wls;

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

    /// What a model of the field has learned about the magnetometer; `None`
    /// for models of the heading alone.
    fn calibration(&self) -> Option<field::Calibration> {
        None
    }
}

/// The model the configuration chooses, untrained.
pub fn build(cfg: &crate::config::CompensatorConfig) -> Box<dyn Compensator> {
    match cfg.model {
        crate::config::ModelKind::Raw => Box::new(raw::RawModel::default()),
        crate::config::ModelKind::Paper => Box::new(paper::PaperNet::new(&cfg.paper)),
        crate::config::ModelKind::Deviation5 => {
            Box::new(deviation::DeviationCurve::new(&cfg.deviation5))
        }
        crate::config::ModelKind::Field => Box::new(field::FieldModel::new(&cfg.field)),
        crate::config::ModelKind::Hybrid => Box::new(hybrid::Hybrid::new(cfg)),
    }
}
