//! Why a config file could not be used. The value checks' own error
//! ([`ConfigError`], "key = value: must be ...") belongs to the estimator,
//! whose sections check themselves, and is re-exported from [`crate::config`].

use std::path::PathBuf;

use super::ConfigError;

/// A config file that could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Value { path: PathBuf, source: ConfigError },
}
