//! Readiness: heading is sent only once the model has earned it — enough
//! training samples, enough of the twelve 30° heading sectors, and recent
//! prediction errors (pre-update innovations) small enough.

use std::collections::VecDeque;
use std::fmt;

use crate::estimator::angle;
use serde::{Deserialize, Serialize};

use crate::estimator::config_check::{check_range, ConfigError};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReadinessConfig {
    /// Training samples needed before output.
    pub min_samples: u32,
    /// Of the twelve 30° heading sectors, how many must have been trained.
    pub min_sectors: u8,
    /// Samples a sector needs to count as seen.
    pub samples_per_sector: u32,
    /// RMS of the recent pre-update innovations must be below this.
    pub max_innovation_rms_deg: f64,
    /// How many recent innovations the RMS is taken over.
    pub window: u32,
}

impl Default for ReadinessConfig {
    fn default() -> Self {
        ReadinessConfig {
            min_samples: 150,
            min_sectors: 8,
            samples_per_sector: 3,
            max_innovation_rms_deg: 5.0,
            window: 100,
        }
    }
}

impl ReadinessConfig {
    /// Checks every value against its accepted range.
    ///
    /// # Errors
    /// The first value out of range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_range("readiness.min_samples", self.min_samples as f64, 1.0, 1e7)?;
        check_range("readiness.min_sectors", self.min_sectors as f64, 0.0, 12.0)?;
        check_range(
            "readiness.samples_per_sector",
            self.samples_per_sector as f64,
            1.0,
            1e6,
        )?;
        check_range(
            "readiness.max_innovation_rms_deg",
            self.max_innovation_rms_deg,
            0.01,
            90.0,
        )?;
        check_range("readiness.window", self.window as f64, 1.0, 100_000.0)?;
        Ok(())
    }
}

pub const SECTORS: usize = 12;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Readiness {
    cfg: ReadinessConfig,
    samples: u64,
    per_sector: [u32; SECTORS],
    recent: VecDeque<f64>,
    sum_sq: f64,
    /// Once earned, readiness holds until the innovations grow past
    /// [`Readiness::HOLD_FACTOR`] times the threshold: a hard turn does not
    /// switch the output off and on.
    earned: bool,
}

/// Why the model is not ready yet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NotReady {
    Samples { have: u64, need: u32 },
    Sectors { have: usize, need: u8 },
    Innovation { rms_deg: f64, max_deg: f64 },
}

impl fmt::Display for NotReady {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NotReady::Samples { have, need } => write!(f, "{have} of {need} training samples"),
            NotReady::Sectors { have, need } => {
                write!(f, "{have} of {need} heading sectors (30° each) trained")
            }
            NotReady::Innovation { rms_deg, max_deg } => {
                write!(f, "innovation RMS {rms_deg:.2}° above {max_deg:.2}°")
            }
        }
    }
}

impl Readiness {
    pub fn new(cfg: &ReadinessConfig) -> Self {
        Readiness {
            cfg: cfg.clone(),
            samples: 0,
            per_sector: [0; SECTORS],
            recent: VecDeque::with_capacity(cfg.window as usize),
            sum_sq: 0.0,
            earned: false,
        }
    }

    /// Records one training sample at `heading_rad` with its pre-update innovation.
    pub fn record(&mut self, heading_rad: f64, innovation_rad: f64) {
        if !innovation_rad.is_finite() || !heading_rad.is_finite() {
            return;
        }
        self.samples += 1;
        let s = angle::sector(heading_rad, SECTORS);
        self.per_sector[s] = self.per_sector[s].saturating_add(1);
        if self.recent.len() == self.cfg.window as usize {
            if let Some(old) = self.recent.pop_front() {
                self.sum_sq -= old * old;
            }
        }
        self.recent.push_back(innovation_rad);
        self.sum_sq += innovation_rad * innovation_rad;
        self.earned = self.verdict().is_ok();
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    pub fn sectors_seen(&self) -> usize {
        self.per_sector
            .iter()
            .filter(|&&n| n >= self.cfg.samples_per_sector)
            .count()
    }

    /// RMS of the recent innovations, radians; `None` before any.
    pub fn innovation_rms_rad(&self) -> Option<f64> {
        if self.recent.is_empty() {
            return None;
        }
        // Recompute now and then would cure drift; the sum is clamped instead.
        Some((self.sum_sq.max(0.0) / self.recent.len() as f64).sqrt())
    }

    pub const HOLD_FACTOR: f64 = 1.5;

    /// A saved readiness under the current thresholds: the window trimmed to
    /// `cfg.window`, non-finite innovations dropped and the running sum
    /// recomputed (a file is input), `earned` re-judged.
    pub fn reconfigured(mut self, cfg: &ReadinessConfig) -> Self {
        self.cfg = cfg.clone();
        self.recent.retain(|v| v.is_finite());
        while self.recent.len() > cfg.window as usize {
            self.recent.pop_front();
        }
        self.sum_sq = self.recent.iter().map(|v| v * v).sum();
        self.earned = self.verdict().is_ok();
        self
    }

    /// `Ok` when ready, else the first reason it is not.
    pub fn verdict(&self) -> Result<(), NotReady> {
        if self.samples < self.cfg.min_samples as u64 {
            return Err(NotReady::Samples {
                have: self.samples,
                need: self.cfg.min_samples,
            });
        }
        let have = self.sectors_seen();
        if have < self.cfg.min_sectors as usize {
            return Err(NotReady::Sectors {
                have,
                need: self.cfg.min_sectors,
            });
        }
        let rms = self
            .innovation_rms_rad()
            .unwrap_or(f64::INFINITY)
            .to_degrees();
        let limit = if self.earned {
            self.cfg.max_innovation_rms_deg * Self::HOLD_FACTOR
        } else {
            self.cfg.max_innovation_rms_deg
        };
        if !(rms <= limit) {
            return Err(NotReady::Innovation {
                rms_deg: rms,
                max_deg: self.cfg.max_innovation_rms_deg,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ReadinessConfig {
        ReadinessConfig {
            min_samples: 24,
            min_sectors: 8,
            samples_per_sector: 2,
            max_innovation_rms_deg: 2.0,
            window: 10,
        }
    }

    #[test]
    fn needs_samples_then_sectors_then_small_innovations() {
        let mut r = Readiness::new(&cfg());
        for _ in 0..24 {
            r.record(0.1, 0.0);
        }
        assert!(matches!(
            r.verdict(),
            Err(NotReady::Sectors { have: 1, .. })
        ));
        for s in 0..12 {
            for _ in 0..2 {
                r.record((s as f64 * 30.0 + 15.0).to_radians(), 5f64.to_radians());
            }
        }
        assert!(matches!(r.verdict(), Err(NotReady::Innovation { .. })));
        for _ in 0..10 {
            r.record(0.1, 1f64.to_radians());
        }
        assert_eq!(r.verdict(), Ok(()));
        // Earned: a rougher stretch below 1.5 × the threshold keeps it.
        for _ in 0..10 {
            r.record(0.1, 2.8f64.to_radians());
        }
        assert_eq!(r.verdict(), Ok(()));
        for _ in 0..10 {
            r.record(0.1, 3.2f64.to_radians());
        }
        assert!(matches!(r.verdict(), Err(NotReady::Innovation { .. })));
    }
}
