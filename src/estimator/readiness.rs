//! Readiness: heading is sent only where the model has earned it — enough
//! training samples, recent prediction errors (pre-update innovations) small
//! enough, and, at the input of the moment, a small enough σ of what the
//! model does not know, and small enough errors made at that heading before
//! learning them.
//!
//! The σ is the model's own ([`Compensator::predicted_uncertainty`]: its
//! parameter covariance carried to the heading at this attitude and heading);
//! the noise is the innovations' to judge, over the recent window and, per
//! heading sector, prequentially: the errors made on samples before learning
//! them, which show an error that depends on more than the model sees. A model is ready for the
//! headings and attitudes it has learned and not for others: a fixed wing
//! that has seen its field at several bank angles knows its hard and soft
//! iron long before it has flown every heading, and a copter that hovered
//! facing one way knows nothing of the headings it has not faced. Both
//! thresholds have hysteresis (a verdict, once passed, holds up to
//! [`Readiness::HOLD_FACTOR`] times its threshold), so the output does not
//! flicker on a value near one.
//!
//! Heading sectors are still counted, as a diagnostic; `min_sectors` is a
//! rule only where a configuration asks for it (0 by default).
//!
//! [`Compensator::predicted_uncertainty`]: crate::estimator::compensator::Compensator::predicted_uncertainty

use std::collections::VecDeque;
use std::fmt;

use crate::estimator::angle;
use crate::estimator::compensator::Uncertainty;
use serde::{Deserialize, Serialize};

use crate::estimator::config_check::{check_range, ConfigError};

/// How far a model has come, as readiness judges it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Standing {
    /// The rules that do not depend on the input fail: its variance is not
    /// yet a measure of anything.
    Learning,
    /// Learned, but not ready at this input.
    Learned,
    /// Ready at this input.
    Ready,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReadinessConfig {
    /// Training samples needed before output.
    pub min_samples: u32,
    /// Of the twelve 30° heading sectors, how many must have been trained
    /// (0: none; the predicted σ decides where the model knows the heading).
    pub min_sectors: u8,
    /// Samples a sector needs to count as seen.
    pub samples_per_sector: u32,
    /// RMS of the recent pre-update innovations must be below this.
    pub max_innovation_rms_deg: f64,
    /// How many recent innovations the RMS is taken over.
    pub window: u32,
    /// The heading σ the model predicts at the current input must be below
    /// this, degrees.
    pub max_sigma_deg: f64,
}

impl Default for ReadinessConfig {
    fn default() -> Self {
        ReadinessConfig {
            min_samples: 150,
            min_sectors: 0,
            samples_per_sector: 3,
            max_innovation_rms_deg: 5.0,
            window: 100,
            max_sigma_deg: 3.0,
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
        check_range("readiness.max_sigma_deg", self.max_sigma_deg, 0.01, 180.0)?;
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
    /// The σ the model predicts at the newest input, radians; `None` before
    /// any (kept in a saved state, so a restored model is judged at once).
    #[serde(default)]
    sigma_rad: Option<f64>,
    /// Whether that σ passes, with the same hysteresis as `earned`.
    #[serde(default)]
    sigma_ok: bool,
    /// Per heading sector, the running mean square of the pre-update
    /// innovations, rad²: the model's error on samples before it learned
    /// them (prequential), over the last [`SECTOR_WINDOW`] of the sector.
    #[serde(default)]
    sector_ms: [f64; SECTORS],
    /// That RMS in the newest input's sector, radians (`None`: too few
    /// samples there), and whether it passes, with hysteresis.
    #[serde(default)]
    sector_rms_rad: Option<f64>,
    #[serde(default = "yes")]
    sector_ok: bool,
    /// Inputs in a row that passed both, and whether the input rules hold
    /// (passed `RESUME_AFTER_INPUTS` times in a row, and since).
    #[serde(default)]
    streak: u32,
    #[serde(default)]
    input_ok: bool,
}

/// Inputs in a row that must pass before a withheld heading resumes.
const RESUME_AFTER_INPUTS: u32 = 20;

fn yes() -> bool {
    true
}

/// Samples the per-sector mean square of the innovations is taken over.
const SECTOR_WINDOW: u32 = 50;

/// Whether `value_rad` passes `max_deg`: up to [`Readiness::HOLD_FACTOR`]
/// times it once it passed (`held`), so a value near the threshold does not
/// switch the output off and on.
fn passes(value_rad: f64, max_deg: f64, held: bool) -> bool {
    let limit = if held {
        max_deg * Readiness::HOLD_FACTOR
    } else {
        max_deg
    };
    value_rad.to_degrees() <= limit
}

/// Why the model is not ready (yet, or at this input).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NotReady {
    Samples {
        have: u64,
        need: u32,
    },
    Sectors {
        have: usize,
        need: u8,
    },
    Innovation {
        rms_deg: f64,
        max_deg: f64,
    },
    /// The σ of what the model does not know (its parameters' share) at
    /// the current heading and attitude is too large: it has not learned
    /// enough here (or anywhere yet).
    Uncertain {
        sigma_deg: f64,
        max_deg: f64,
    },
    /// In the current heading's sector, the model's errors before learning
    /// the samples were too large.
    SectorInnovation {
        rms_deg: f64,
        max_deg: f64,
    },
    /// The input passes again, but not yet for long enough.
    Resuming {
        have: u32,
        need: u32,
    },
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
            NotReady::Uncertain { sigma_deg, max_deg } => write!(
                f,
                "predicted σ {sigma_deg:.2}° above {max_deg:.2}° at this heading and attitude \
                 (not learned here)"
            ),
            NotReady::Resuming { have, need } => {
                write!(
                    f,
                    "{have} of {need} samples in a row where the model knows the heading"
                )
            }
            NotReady::SectorInnovation { rms_deg, max_deg } => write!(
                f,
                "errors at this heading before learning, RMS {rms_deg:.2}°, above {max_deg:.2}°"
            ),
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
            sigma_rad: None,
            sigma_ok: false,
            sector_ms: [0.0; SECTORS],
            sector_rms_rad: None,
            sector_ok: true,
            streak: 0,
            input_ok: false,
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
        let n = self.per_sector[s].clamp(1, SECTOR_WINDOW);
        self.sector_ms[s] += (innovation_rad * innovation_rad - self.sector_ms[s]) / f64::from(n);
        if self.recent.len() == self.cfg.window as usize {
            if let Some(old) = self.recent.pop_front() {
                self.sum_sq -= old * old;
            }
        }
        self.recent.push_back(innovation_rad);
        self.sum_sq += innovation_rad * innovation_rad;
        self.earned = self.learned().is_ok();
    }

    /// Judges the model at a new input, heading `heading_rad`, by what it
    /// predicts of its uncertainty there: the parameters' share (NaN or
    /// negative counts as unknown: not ready) against `max_sigma_deg`, and
    /// the errors it made in that heading's sector before learning them
    /// against `max_innovation_rms_deg`: an error that depends on more than
    /// the model sees shows there and not in its covariance. Returns the
    /// verdict when it changed, for the log.
    pub fn at_input(
        &mut self,
        heading_rad: f64,
        predicted: &Uncertainty,
    ) -> Option<Result<(), NotReady>> {
        let before = self.verdict();
        let p = predicted.parameter_rad2;
        let sigma = if p >= 0.0 && p.is_finite() {
            p.sqrt()
        } else {
            f64::INFINITY
        };
        self.sigma_rad = Some(sigma);
        self.sector_rms_rad = if heading_rad.is_finite() {
            let s = angle::sector(heading_rad, SECTORS);
            (self.per_sector[s] >= self.cfg.samples_per_sector)
                .then(|| self.sector_ms[s].max(0.0).sqrt())
        } else {
            None
        };
        let held = self.input_ok;
        self.sigma_ok = passes(sigma, self.cfg.max_sigma_deg, held);
        self.sector_ok = self
            .sector_rms_rad
            .is_none_or(|rms| passes(rms, self.cfg.max_innovation_rms_deg, held));
        // Withheld, the input must pass for a while before heading resumes:
        // a vehicle crossing in and out of what the model knows would
        // otherwise restart the output on every pass.
        let both = self.sigma_ok && self.sector_ok;
        self.streak = if both {
            self.streak.saturating_add(1)
        } else {
            0
        };
        self.input_ok = both && (held || self.streak >= RESUME_AFTER_INPUTS);
        let after = self.verdict();
        (after.is_ok() != before.is_ok()).then_some(after)
    }

    /// The σ the model predicts at the newest input, radians.
    pub fn predicted_sigma_rad(&self) -> Option<f64> {
        self.sigma_rad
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
    /// recomputed (a file is input), `earned` and the σ re-judged.
    pub fn reconfigured(mut self, cfg: &ReadinessConfig) -> Self {
        self.cfg = cfg.clone();
        self.recent.retain(|v| v.is_finite());
        while self.recent.len() > cfg.window as usize {
            self.recent.pop_front();
        }
        self.sum_sq = self.recent.iter().map(|v| v * v).sum();
        self.earned = self.learned().is_ok();
        for v in self.sector_ms.iter_mut() {
            if !(v.is_finite() && *v >= 0.0) {
                *v = 0.0;
            }
        }
        self.sigma_rad = self.sigma_rad.filter(|s| !s.is_nan());
        self.sigma_ok = self
            .sigma_rad
            .is_some_and(|s| s.to_degrees() <= cfg.max_sigma_deg);
        self.sector_rms_rad = self.sector_rms_rad.filter(|s| !s.is_nan());
        self.sector_ok = self
            .sector_rms_rad
            .is_none_or(|s| s.to_degrees() <= cfg.max_innovation_rms_deg);
        // A saved model that passed is judged at once, not after a streak.
        self.input_ok = self.sigma_ok && self.sector_ok;
        self
    }

    /// `Ok` when ready at the newest input, else the first reason it is not.
    pub fn verdict(&self) -> Result<(), NotReady> {
        self.learned()?;
        if !self.sigma_ok {
            return Err(NotReady::Uncertain {
                sigma_deg: self.sigma_rad.unwrap_or(f64::INFINITY).to_degrees(),
                max_deg: self.cfg.max_sigma_deg,
            });
        }
        if !self.sector_ok {
            return Err(NotReady::SectorInnovation {
                rms_deg: self.sector_rms_rad.unwrap_or(f64::INFINITY).to_degrees(),
                max_deg: self.cfg.max_innovation_rms_deg,
            });
        }
        if !self.input_ok {
            return Err(NotReady::Resuming {
                have: self.streak,
                need: RESUME_AFTER_INPUTS,
            });
        }
        Ok(())
    }

    /// The rules that do not depend on the input passed, and the model has
    /// seen most of the heading circle (`SETTLED_SECTORS`): from then on,
    /// how fast a frozen copy's error grows measures ageing, not a model
    /// still learning headings it had not met.
    pub fn settled(&self) -> bool {
        self.learned().is_ok() && self.sectors_seen() >= Self::SETTLED_SECTORS
    }

    pub const SETTLED_SECTORS: usize = 8;

    /// How far the model has come at the newest input.
    pub fn standing(&self) -> Standing {
        if self.verdict().is_ok() {
            Standing::Ready
        } else if self.learned().is_ok() {
            Standing::Learned
        } else {
            Standing::Learning
        }
    }

    /// The rules that do not depend on the input: samples, sectors where
    /// asked for, the innovations.
    fn learned(&self) -> Result<(), NotReady> {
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
            max_sigma_deg: 3.0,
        }
    }

    fn raw_unc(parameter_rad2: f64) -> Uncertainty {
        Uncertainty {
            parameter_rad2,
            noise_rad2: 1f64.to_radians().powi(2),
        }
    }

    /// A model whose parameters leave `sigma_deg` here.
    fn unc(sigma_deg: f64) -> Uncertainty {
        raw_unc(sigma_deg.to_radians().powi(2))
    }

    /// The same input, as many times as a withheld heading needs to resume;
    /// the last change of verdict.
    fn settle(r: &mut Readiness, heading_rad: f64, sigma_deg: f64) -> Option<Result<(), NotReady>> {
        (0..RESUME_AFTER_INPUTS)
            .filter_map(|_| r.at_input(heading_rad, &unc(sigma_deg)))
            .last()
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
        assert!(matches!(r.verdict(), Err(NotReady::Uncertain { .. })));
        settle(&mut r, 0.1, 0.5);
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

    /// Trained with small innovations and no sector rule.
    fn learned_everywhere_said() -> Readiness {
        let mut r = Readiness::new(&ReadinessConfig {
            min_sectors: 0,
            ..cfg()
        });
        for _ in 0..24 {
            r.record(0.1, 0.5f64.to_radians());
        }
        r
    }

    #[test]
    fn given_a_trained_model_when_its_sigma_here_is_small_then_it_is_ready_whatever_the_sectors() {
        let mut r = learned_everywhere_said();
        assert_eq!(r.sectors_seen(), 1);
        assert!(matches!(
            r.verdict(),
            Err(NotReady::Uncertain { sigma_deg, .. }) if sigma_deg.is_infinite()
        ));
        assert_eq!(
            r.at_input(0.1, &unc(1.0)),
            None,
            "not at the first input: it must hold"
        );
        assert!(matches!(
            r.verdict(),
            Err(NotReady::Resuming { have: 1, need: 20 })
        ));
        assert_eq!(settle(&mut r, 0.1, 1.0), Some(Ok(())));
        assert_eq!(r.verdict(), Ok(()));
    }

    #[test]
    fn given_ready_when_the_vehicle_turns_where_the_model_has_not_been_then_heading_is_withheld_with_hysteresis(
    ) {
        let mut r = learned_everywhere_said();
        settle(&mut r, 0.1, 1.0);
        // Up to 1.5 × 3° it holds: no flicker on a σ near the threshold.
        assert_eq!(r.at_input(0.1, &unc(4.0)), None);
        assert_eq!(r.verdict(), Ok(()));
        let change = r.at_input(0.1, &unc(4.6));
        assert!(
            matches!(change, Some(Err(NotReady::Uncertain { sigma_deg, max_deg: 3.0 }))
                if (sigma_deg - 4.6).abs() < 1e-9),
            "{change:?}"
        );
        let why = r.verdict().unwrap_err().to_string();
        assert!(
            why.contains("4.60°") && why.contains("not learned here"),
            "{why}"
        );
        // Withheld, it must come back below the threshold itself.
        assert_eq!(r.at_input(0.1, &unc(3.5)), None);
        assert!(r.verdict().is_err());
        // ... and stay below it for a while: one good input between bad ones
        // does not restart the output.
        for _ in 0..5 {
            assert_eq!(r.at_input(0.1, &unc(2.9)), None);
            assert_eq!(r.at_input(0.1, &unc(3.5)), None);
        }
        assert_eq!(settle(&mut r, 0.1, 2.9), Some(Ok(())));
    }

    #[test]
    fn an_unknown_variance_is_not_ready_and_a_saved_sigma_is_judged_at_once() {
        let mut r = learned_everywhere_said();
        r.at_input(0.1, &raw_unc(f64::NAN));
        assert!(r.verdict().is_err());
        r.at_input(0.1, &raw_unc(-1.0));
        assert!(r.verdict().is_err());
        settle(&mut r, 0.1, 1.0);
        assert_eq!(r.verdict(), Ok(()));
        let json = serde_json::to_string(&r).unwrap();
        let back: Readiness = serde_json::from_str(&json).unwrap();
        assert_eq!(back.reconfigured(&r.cfg).verdict(), Ok(()));
        let stricter = ReadinessConfig {
            max_sigma_deg: 0.5,
            min_sectors: 0,
            ..cfg()
        };
        assert!(r.clone().reconfigured(&stricter).verdict().is_err());
    }

    #[test]
    fn a_state_saved_without_a_sigma_loads_and_waits_for_the_first_input() {
        let r = learned_everywhere_said();
        let mut value = serde_json::to_value(&r).unwrap();
        let obj = value.as_object_mut().unwrap();
        obj.remove("sigma_rad");
        obj.remove("sigma_ok");
        let mut back: Readiness = serde_json::from_value(value).unwrap();
        assert!(back.verdict().is_err());
        settle(&mut back, 0.1, 1.0);
        assert_eq!(back.verdict(), Ok(()));
    }

    #[test]
    fn given_a_confident_model_when_its_errors_in_this_sector_were_large_then_heading_is_withheld_there(
    ) {
        let mut r = learned_everywhere_said();
        // Learned at 0.1 rad; in the sector at 100° it was 8° off before learning.
        for _ in 0..10 {
            r.record(100f64.to_radians(), 8f64.to_radians());
        }
        for _ in 0..90 {
            r.record(0.1, 0.3f64.to_radians());
        }
        assert_eq!(settle(&mut r, 0.1, 0.5), Some(Ok(())));
        let change = r.at_input(100f64.to_radians(), &unc(0.5));
        assert!(
            matches!(change, Some(Err(NotReady::SectorInnovation { rms_deg, max_deg: 2.0 }))
                if (rms_deg - 8.0).abs() < 0.01),
            "{change:?}"
        );
        let why = r.verdict().unwrap_err().to_string();
        assert!(why.contains("before learning"), "{why}");
        // A sector it has no errors in is judged by the model alone.
        assert_eq!(settle(&mut r, -2.0, 1.0), Some(Ok(())));
    }
}
