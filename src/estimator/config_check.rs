//! A bad configuration value, named the way a person can fix it:
//! `compensator.paper.hidden = 0: must be between 1 and 64`.

use std::fmt;

/// One rejected configuration value: which key, what it was, what would be
/// accepted. Modules validate their own section and fill `key` with the full
/// dotted path; the config loader prefixes the file name when it reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    /// Full dotted key, e.g. `compensator.paper.hidden`.
    pub key: String,
    /// The offending value as written (or as parsed, for numbers).
    pub value: String,
    /// What would be accepted, phrased to follow a colon: `must be between 1 and 64`.
    pub accepted: String,
}

impl ConfigError {
    pub fn new(key: impl Into<String>, value: impl ToString, accepted: impl Into<String>) -> Self {
        ConfigError {
            key: key.into(),
            value: value.to_string(),
            accepted: accepted.into(),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.key, self.value, self.accepted)
    }
}

impl std::error::Error for ConfigError {}

/// Checks `lo <= v <= hi` for the value under `key` (NaN fails).
///
/// # Errors
/// The value is outside the range.
/// A config section (`compensator.field`), whose keys are checked by
/// their short names and reported by their full ones.
pub struct Section(pub &'static str);

impl Section {
    /// [`check_range`] for `self.name`.
    ///
    /// # Errors
    /// `v` outside `lo..=hi`, with the full key and the range accepted.
    pub fn check_range<T: PartialOrd + fmt::Display + Copy>(
        &self,
        name: &str,
        v: T,
        lo: T,
        hi: T,
    ) -> Result<(), ConfigError> {
        check_range(&format!("{}.{name}", self.0), v, lo, hi)
    }
}

pub fn check_range<T: PartialOrd + fmt::Display + Copy>(
    key: &str,
    v: T,
    lo: T,
    hi: T,
) -> Result<(), ConfigError> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            v,
            format!("must be between {lo} and {hi}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_names_key_value_and_what_is_accepted() {
        let e = ConfigError::new("compensator.paper.hidden", 0, "must be between 1 and 64");
        assert_eq!(
            e.to_string(),
            "compensator.paper.hidden = 0: must be between 1 and 64"
        );
    }
}
