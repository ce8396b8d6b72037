//! The saved state: everything the bridge learned and everything it needs to
//! produce a heading without GPS, as one JSON file in `state.dir`.
//!
//! [`BridgeState`] is the snapshot ([`crate::core::bridge::Bridge::snapshot`] makes
//! one, [`crate::core::bridge::Bridge::restore`] takes one back). This module
//! is the type and its JSON; the file itself is kept by
//! [`crate::live::store::StateStore`].

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::estimator::compensator::ModelState;
use crate::estimator::heading::EarthField;
use crate::estimator::readiness::Readiness;
use crate::estimator::samples::CompassId;

/// The format version written; a file with another is set aside.
pub const FORMAT_VERSION: u32 = 1;

/// One snapshot of what the bridge learned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeState {
    pub version: u32,
    /// When it was taken, UNIX seconds of the last message (for a person).
    pub saved_unix_s: f64,
    /// The autopilot the model was trained on: another one starts fresh.
    pub system_id: Option<u8>,
    /// The compass the model was trained on: another one starts fresh.
    pub compass: Option<CompassId>,
    /// The model: weights, covariance, normalisation, buffers, its own counters.
    pub model: ModelState,
    pub readiness: Readiness,
    /// The last GPS position (lat °, lon °, alt m): the magnetic model's place
    /// when the bridge starts without GPS.
    pub position: Option<(f64, f64, f64)>,
    /// The World Magnetic Model's field there (declination), with the place
    /// and UNIX time it was computed for.
    pub earth: Option<(EarthField, f64, f64, f64)>,
    /// The VISION_POSITION_ESTIMATE reset counter, so it never repeats.
    pub reset_counter: u8,
    /// The autopilot's `COMPASS_*` parameters as last reported: the
    /// calibration already in RAW_IMU's field (`magbridge params`).
    #[serde(default)]
    pub compass_params: std::collections::BTreeMap<String, f64>,
}

/// Why a saved state could not be read, written or used.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: corrupt: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{path}: format version {found}, this build reads {FORMAT_VERSION}")]
    Version { path: PathBuf, found: u32 },
    #[error("state does not fit the configuration: {0}")]
    Incompatible(#[from] crate::estimator::compensator::RestoreError),
    #[error("state of format version {0}, this build reads {FORMAT_VERSION}")]
    WrongVersion(u32),
}

impl StateError {
    /// The suffix a file set aside for this reason gets.
    pub(crate) fn aside_tag(&self) -> &'static str {
        match self {
            StateError::Corrupt { .. } => "corrupt",
            _ => "incompatible",
        }
    }
}

/// Only the version, read first so that a file of another version is told
/// apart from a corrupt one.
#[derive(Deserialize)]
struct VersionOnly {
    version: u32,
}

/// Parses a state file's text.
///
/// # Errors
/// Not JSON of a [`BridgeState`] (`Corrupt`), or another format version.
pub fn parse(path: &Path, text: &str) -> Result<BridgeState, StateError> {
    let corrupt = |e: serde_json::Error| StateError::Corrupt {
        path: path.to_owned(),
        message: e.to_string(),
    };
    let v: VersionOnly = serde_json::from_str(text).map_err(corrupt)?;
    if v.version != FORMAT_VERSION {
        return Err(StateError::Version {
            path: path.to_owned(),
            found: v.version,
        });
    }
    serde_json::from_str(text).map_err(corrupt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn given_text_of_another_version_or_not_json_then_parse_tells_them_apart() {
        let p = Path::new("state.json");
        assert!(matches!(
            parse(p, "{\"version\": 99}"),
            Err(StateError::Version { found: 99, .. })
        ));
        assert!(matches!(
            parse(p, "{\"version\": 1, \"model\": "),
            Err(StateError::Corrupt { .. })
        ));
    }
}
