//! The compensator of Liu, Huang and Xu (2008): a feed-forward network from
//! the raw heading to the true heading, with weights trained by the global
//! extended Kalman filter (GEKF), made to learn online.
//!
//! # Model
//! One scalar input, the raw heading `m` (tilt-compensated magnetic heading
//! plus declination), normalised to `u = wrap_pi(m) / π ∈ (−1, 1]`; `s`
//! sigmoid hidden neurons; one linear output, the compensated heading in
//! radians:
//!
//! ```text
//! h(w, u) = c + Σⱼ vⱼ σ(aⱼ u + bⱼ),   σ(z) = 1 / (1 + e^−z)
//! w = [a₀ … a_{s−1} | b₀ … b_{s−1} | v₀ … v_{s−1} | c]   (3s + 1 weights)
//! ```
//!
//! The output only has to be right modulo 2π: the net learns the unwrapped
//! ramp from raw to true heading, the innovation is taken the short way
//! round, and the output is wrapped to (−π, π]. The two ends of `(−1, 1]`
//! are neighbours on the circle but as far apart as can be for the net, so
//! its input is extended periodically past the seam at ±180°, and samples
//! near it are learned on both sides (the `network` module).
//!
//! # Why it learns online as well as offline
//! The weights are the state of a Kalman filter with a random-walk model and
//! the net as its measurement function (the `ekf` module). The paper trains
//! offline for many epochs; here each accepted sample is stored in a replay
//! buffer split by heading sector, and followed by a bounded number of EKF
//! updates on buffered samples (the `buffer` module), so that the whole lap
//! stays in the model at a bounded cost per sample. Process noise and a
//! floor on `diag(P)` keep the revisits from collapsing `P`; an innovation
//! gate keeps outliers out, and a rejected sample leaves the model exactly
//! as it was.
//!
//! # What `predict` reports
//! The net's heading with variance `H P Hᵀ + max(R̂, sigma_floor²)`, `R̂`
//! estimated from the innovations of new samples. Sigmoids are not local,
//! and far from the headings trained the net can be worse than raw, so
//! there the output is blended towards a fallback, the raw heading plus the
//! heading-independent part of the error, by how much training nearby
//! headings have seen (the `blend` module).
//!
//! # Initialisation
//! Deterministic from `seed`: hidden centres spread evenly over the extended
//! input range, both ends included (that is where the seam needs flexibility),
//! with seeded jitter, slopes chosen so neighbouring sigmoids overlap, and
//! the output layer fitted by least squares to the identity `h = πu`, which
//! is already consistent across the seam (`h(u − 2) = h(u) − 2π`). An
//! untrained net therefore returns the raw heading, which is the best guess
//! without data, instead of the arbitrary headings of the paper's random
//! initialisation, and the ramp is shared by all neurons so each of them
//! keeps slope and curvature to learn the deviation with.

mod blend;
mod buffer;
mod ekf;
mod network;
mod state;
#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

use crate::estimator::compensator::gate::{Gate, GateRule};

use super::{CompInput, Compensator, Estimate, ModelState, TrainOutcome, Uncertainty};
use crate::estimator::angle;
use crate::estimator::config_check::{ConfigError, Section};
use blend::trust_at_bins;
use buffer::{ReplayBuffer, Sample};
use ekf::Update;
use network::{initial_weights, normalise};
use state::PaperNetState;

pub use state::InvalidPaperState;

/// Bins of raw heading (10° each) in which the blend counts training.
const BLEND_BINS: usize = 36;

/// Largest accepted `hidden`.
pub const MAX_HIDDEN: usize = 64;
const MAX_WEIGHTS: usize = 3 * MAX_HIDDEN + 1;

/// Configuration of the paper's network (`[compensator.paper]`). Angles in
/// degrees here, at the edge; radians inside.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PaperConfig {
    /// Sigmoid neurons in the hidden layer.
    pub hidden: usize,
    /// Measurement noise standard deviation `√R` of the EKF, degrees.
    pub r_deg: f64,
    /// Initial variance of every weight, and the ceiling `Q` saturates at.
    /// Output weights are in radians, input weights per unit of `u`.
    pub p0: f64,
    /// Process noise `q` added to `diag(P)` on every EKF update.
    pub q: f64,
    /// Floor of `diag(P)`.
    pub p_min: f64,
    /// Replay buffer capacity, samples (rounded down to a multiple of
    /// `buffer_sectors`); 0 disables revisits.
    pub buffer: usize,
    /// Heading sectors the replay buffer and the gate's warm-up are split into.
    pub buffer_sectors: usize,
    /// EKF updates on buffered samples after each accepted new sample.
    pub revisit_per_sample: usize,
    /// Innovation gate, in standard deviations of the predicted innovation.
    pub gate_sigma: f64,
    /// Accepted samples a heading sector needs before its samples are gated.
    pub gate_after: u64,
    /// Consecutive rejections after which the next sample is accepted anyway.
    pub gate_reopen_after: u32,
    /// Length, in new samples, of the EWMA that estimates `R̂`.
    pub innovation_window: u32,
    /// Floor of the reported standard deviation, degrees.
    pub sigma_floor_deg: f64,
    /// Seed of the weight initialisation.
    pub seed: u64,
    /// Width `μ` of the periodic extension past the input seam, degrees: the
    /// net's domain is `u ∈ [−1 − μ, 1 + μ]` (μ in units of `u`, 180° = 1), and
    /// a sample within it of ±180° is also learned at its image on the other
    /// side; 0 gives the paper's plain `(−1, 1]`.
    pub seam_overlap_deg: f64,
    /// Accepted new samples a 10° bin of raw heading needs before the net is
    /// trusted fully near it; below, `predict` blends towards the fallback
    /// (raw plus the constant part of the error). 0 trusts the net everywhere.
    pub blend_full_after: u64,
    /// How far from trained headings the net is trusted, degrees: fully
    /// within half of it, not at all beyond it, linearly in between.
    pub blend_reach_deg: f64,
    /// Length, in accepted samples of one sector, of the EWMA of the raw
    /// heading's error there, from which the fallback's constant is taken.
    pub fallback_window: u32,
}

impl Default for PaperConfig {
    fn default() -> Self {
        PaperConfig {
            hidden: 10,
            r_deg: 1.0,
            p0: 0.01,
            q: 1e-8,
            p_min: 1e-9,
            buffer: 600,
            buffer_sectors: 12,
            revisit_per_sample: 2,
            gate_sigma: 5.0,
            gate_after: 50,
            gate_reopen_after: 50,
            innovation_window: 200,
            sigma_floor_deg: 0.2,
            seed: 0x6D61_6762_7269_6467,
            seam_overlap_deg: 30.0,
            blend_full_after: 5,
            blend_reach_deg: 120.0,
            fallback_window: 200,
        }
    }
}

const KEY: &str = "compensator.paper";

const SECTION: Section = Section(KEY);

impl PaperConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// The first bad value, with its full key and what would be accepted.
    pub fn validate(&self) -> Result<(), ConfigError> {
        SECTION.check_range("hidden", self.hidden, 1, MAX_HIDDEN)?;
        SECTION.check_range("r_deg", self.r_deg, 1e-3, 90.0)?;
        SECTION.check_range("p0", self.p0, 1e-6, 1e6)?;
        SECTION.check_range("q", self.q, 0.0, self.p0 * 1e-2)?;
        SECTION.check_range("p_min", self.p_min, 0.0, self.p0 * 1e-2)?;
        SECTION.check_range("buffer", self.buffer, 0, 100_000)?;
        SECTION.check_range("buffer_sectors", self.buffer_sectors, 1, 360)?;
        if self.buffer != 0 && self.buffer < self.buffer_sectors {
            return Err(ConfigError::new(
                format!("{KEY}.buffer"),
                self.buffer,
                format!(
                    "must be 0 or at least buffer_sectors ({})",
                    self.buffer_sectors
                ),
            ));
        }
        SECTION.check_range("revisit_per_sample", self.revisit_per_sample, 0, 16)?;
        SECTION.check_range("gate_sigma", self.gate_sigma, 1.0, 1e6)?;
        SECTION.check_range("gate_reopen_after", self.gate_reopen_after, 1, u32::MAX)?;
        SECTION.check_range("innovation_window", self.innovation_window, 1, 1_000_000)?;
        SECTION.check_range("sigma_floor_deg", self.sigma_floor_deg, 1e-4, 90.0)?;
        SECTION.check_range("seam_overlap_deg", self.seam_overlap_deg, 0.0, 90.0)?;
        SECTION.check_range("blend_full_after", self.blend_full_after, 0, 1_000_000)?;
        SECTION.check_range("blend_reach_deg", self.blend_reach_deg, 10.0, 180.0)?;
        SECTION.check_range("fallback_window", self.fallback_window, 1, 1_000_000)?;
        Ok(())
    }

    fn r_rad2(&self) -> f64 {
        self.r_deg.to_radians().powi(2)
    }

    fn variance_floor_rad2(&self) -> f64 {
        self.sigma_floor_deg.to_radians().powi(2)
    }

    /// `μ`, the periodic extension in units of `u`.
    fn seam_overlap(&self) -> f64 {
        self.seam_overlap_deg / 180.0
    }
}

/// Counters, so that nothing the filter refuses is hidden.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct PaperStats {
    /// `train` calls with a finite heading and reference.
    pub new_samples: u64,
    /// New samples the EKF learned from.
    pub accepted: u64,
    /// New samples rejected by the innovation gate.
    pub rejected_gate: u64,
    /// Times the gate was forced open after `gate_reopen_after` rejections.
    pub gate_reopened: u64,
    /// `train` calls skipped because the heading or the reference was NaN or infinite.
    pub non_finite: u64,
    /// Updates skipped because they would have made the weights or `P` non-finite.
    pub numeric_skipped: u64,
    /// EKF updates on buffered samples.
    pub revisits: u64,
    /// Extra EKF updates at the image, across the seam, of a sample within
    /// `seam_overlap_deg` of ±180° (new and revisited).
    pub seam_images: u64,
}

/// The paper's network and its GEKF, online. See the module docs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PaperNetState")]
pub struct PaperNet {
    cfg: PaperConfig,
    /// Weights `[a | b | v | c]`, see the module docs.
    w: Vec<f64>,
    /// Weight covariance, (3s + 1)², row-major, symmetric.
    p: Vec<f64>,
    buffer: ReplayBuffer,
    /// Accepted new samples per heading sector, for the gate's warm-up.
    coverage: Vec<u64>,
    /// `R̂`: EWMA of `ν² − H P Hᵀ` over new samples, rad², floored at 0 (a
    /// state saved before may hold a negative one; it is floored where used).
    innovation_var: f64,
    /// The fallback's evidence: per heading sector, the EWMA of the unit
    /// vector `(cos e, sin e)` of the raw heading's error `e = diff(d, m)`.
    fallback_error: Vec<[f64; 2]>,
    /// The fallback's constant: the circular mean over sectors of
    /// `fallback_error`, so that the headings the vehicle dwelt at do not
    /// outweigh the others; cached for `predict`.
    fallback_offset: f64,
    /// EWMA of the fallback's squared pre-update innovations, rad².
    fallback_var: f64,
    /// Accepted new samples per 10° bin of raw heading, for the blend.
    blend_counts: Vec<u64>,
    /// The net's weight at each bin centre, derived from `blend_counts`
    /// (see [`trust_at_bins`]) and kept so that `predict` stays O(1).
    #[serde(skip)]
    trust: Vec<f64>,
    #[serde(rename = "consecutive_rejections")]
    gate: Gate,
    stats: PaperStats,
}

impl PaperNet {
    fn gate_rule(&self) -> GateRule {
        GateRule {
            after: self.cfg.gate_after,
            reopen_after: self.cfg.gate_reopen_after,
        }
    }

    /// A fresh, untrained net (it returns about the raw heading).
    ///
    /// The configuration should have passed [`PaperConfig::validate`]; the
    /// sizes are clamped to its ranges so that this cannot fail, and other
    /// bad values make updates that are skipped and counted, not panics.
    pub fn new(cfg: &PaperConfig) -> PaperNet {
        let mut cfg = cfg.clone();
        cfg.hidden = cfg.hidden.clamp(1, MAX_HIDDEN);
        cfg.buffer_sectors = cfg.buffer_sectors.clamp(1, 360);
        cfg.buffer = cfg.buffer.min(100_000);
        cfg.innovation_window = cfg.innovation_window.max(1);
        cfg.fallback_window = cfg.fallback_window.max(1);
        if !(10.0..=180.0).contains(&cfg.blend_reach_deg) {
            cfg.blend_reach_deg = PaperConfig::default().blend_reach_deg;
        }
        if !(0.0..=90.0).contains(&cfg.seam_overlap_deg) {
            cfg.seam_overlap_deg = 0.0;
        }
        let n = 3 * cfg.hidden + 1;
        let mut p = vec![0.0; n * n];
        for i in 0..n {
            p[i * n + i] = cfg.p0;
        }
        PaperNet {
            w: initial_weights(cfg.hidden, cfg.seed, cfg.seam_overlap()),
            p,
            buffer: ReplayBuffer::new(cfg.buffer, cfg.buffer_sectors),
            coverage: vec![0; cfg.buffer_sectors],
            innovation_var: cfg.r_rad2(),
            fallback_error: vec![[0.0; 2]; cfg.buffer_sectors],
            fallback_offset: 0.0,
            fallback_var: cfg.r_rad2(),
            blend_counts: vec![0; BLEND_BINS],
            trust: trust_at_bins(&cfg, &[0; BLEND_BINS]),
            gate: Gate::default(),
            stats: PaperStats::default(),
            cfg,
        }
    }

    pub fn config(&self) -> &PaperConfig {
        &self.cfg
    }

    pub fn stats(&self) -> PaperStats {
        self.stats
    }

    /// `R̂`, the running estimate of the innovation variance, rad².
    pub fn innovation_variance(&self) -> f64 {
        self.innovation_var
    }

    /// The weights `[a | b | v | c]`.
    pub fn weights(&self) -> &[f64] {
        &self.w
    }

    /// The weight covariance, row-major, `weights().len()` squared.
    pub fn covariance(&self) -> &[f64] {
        &self.p
    }

    fn n(&self) -> usize {
        self.w.len()
    }
}

impl Compensator for PaperNet {
    fn name(&self) -> &'static str {
        "paper"
    }

    fn save(&self) -> ModelState {
        ModelState::Paper(self.clone())
    }

    fn frozen(&self) -> Box<dyn Compensator> {
        Box::new(self.clone())
    }

    /// The wrapped net output; a non-finite raw heading gives a NaN heading
    /// with infinite variance.
    fn predict(&self, x: &CompInput) -> Estimate {
        let m = x.raw_heading_rad;
        if !m.is_finite() {
            return Estimate {
                heading_rad: f64::NAN,
                variance_rad2: f64::INFINITY,
            };
        }
        let (y, hph) = self.output_with_variance(m);
        let floor = self.cfg.variance_floor_rad2();
        let var_net = hph + self.innovation_var.max(floor);
        let c = self.confidence(m);
        if c >= 1.0 {
            return Estimate {
                heading_rad: angle::wrap_pi(y),
                variance_rad2: var_net,
            };
        }
        Estimate {
            heading_rad: self.blend(m, y, c),
            variance_rad2: c * var_net + (1.0 - c) * self.fallback_var.max(floor),
        }
    }

    /// The net's own `H P Hᵀ` where it has been trained (the blend's weight
    /// `c`), and an untrained net's `H P₀ Hᵀ` where not: there the
    /// fallback's variance, measured only where the vehicle was, says
    /// nothing of the heading-dependent error, and sigmoids trained
    /// elsewhere shrink `P` here too without having seen this heading. The
    /// noise is `max(R̂, floor)`.
    fn predicted_uncertainty(&self, x: &CompInput) -> Uncertainty {
        let m = x.raw_heading_rad;
        if !m.is_finite() {
            return Uncertainty {
                parameter_rad2: f64::INFINITY,
                noise_rad2: 0.0,
            };
        }
        let (_, hph, hh) = self.output_with_spreads(m);
        let c = self.confidence(m).clamp(0.0, 1.0);
        Uncertainty {
            parameter_rad2: c * hph + (1.0 - c) * hph.max(self.cfg.p0 * hh),
            noise_rad2: self.innovation_var.max(self.cfg.variance_floor_rad2()),
        }
    }

    /// One new sample, then the revisits. A non-finite heading or reference
    /// is skipped and counted (innovation NaN, not accepted).
    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
        let m = x.raw_heading_rad;
        if !(m.is_finite() && reference_rad.is_finite()) {
            self.stats.non_finite += 1;
            return TrainOutcome {
                innovation_rad: f64::NAN,
                accepted: false,
            };
        }
        self.stats.new_samples += 1;
        let u = normalise(m);
        let sector = angle::sector(m, self.coverage.len());
        // Tested once this sample's sector has been learned.
        let check = self.gate.check(self.gate_rule(), self.coverage[sector]);
        let gate = check
            .tested
            .then(|| self.cfg.r_rad2().max(self.innovation_var));
        // What `predict` said before this sample, for the innovation reported.
        let said = self.blend(m, self.net_output(m), self.confidence(m));
        let reported = angle::diff(reference_rad, said);
        let (innovation, hph) = match self.ekf_update(u, reference_rad, gate) {
            Update::Gated => {
                self.stats.rejected_gate += 1;
                self.gate.refused();
                return TrainOutcome {
                    innovation_rad: reported,
                    accepted: false,
                };
            }
            Update::Numeric => {
                self.stats.numeric_skipped += 1;
                return TrainOutcome {
                    innovation_rad: reported,
                    accepted: false,
                };
            }
            Update::Accepted { innovation, hph } => (innovation, hph),
        };
        self.stats.accepted += 1;
        self.coverage[sector] = self.coverage[sector].saturating_add(1);
        self.record_innovation(innovation, hph);
        self.learn_fallback(m, reference_rad, sector);
        let bin = angle::sector(m, BLEND_BINS);
        if let Some(n) = self.blend_counts.get_mut(bin) {
            *n = n.saturating_add(1);
            // Trust changes only until the bin is full.
            if *n <= self.cfg.blend_full_after {
                self.trust = trust_at_bins(&self.cfg, &self.blend_counts);
            }
        }
        if check.reopening {
            self.stats.gate_reopened += 1;
            self.innovation_var = self.innovation_var.max(innovation * innovation);
        }
        self.gate.learned();
        self.learn_seam_image(u, reference_rad);
        self.buffer.push(sector, Sample { u, reference_rad });
        for _ in 0..self.cfg.revisit_per_sample {
            let Some(s) = self.buffer.next_revisit() else {
                break;
            };
            self.stats.revisits += 1;
            if let Update::Numeric = self.ekf_update(s.u, s.reference_rad, None) {
                self.stats.numeric_skipped += 1;
            }
            self.learn_seam_image(s.u, s.reference_rad);
        }
        TrainOutcome {
            innovation_rad: reported,
            accepted: true,
        }
    }
}
