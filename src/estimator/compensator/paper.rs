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
//! The map from raw to true heading, `m ↦ m − δ`, is continuous on the
//! circle, but a one-input net sees a jump at the input seam (`m = ±π`, due
//! south). It does not need to model the jump: the output only has to be
//! right modulo 2π, so the net learns the unwrapped ramp, from about
//! −π − δ(±π) at `u → −1` to about π − δ(±π) at `u = 1`, 2π apart. Training
//! makes that consistent because the innovation is the short way round,
//! `angle::diff(d, h)`, and the output is wrapped to (−π, π].
//!
//! # The seam: a periodic extension of the input
//! The two ends of `(−1, 1]` are neighbours on the circle but as far apart
//! as can be for the net, so what one end learns never reaches the other: a
//! vehicle that trained at raw −170° and reads +179° in the outage would get
//! an untrained output. The net's domain is therefore extended to
//! `u ∈ [−1 − μ, 1 + μ]` (`μ = seam_overlap_deg / 180°`), its hidden centres
//! span the whole of it, and an accepted sample within `μ` of the seam is
//! learned twice, new and on every revisit: at `u` and at its image `u ∓ 2`,
//! whose target is `d ∓ 2π`, the same through the wrapped innovation. What is
//! learned just below +180° then sits, as its image, just past −180° on the
//! same smooth net, and `predict`, at `u ∈ (−1, 1]`, interpolates between the
//! two sides. The image update is not gated again (the sample has passed),
//! so a sample near the seam costs one EKF update more.
//!
//! # Training: GEKF
//! The weights are the state of a Kalman filter with a random-walk model and
//! the net as its measurement function:
//!
//! ```text
//! ν = diff(d, h(w, u))             innovation, the short way round
//! H = ∂h/∂w                        analytic Jacobian, 1 × (3s + 1)
//! S = H P Hᵀ + R                   innovation variance (scalar)
//! K = P Hᵀ / S                     gain
//! w ← w + K ν
//! P ← P − K H P + Q                (Q = q I, saturating at diag(P) = p0;
//!                                   then diag(P) floored at p_min)
//! ```
//!
//! `P − K H P = P − (P Hᵀ)(P Hᵀ)ᵀ / S` is applied as a rank-one downdate with
//! `g = P Hᵀ / √S`, so `P` stays exactly symmetric (`gᵢ gⱼ = gⱼ gᵢ`).
//!
//! # Online, and as good as offline training
//! The paper trains offline for many epochs. Online, each accepted sample is
//! stored in a bounded replay buffer, and every new sample is followed by
//! `revisit_per_sample` further EKF updates on buffered samples, taken by a
//! cursor that cycles through the whole buffer. The buffer is split into
//! heading sectors (of the raw heading), each a ring of the most recent
//! samples in that sector: a long straight leg then refreshes only its own
//! sector instead of flushing the rest of the circle out of the buffer, so
//! the revisits keep the whole lap in the model. The cost per `train` call is
//! bounded: `1 + revisit_per_sample` updates of O((3s + 1)²), twice that
//! for samples near the seam (see above). A rejected
//! sample is neither stored nor followed by revisits: the model is left
//! exactly as it was.
//!
//! # Keeping P from collapsing
//! Revisits count each sample several times, which would shrink `P` as if
//! the data were several times more plentiful, until the filter stopped
//! learning. Two things counter it: the process noise `Q = q I` added on
//! every update (a random walk on the weights, which is also what lets the
//! model follow slow change), and a floor `p_min` on the diagonal. Both add
//! to the diagonal, which keeps `P` positive definite. `Q` saturates so that
//! no variance grows past `p0`, against wind-up in directions the data does
//! not excite.
//!
//! # Gating
//! A new sample is rejected, and the model left untouched, when
//! `ν² > gate_sigma² · (H P Hᵀ + max(R, R̂))`, once its heading sector holds
//! `gate_after` accepted samples: an untrained net can be 15°+ off, and the
//! gate must not lock out headings it has not learned yet. `R̂` joins `R` so
//! that the gate follows the error actually seen rather than the configured
//! one. After `gate_reopen_after` consecutive rejections the next sample is
//! accepted unconditionally and `R̂` is raised to its squared innovation: a
//! model that is wrong for that long must say so, and relearn.
//!
//! # Variance
//! `predict` reports `H P Hᵀ + max(R̂, sigma_floor²)`. `R̂` is estimated from
//! the pre-update innovations of new samples (never revisits, whose
//! innovations the model has already been fitted to), as an EWMA of
//! `ν² − H P Hᵀ` (innovation-based adaptive estimation): the expected `ν²`
//! is `H P Hᵀ + R`, so taking the weights' share out keeps `H P Hᵀ + R̂`
//! equal to the mean squared innovation instead of counting the weight
//! uncertainty twice. Where the net has seen data, `R̂` dominates; where it
//! has not, `H P Hᵀ` is large, and says so.
//!
//! # Unseen headings: a blend with a fallback
//! Sigmoids are not local: training in a few sectors moves the output
//! everywhere, and far from the data it can be worse than raw. The best
//! guess there is the raw heading plus the heading-independent part of the
//! error (mounting yaw, declination error): the fallback `m + ē`, with `ē`
//! the circular mean over heading sectors of each sector's EWMA of
//! `diff(d, m)` (sector-balanced, so that where the vehicle dwelt does not
//! outweigh the rest). `predict` returns `lerp(m + ē, h, c)` on the circle,
//! with variance `c · var_net + (1 − c) · var_fallback`, `var_fallback` the
//! EWMA of the fallback's own squared innovations (floored). The net's
//! weight `c` comes from accepted samples per 10° bin: each bin's
//! `1 − (1 − n/blend_full_after)²`, spread by a reach kernel (full within
//! `blend_reach_deg / 2`, none past it), and interpolated between bin
//! centres, so it is continuous in `m` and moves by at most
//! `2 / blend_full_after` per sample. Within `μ` of the seam the net's
//! output is itself blended with its image, which makes it continuous at
//! ±180° even where the two ends have not been trained alike. The
//! innovation `train` reports is against what `predict` said; the gate and
//! `R̂` use the net's own.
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

use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

use super::{CompInput, Compensator, Estimate, ModelState, TrainOutcome, Uncertainty};
use crate::estimator::angle;
use crate::estimator::config_check::{ConfigError, Section};
use crate::estimator::rng::SplitMix64;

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

/// One stored training sample: the normalised input and its reference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
struct Sample {
    u: f64,
    reference_rad: f64,
}

/// Replay buffer: `sectors` rings of `per_sector` slots, laid out
/// contiguously, and a cursor that visits every filled slot in turn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct ReplayBuffer {
    per_sector: usize,
    slots: Vec<Sample>,
    /// Filled slots in each sector.
    len: Vec<usize>,
    /// Next slot to overwrite in each sector (the oldest once full).
    next: Vec<usize>,
    /// Flat index of the next slot to revisit.
    cursor: usize,
}

impl ReplayBuffer {
    fn new(capacity: usize, sectors: usize) -> Self {
        let per_sector = capacity / sectors.max(1);
        ReplayBuffer {
            per_sector,
            slots: vec![Sample::default(); per_sector * sectors],
            len: vec![0; sectors],
            next: vec![0; sectors],
            cursor: 0,
        }
    }

    fn sectors(&self) -> usize {
        self.len.len()
    }

    fn push(&mut self, sector: usize, s: Sample) {
        if self.per_sector == 0 || sector >= self.sectors() {
            return;
        }
        let at = self.next[sector];
        self.slots[sector * self.per_sector + at] = s;
        self.next[sector] = (at + 1) % self.per_sector;
        self.len[sector] = (self.len[sector] + 1).min(self.per_sector);
    }

    /// The next filled slot after the cursor; at most one jump per sector.
    fn next_revisit(&mut self) -> Option<Sample> {
        let total = self.slots.len();
        if total == 0 {
            return None;
        }
        for _ in 0..=self.sectors() {
            let sector = self.cursor / self.per_sector;
            if self.cursor % self.per_sector < self.len[sector] {
                let s = self.slots[self.cursor];
                self.cursor = (self.cursor + 1) % total;
                return Some(s);
            }
            self.cursor = ((sector + 1) % self.sectors()) * self.per_sector;
        }
        None
    }

    fn is_consistent(&self) -> bool {
        let sectors = self.sectors();
        sectors >= 1
            && self.next.len() == sectors
            && self.slots.len() == self.per_sector * sectors
            && (self.slots.is_empty() || self.cursor < self.slots.len())
            && self.len.iter().all(|&l| l <= self.per_sector)
            && self.next.iter().all(|&n| n < self.per_sector.max(1))
            && self
                .slots
                .iter()
                .all(|s| s.u.is_finite() && s.reference_rad.is_finite())
    }
}

/// What one EKF update did.
enum Update {
    /// Learned; also carries the pre-update `H P Hᵀ`.
    Accepted { innovation: f64, hph: f64 },
    /// Rejected by the innovation gate; the model is untouched.
    Gated,
    /// Skipped: the update would have made the weights or `P` non-finite.
    Numeric,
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
    consecutive_rejections: u32,
    stats: PaperStats,
}

/// The serialised form of [`PaperNet`], checked before it becomes one.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PaperNetState {
    cfg: PaperConfig,
    w: Vec<f64>,
    p: Vec<f64>,
    buffer: ReplayBuffer,
    coverage: Vec<u64>,
    innovation_var: f64,
    fallback_error: Vec<[f64; 2]>,
    fallback_offset: f64,
    fallback_var: f64,
    blend_counts: Vec<u64>,
    consecutive_rejections: u32,
    stats: PaperStats,
}

/// A persisted [`PaperNet`] that does not fit its own configuration.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid paper compensator state: {0}")]
pub struct InvalidPaperState(String);

impl TryFrom<PaperNetState> for PaperNet {
    type Error = InvalidPaperState;

    fn try_from(st: PaperNetState) -> Result<Self, Self::Error> {
        let bad = |what: &str| Err(InvalidPaperState(what.to_string()));
        if let Err(e) = st.cfg.validate() {
            return Err(InvalidPaperState(e.to_string()));
        }
        let n = 3 * st.cfg.hidden + 1;
        if st.w.len() != n || st.w.iter().any(|x| !x.is_finite()) {
            return bad("weights: wrong count or not finite");
        }
        if st.p.len() != n * n || st.p.iter().any(|x| !x.is_finite()) {
            return bad("covariance: wrong size or not finite");
        }
        for i in 0..n {
            if st.p[i * n + i] <= 0.0 {
                return bad("covariance: non-positive variance");
            }
            for j in 0..i {
                if st.p[i * n + j] != st.p[j * n + i] {
                    return bad("covariance: not symmetric");
                }
            }
        }
        if st.buffer.sectors() != st.cfg.buffer_sectors
            || st.buffer.per_sector != st.cfg.buffer / st.cfg.buffer_sectors
            || !st.buffer.is_consistent()
        {
            return bad("replay buffer: does not match the configuration");
        }
        let cov = nalgebra::DMatrix::from_row_slice(n, n, &st.p);
        if cov.cholesky().is_none() {
            return bad("covariance: not positive definite");
        }
        if st.coverage.len() != st.cfg.buffer_sectors {
            return bad("coverage: wrong sector count");
        }
        // `R̂` is floored at 0 now, but a state saved before may hold a
        // negative one: only finite is required.
        if !st.innovation_var.is_finite() {
            return bad("innovation variance: not finite");
        }
        let unit = |v: &[f64; 2]| v.iter().all(|x| x.is_finite()) && v[0].hypot(v[1]) <= 1.0 + 1e-9;
        if st.fallback_error.len() != st.cfg.buffer_sectors || !st.fallback_error.iter().all(unit) {
            return bad("fallback errors: wrong sector count, or not unit vectors");
        }
        if !(st.fallback_offset.is_finite()
            && st.fallback_var.is_finite()
            && st.fallback_var >= 0.0)
        {
            return bad("fallback offset or variance: negative or not finite");
        }
        if st.blend_counts.len() != BLEND_BINS {
            return bad("blend counts: wrong bin count");
        }
        let trust = trust_at_bins(&st.cfg, &st.blend_counts);
        Ok(PaperNet {
            cfg: st.cfg,
            w: st.w,
            p: st.p,
            buffer: st.buffer,
            coverage: st.coverage,
            innovation_var: st.innovation_var,
            fallback_error: st.fallback_error,
            fallback_offset: st.fallback_offset,
            fallback_var: st.fallback_var,
            blend_counts: st.blend_counts,
            trust,
            consecutive_rejections: st.consecutive_rejections,
            stats: st.stats,
        })
    }
}

#[inline]
fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// `u = wrap_pi(m) / π ∈ (−1, 1]`: the input seam is at ±π.
#[inline]
fn normalise(m: f64) -> f64 {
    angle::wrap_pi(m) / PI
}

/// The other point of the extended domain `[−1 − μ, 1 + μ]` that stands for
/// the same heading as `u ∈ (−1, 1]`, if there is one: `u ∓ 2` within `μ`
/// of the seam. Its target is the reference `∓ 2π`, which the wrapped
/// innovation makes the reference itself.
#[inline]
fn seam_image(u: f64, mu: f64) -> Option<f64> {
    if u > 1.0 - mu {
        Some(u - 2.0)
    } else if u < mu - 1.0 {
        Some(u + 2.0)
    } else {
        None
    }
}

/// The net output `h(w, u)`, radians, not wrapped (the tests check the
/// Jacobian against it).
#[cfg(test)]
fn output(w: &[f64], s: usize, u: f64) -> f64 {
    let (a, rest) = w.split_at(s);
    let (b, rest) = rest.split_at(s);
    let (v, c) = rest.split_at(s);
    let mut y = c[0];
    for j in 0..s {
        y += v[j] * sigmoid(a[j] * u + b[j]);
    }
    y
}

/// The net output and, in `jac`, its analytic Jacobian `∂h/∂w`:
/// `∂h/∂aⱼ = vⱼ σⱼ(1 − σⱼ) u`, `∂h/∂bⱼ = vⱼ σⱼ(1 − σⱼ)`, `∂h/∂vⱼ = σⱼ`, `∂h/∂c = 1`.
fn output_and_jacobian(w: &[f64], s: usize, u: f64, jac: &mut [f64]) -> f64 {
    let (a, rest) = w.split_at(s);
    let (b, rest) = rest.split_at(s);
    let (v, c) = rest.split_at(s);
    let (ja, rest) = jac.split_at_mut(s);
    let (jb, rest) = rest.split_at_mut(s);
    let (jv, jc) = rest.split_at_mut(s);
    let mut y = c[0];
    for j in 0..s {
        let sj = sigmoid(a[j] * u + b[j]);
        y += v[j] * sj;
        let slope = v[j] * sj * (1.0 - sj);
        ja[j] = slope * u;
        jb[j] = slope;
        jv[j] = sj;
    }
    jc[0] = 1.0;
    y
}

/// `out = P x` for symmetric `P`, row by row.
fn sym_mat_vec(p: &[f64], n: usize, x: &[f64], out: &mut [f64]) {
    for (o, row) in out.iter_mut().zip(p.chunks_exact(n)) {
        *o = dot(row, x);
    }
}

/// Dot product with four independent partial sums, which the compiler can
/// keep in vector lanes (a single running sum would serialise the adds).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    (acc[0] + acc[2]) + (acc[1] + acc[3]) + tail
}

/// Deterministic initial weights: hidden units spread over the extended
/// domain `[−1 − μ, 1 + μ]` with seeded jitter, output layer fitted to the
/// identity `h = πu` there (which is consistent across the seam:
/// `h(u − 2) = h(u) − 2π`).
fn initial_weights(s: usize, seed: u64, mu: f64) -> Vec<f64> {
    let mut rng = SplitMix64::new(seed);
    let half = 1.0 + mu;
    let spacing = 2.0 * half / (s.max(2) - 1) as f64;
    let mut w = vec![0.0; 3 * s + 1];
    for j in 0..s {
        let slot = if s == 1 { 1.0 } else { j as f64 };
        let centre = -half + (slot + rng.uniform(-0.25, 0.25)) * spacing;
        // Slope 2/spacing: a sigmoid rises over about two spacings, so
        // neighbours overlap and their sum is a smooth ramp.
        let slope = 2.0 / spacing * rng.uniform(0.8, 1.2);
        w[j] = slope;
        w[s + j] = -slope * centre;
    }
    // Output layer by ridge least squares on a grid: (ΦᵀΦ + λI) θ = Φᵀ πu.
    let grid = 16 * s + 16;
    let m = s + 1;
    let mut ata = nalgebra::DMatrix::<f64>::zeros(m, m);
    let mut atb = nalgebra::DVector::<f64>::zeros(m);
    let mut phi = vec![0.0; m];
    for g in 0..grid {
        let u = half * (-1.0 + 2.0 * g as f64 / (grid - 1) as f64);
        for j in 0..s {
            phi[j] = sigmoid(w[j] * u + w[s + j]);
        }
        phi[s] = 1.0;
        for r in 0..m {
            atb[r] += phi[r] * PI * u;
            for c in 0..m {
                ata[(r, c)] += phi[r] * phi[c];
            }
        }
    }
    for r in 0..m {
        ata[(r, r)] += 1e-6 * grid as f64;
    }
    match ata.cholesky() {
        Some(ch) => {
            let theta = ch.solve(&atb);
            w[2 * s..].copy_from_slice(theta.as_slice());
        }
        // Unreachable with the ridge; the plain staircase is a fair ramp too.
        None => {
            for j in 0..s {
                w[2 * s + j] = 2.0 * PI / s as f64;
            }
            w[3 * s] = -PI;
        }
    }
    w
}

/// The net's weight at each bin centre: the largest, over bins `k`, of the
/// bin's own confidence `1 − (1 − nₖ/n_full)²` (rising fastest at first,
/// like `n/(n + n₀)`, but reaching 1, so that a well-trained region keeps no
/// share of the fallback's much larger variance) times a reach kernel of
/// the distance `d` between the centres: 1 within `blend_reach_deg / 2`, 0
/// beyond `blend_reach_deg`, linear in between. The net interpolates and
/// extrapolates a little between the headings it has seen; far from them,
/// its sigmoids say nothing, and the fallback takes over. O(bins²), run only
/// when a bin that is not yet full gains a sample.
fn trust_at_bins(cfg: &PaperConfig, counts: &[u64]) -> Vec<f64> {
    let bins = counts.len();
    let full = cfg.blend_full_after;
    if full == 0 {
        return vec![1.0; bins];
    }
    let own: Vec<f64> = counts
        .iter()
        .map(|&n| {
            let x = (n as f64 / full as f64).min(1.0);
            1.0 - (1.0 - x) * (1.0 - x)
        })
        .collect();
    let width = 360.0 / bins.max(1) as f64;
    let reach = cfg.blend_reach_deg;
    (0..bins)
        .map(|j| {
            own.iter()
                .enumerate()
                .filter(|&(_, &c)| c > 0.0)
                .map(|(k, &c)| {
                    let steps = j.abs_diff(k).min(bins - j.abs_diff(k));
                    let d = steps as f64 * width;
                    c * ((reach - d) / (0.5 * reach)).clamp(0.0, 1.0)
                })
                .fold(0.0, f64::max)
        })
        .collect()
}

impl PaperNet {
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
            consecutive_rejections: 0,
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

    /// One GEKF update on (u, d); `gate_var` is the measurement part of the
    /// gate's variance, `None` to accept unconditionally.
    fn ekf_update(&mut self, u: f64, d: f64, gate_var: Option<f64>) -> Update {
        let n = self.n();
        let s = self.cfg.hidden;
        let mut h_buf = [0.0; MAX_WEIGHTS];
        let mut ph_buf = [0.0; MAX_WEIGHTS];
        let h = &mut h_buf[..n];
        let ph = &mut ph_buf[..n];
        let y = output_and_jacobian(&self.w, s, u, h);
        // ν = d − h, the short way round.
        let innovation = angle::diff(d, y);
        // P Hᵀ and H P Hᵀ.
        sym_mat_vec(&self.p, n, h, ph);
        let hph = dot(h, ph);
        if let Some(gv) = gate_var {
            let g2 = self.cfg.gate_sigma * self.cfg.gate_sigma;
            if innovation * innovation > g2 * (hph + gv) {
                return Update::Gated;
            }
        }
        // S = H P Hᵀ + R.
        let s_inn = hph + self.cfg.r_rad2();
        if !(s_inn.is_finite() && s_inn > 0.0 && innovation.is_finite()) {
            return Update::Numeric;
        }
        // w ← w + K ν with K = P Hᵀ / S; P ← P − g gᵀ with g = P Hᵀ / √S.
        let gain = innovation / s_inn;
        let root = s_inn.sqrt().recip();
        let finite = ph
            .iter()
            .zip(&self.w)
            .all(|(&k, &wi)| (wi + k * gain).is_finite() && (k * root).is_finite());
        if !finite {
            return Update::Numeric;
        }
        for (wi, &k) in self.w.iter_mut().zip(ph.iter()) {
            *wi += k * gain;
        }
        for g in ph.iter_mut() {
            *g *= root;
        }
        for (row, &gi) in self.p.chunks_exact_mut(n).zip(ph.iter()) {
            for (pij, &gj) in row.iter_mut().zip(ph.iter()) {
                *pij -= gi * gj;
            }
        }
        self.condition_covariance();
        Update::Accepted { innovation, hph }
    }

    /// `P ← P + Q`, `Q = diag(qᵢ)` with `qᵢ = q` saturating so that no
    /// variance grows past `p0`, then `diag(P)` floored at `p_min`. Both only
    /// add to the diagonal, so `P` stays symmetric positive definite. The
    /// downdate never raises a variance, so `diag(P) ≤ p0` throughout, which
    /// bounds wind-up in directions the data does not excite (and every
    /// covariance, by Cauchy–Schwarz).
    fn condition_covariance(&mut self) {
        let n = self.n();
        let (q, lo, hi) = (self.cfg.q, self.cfg.p_min, self.cfg.p0);
        for i in 0..n {
            let d = self.p[i * n + i];
            let qi = q.min((hi - d).max(0.0));
            self.p[i * n + i] = (d + qi).max(lo);
        }
    }

    /// Learns an accepted sample once more at its image across the seam, if
    /// it has one, so that both ends of the extended domain carry what was
    /// seen there. Not gated again: the sample itself has passed.
    fn learn_seam_image(&mut self, u: f64, reference_rad: f64) {
        let Some(image) = seam_image(u, self.cfg.seam_overlap()) else {
            return;
        };
        self.stats.seam_images += 1;
        if let Update::Numeric = self.ekf_update(image, reference_rad, None) {
            self.stats.numeric_skipped += 1;
        }
    }

    /// The net's weight `c` at raw heading `m`: the trust at bin centres
    /// interpolated linearly on the circle, so that `c`, and with it the
    /// output, is continuous in `m`, also across ±180°.
    fn confidence(&self, m: f64) -> f64 {
        let bins = self.trust.len();
        if bins == 0 {
            return 1.0;
        }
        // Bin k covers [k, k + 1) in units of bins from north; its centre is
        // at k + ½.
        let x = angle::wrap_2pi(m) / TAU * bins as f64 - 0.5;
        let below = x.floor();
        let f = x - below;
        let k0 = if below < 0.0 {
            bins - 1
        } else {
            (below as usize).min(bins - 1)
        };
        let k1 = (k0 + 1) % bins;
        (1.0 - f) * self.trust[k0] + f * self.trust[k1]
    }

    /// The fallback for raw heading `m`: raw plus the constant part of the error.
    fn fallback(&self, m: f64) -> f64 {
        angle::wrap_pi(m + self.fallback_offset)
    }

    /// The blended heading for raw heading `m` and net output `y`, with the
    /// net's weight `c`.
    fn blend(&self, m: f64, y: f64, c: f64) -> f64 {
        if c >= 1.0 {
            angle::wrap_pi(y)
        } else {
            angle::lerp(self.fallback(m), y, c)
        }
    }

    /// Learns the fallback from an accepted sample in `sector` (counted in
    /// `coverage` already): its squared innovation into `fallback_var`, the
    /// raw error into the sector's mean, and the new constant.
    fn learn_fallback(&mut self, m: f64, reference_rad: f64, sector: usize) {
        let nu = angle::diff(reference_rad, self.fallback(m));
        let len = self
            .stats
            .accepted
            .clamp(1, u64::from(self.cfg.innovation_window));
        self.fallback_var += (nu * nu - self.fallback_var) / len as f64;
        let n = self.coverage.get(sector).copied().unwrap_or(0);
        let alpha = 1.0 / n.clamp(1, u64::from(self.cfg.fallback_window)) as f64;
        let e = angle::diff(reference_rad, m);
        if let Some(v) = self.fallback_error.get_mut(sector) {
            v[0] += alpha * (e.cos() - v[0]);
            v[1] += alpha * (e.sin() - v[1]);
        }
        let (c, s) = self
            .fallback_error
            .iter()
            .fold((0.0, 0.0), |(c, s), v| (c + v[0], s + v[1]));
        // A vanishing resultant (errors all round the circle) has no
        // direction: the raw heading alone is then the best guess.
        self.fallback_offset = if c.hypot(s) > 1e-9 { s.atan2(c) } else { 0.0 };
    }

    /// Near the seam, the weight of the net at `u` against its image: ½ at
    /// the seam, rising linearly to 1 at `μ` from it; `None` outside.
    fn seam_share(&self, u: f64) -> Option<(f64, f64)> {
        let mu = self.cfg.seam_overlap();
        let image = seam_image(u, mu)?;
        Some((image, 0.5 + 0.5 * (1.0 - u.abs()) / mu))
    }

    /// The net's heading for raw heading `m`, unwrapped: `h(u)`, and within
    /// `μ` of the seam blended with its image, `h(u ∓ 2) ± 2π`, so that the
    /// two ends of the domain give one value at ±180° however well they
    /// agree (away from the data they need not).
    fn net_output(&self, m: f64) -> f64 {
        let (w, s) = (&self.w, self.cfg.hidden);
        let u = normalise(m);
        let mut jac = [0.0; MAX_WEIGHTS];
        let y = output_and_jacobian(w, s, u, &mut jac[..self.n()]);
        match self.seam_share(u) {
            None => y,
            Some((image, keep)) => {
                let y2 = output_and_jacobian(w, s, image, &mut jac[..self.n()]);
                keep * y + (1.0 - keep) * (y2 + TAU.copysign(u))
            }
        }
    }

    /// Raw heading → `(net_output, H P Hᵀ)`, with `H` the Jacobian of the
    /// blended output near the seam.
    fn output_with_variance(&self, m: f64) -> (f64, f64) {
        let (y, hph, _) = self.output_with_spreads(m);
        (y, hph)
    }

    /// [`PaperNet::output_with_variance`] and `H Hᵀ`, what `H P₀ Hᵀ` (the
    /// variance of an untrained net, `P₀ = p0 I`) is made of.
    fn output_with_spreads(&self, m: f64) -> (f64, f64, f64) {
        let n = self.n();
        let s = self.cfg.hidden;
        let mut h_buf = [0.0; MAX_WEIGHTS];
        let mut ph_buf = [0.0; MAX_WEIGHTS];
        let h = &mut h_buf[..n];
        let ph = &mut ph_buf[..n];
        let u = normalise(m);
        let mut y = output_and_jacobian(&self.w, s, u, h);
        if let Some((image, keep)) = self.seam_share(u) {
            // ph holds the image's Jacobian for a moment.
            let y2 = output_and_jacobian(&self.w, s, image, ph);
            y = keep * y + (1.0 - keep) * (y2 + TAU.copysign(u));
            for (hi, &h2) in h.iter_mut().zip(ph.iter()) {
                *hi = keep * *hi + (1.0 - keep) * h2;
            }
        }
        sym_mat_vec(&self.p, n, h, ph);
        (y, dot(h, ph).max(0.0), dot(h, h))
    }

    /// `R̂ ← R̂ + α (ν² − H P Hᵀ − R̂)`: innovation-based adaptive estimation
    /// of the measurement noise (Mehra 1972; Mohamed and Schwarz 1999). The
    /// weights' own share `H P Hᵀ` is taken out so that `H P Hᵀ + R̂`, the
    /// reported variance, matches the innovations instead of counting the
    /// weight uncertainty twice. α = 1/n over the first samples, then an EWMA.
    fn record_innovation(&mut self, innovation: f64, hph: f64) {
        let len = self
            .stats
            .accepted
            .clamp(1, u64::from(self.cfg.innovation_window));
        let alpha = 1.0 / len as f64;
        // Floored at 0, so that the first samples' large `H P Hᵀ` cannot wind
        // the mean below zero and hold the reported variance at its floor.
        self.innovation_var = (self.innovation_var
            + alpha * (innovation * innovation - hph - self.innovation_var))
            .max(0.0);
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
        let reopening = self.consecutive_rejections >= self.cfg.gate_reopen_after;
        let gate = (self.coverage[sector] >= self.cfg.gate_after && !reopening)
            .then(|| self.cfg.r_rad2().max(self.innovation_var));
        // What `predict` said before this sample, for the innovation reported.
        let said = self.blend(m, self.net_output(m), self.confidence(m));
        let reported = angle::diff(reference_rad, said);
        let (innovation, hph) = match self.ekf_update(u, reference_rad, gate) {
            Update::Gated => {
                self.stats.rejected_gate += 1;
                self.consecutive_rejections = self.consecutive_rejections.saturating_add(1);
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
        if reopening {
            self.stats.gate_reopened += 1;
            self.innovation_var = self.innovation_var.max(innovation * innovation);
        }
        self.consecutive_rejections = 0;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    fn input(m: f64) -> CompInput {
        CompInput {
            t_s: 0.0,
            raw_heading_rad: m,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            field_body_mgauss: [0.0; 3],
            current_a: None,
            declination_rad: 0.0,
            earth_field_ned_mgauss: None,
        }
    }

    /// The synthetic deviation: raw = θ + 12° sin(θ + 0.5) + 5° cos 2θ + 3°.
    fn deviation(theta: f64) -> f64 {
        deg(12.0) * (theta + 0.5).sin() + deg(5.0) * (2.0 * theta).cos() + deg(3.0)
    }

    fn raw(theta: f64, rng: &mut SplitMix64) -> f64 {
        angle::wrap_pi(theta + deviation(theta) + deg(0.3) * rng.normal())
    }

    const LAP: usize = 1200;

    /// Headings of one lap, starting at `start`, offset by `phase` of a step.
    fn lap_headings(start: f64, phase: f64) -> impl Iterator<Item = f64> {
        (0..LAP).map(move |k| {
            angle::wrap_pi(start + std::f64::consts::TAU * (k as f64 + phase) / LAP as f64)
        })
    }

    fn trained(laps: usize, rng: &mut SplitMix64) -> PaperNet {
        let mut net = PaperNet::new(&PaperConfig::default());
        for _ in 0..laps {
            for theta in lap_headings(-3.0, 0.0) {
                net.train(&input(raw(theta, rng)), theta);
            }
        }
        net
    }

    struct LapScore {
        rms_deg: f64,
        raw_rms_deg: f64,
        within_1_sigma: f64,
    }

    /// Scores `predict` on a fresh lap (new noise, headings between the
    /// training ones), without training.
    fn score_fresh_lap(net: &PaperNet, rng: &mut SplitMix64) -> LapScore {
        let (mut se, mut se_raw, mut inside) = (0.0, 0.0, 0usize);
        for theta in lap_headings(-3.0, 0.5) {
            let m = raw(theta, rng);
            let est = net.predict(&input(m));
            let err = angle::diff(est.heading_rad, theta);
            se += err * err;
            se_raw += angle::diff(m, theta).powi(2);
            if err.abs() <= est.variance_rad2.sqrt() {
                inside += 1;
            }
        }
        LapScore {
            rms_deg: (se / LAP as f64).sqrt().to_degrees(),
            raw_rms_deg: (se_raw / LAP as f64).sqrt().to_degrees(),
            within_1_sigma: inside as f64 / LAP as f64,
        }
    }

    fn random_weights(s: usize, rng: &mut SplitMix64) -> Vec<f64> {
        (0..3 * s + 1).map(|_| rng.uniform(-3.0, 3.0)).collect()
    }

    #[test]
    fn analytic_jacobian_matches_finite_differences() {
        let mut rng = SplitMix64::new(11);
        for s in [1, 3, 10] {
            for _ in 0..20 {
                let w = random_weights(s, &mut rng);
                let u = rng.uniform(-1.0, 1.0);
                let mut jac = vec![0.0; 3 * s + 1];
                let y = output_and_jacobian(&w, s, u, &mut jac);
                assert!((y - output(&w, s, u)).abs() < 1e-12);
                for i in 0..w.len() {
                    let step = 1e-6 * w[i].abs().max(1.0);
                    let (mut wp, mut wm) = (w.clone(), w.clone());
                    wp[i] += step;
                    wm[i] -= step;
                    let fd = (output(&wp, s, u) - output(&wm, s, u)) / (2.0 * step);
                    assert!(
                        (fd - jac[i]).abs() < 1e-7 * (1.0 + jac[i].abs()),
                        "s = {s}, weight {i}: analytic {} vs finite difference {fd}",
                        jac[i]
                    );
                }
            }
        }
    }

    fn assert_symmetric_positive_definite(net: &PaperNet) {
        let n = net.weights().len();
        let p = net.covariance();
        for i in 0..n {
            let d = p[i * n + i];
            assert!(d >= net.cfg.p_min && d <= net.cfg.p0, "P[{i}][{i}] = {d}");
            for j in 0..i {
                assert_eq!(p[i * n + j], p[j * n + i], "P not symmetric at ({i}, {j})");
            }
        }
        let m = nalgebra::DMatrix::from_row_slice(n, n, p);
        assert!(m.cholesky().is_some(), "P is not positive definite");
    }

    #[test]
    fn covariance_stays_symmetric_positive_definite() {
        // Random headings in random order, each learned and revisited.
        let mut rng = SplitMix64::new(5);
        let mut net = PaperNet::new(&PaperConfig::default());
        for k in 0..30_000 {
            let theta = rng.uniform(-PI, PI);
            let out = net.train(&input(raw(theta, &mut rng)), theta);
            assert!(out.accepted || net.stats().rejected_gate > 0);
            if k % 1000 == 999 {
                assert_symmetric_positive_definite(&net);
            }
        }
        assert!(net.stats().accepted > 29_000);
        assert_eq!(net.stats().numeric_skipped, 0);
    }

    #[test]
    fn the_seam_is_two_degrees_wide_not_358() {
        // Untrained, the net returns about the raw heading: 179° against a
        // reference of −179° is 2° off.
        let mut net = PaperNet::new(&PaperConfig::default());
        let est = net.predict(&input(deg(179.0)));
        assert!(angle::diff(est.heading_rad, deg(179.0)).abs() < deg(1.0));
        let out = net.train(&input(deg(179.0)), deg(-179.0));
        let expected = angle::diff(deg(-179.0), est.heading_rad);
        assert!((out.innovation_rad - expected).abs() < 1e-12);
        assert!(
            out.innovation_rad.abs() < deg(3.0),
            "{}",
            out.innovation_rad
        );
        assert!(out.accepted);
    }

    #[test]
    fn learns_across_the_seam() {
        // Back and forth over south, 150°..210°, the reference crossing ±180°
        // every pass, with the raw heading crossing it a little elsewhere.
        let mut rng = SplitMix64::new(3);
        let mut net = PaperNet::new(&PaperConfig::default());
        let sweep = |k: usize| {
            let phase = (k as f64 / 200.0) * std::f64::consts::TAU;
            angle::wrap_pi(PI + deg(30.0) * phase.sin())
        };
        for k in 0..4000 {
            let theta = sweep(k);
            net.train(&input(raw(theta, &mut rng)), theta);
        }
        let (mut se, mut se_raw) = (0.0, 0.0);
        let mut crossed = (false, false);
        for k in 0..400 {
            let theta = sweep(k) + deg(0.1);
            let m = raw(theta, &mut rng);
            let est = net.predict(&input(m));
            assert!(est.heading_rad > -PI && est.heading_rad <= PI);
            crossed.0 |= est.heading_rad > deg(170.0);
            crossed.1 |= est.heading_rad < deg(-170.0);
            se += angle::diff(est.heading_rad, theta).powi(2);
            se_raw += angle::diff(m, theta).powi(2);
        }
        let rms = (se / 400.0).sqrt().to_degrees();
        let raw_rms = (se_raw / 400.0).sqrt().to_degrees();
        assert!(
            crossed.0 && crossed.1,
            "the outputs should lie on both sides"
        );
        assert!(rms < 0.5, "RMS {rms:.3}° (raw {raw_rms:.3}°)");
        assert!(raw_rms > 3.0);
        assert_eq!(net.stats().numeric_skipped, 0);
    }

    #[test]
    fn what_is_learned_below_minus_180_carries_over_above_plus_180() {
        // Given only raw headings in [−175°, −160°] with a constant +30°
        // deviation (true = raw + 30°), when asked at raw +178°, then the net
        // answers within 2° of 208° ≡ −152°: the seam image of the training
        // range lies 7° away, on the extended domain.
        let mut rng = SplitMix64::new(12);
        let mut net = PaperNet::new(&PaperConfig::default());
        for _ in 0..2000 {
            let m = deg(rng.uniform(-175.0, -160.0));
            net.train(&input(m), angle::wrap_pi(m + deg(30.0)));
        }
        assert!(net.stats().seam_images > 1000);
        let truth = angle::wrap_pi(deg(178.0 + 30.0));
        let (y, _) = net.output_with_variance(deg(178.0));
        let err = angle::diff(y, truth).to_degrees();
        assert!(err.abs() < 2.0, "net at raw 178°: {err:.2}° off");
        // Without the extension, the far end of the ramp is untrained.
        let plain = PaperConfig {
            seam_overlap_deg: 0.0,
            ..PaperConfig::default()
        };
        let mut net = PaperNet::new(&plain);
        for _ in 0..2000 {
            let m = deg(rng.uniform(-175.0, -160.0));
            net.train(&input(m), angle::wrap_pi(m + deg(30.0)));
        }
        let (y, _) = net.output_with_variance(deg(178.0));
        assert!(angle::diff(y, truth).to_degrees().abs() > 5.0);
    }

    /// A net trained back and forth over raw headings in [−40°, 50°] only,
    /// with the synthetic deviation.
    fn trained_in_three_sectors(rng: &mut SplitMix64) -> PaperNet {
        let mut net = PaperNet::new(&PaperConfig::default());
        for k in 0..3000 {
            let phase = k as f64 / 300.0 * std::f64::consts::TAU;
            let theta = deg(5.0 + 45.0 * phase.sin());
            net.train(&input(raw(theta, rng)), theta);
        }
        net
    }

    #[test]
    fn far_from_trained_headings_predict_falls_back_to_raw_plus_the_constant() {
        // Given training in three sectors only, when asked 180° away, then
        // the answer is the fallback, raw + the circular mean of the raw
        // error, with the fallback's variance; near the data it is the net's.
        let mut rng = SplitMix64::new(21);
        let net = trained_in_three_sectors(&mut rng);
        let m = deg(-175.0);
        let est = net.predict(&input(m));
        assert_eq!(net.confidence(m), 0.0);
        assert!(angle::diff(est.heading_rad, net.fallback(m)).abs() < 1e-12);
        let floor = net.cfg.variance_floor_rad2();
        assert!((est.variance_rad2 - net.fallback_var.max(floor)).abs() < 1e-15);
        // The raw error over [−40°, 50°] averages about 3° + 5° cos 2θ + 12° sin(θ + ½).
        assert!(net.fallback_offset.to_degrees().abs() < 25.0);
        let theta = deg(10.0);
        let m = raw(theta, &mut rng);
        assert_eq!(net.confidence(m), 1.0);
        let err = angle::diff(net.predict(&input(m)).heading_rad, theta);
        assert!(err.abs() < deg(1.5), "{:.2}°", err.to_degrees());
    }

    #[test]
    fn the_blend_is_continuous_in_heading_and_in_training() {
        let mut rng = SplitMix64::new(22);
        let mut net = trained_in_three_sectors(&mut rng);
        // Round the circle in 0.01° steps: no jumps, also across ±180° (the
        // untrained net itself may be steep: ten times the raw slope at most).
        let mut worst = 0.0f64;
        let mut last = net.predict(&input(deg(-180.0))).heading_rad;
        for k in 1..=36_000 {
            let h = net
                .predict(&input(deg(-180.0 + k as f64 * 0.01)))
                .heading_rad;
            let m = deg(-180.0 + k as f64 * 0.01);
            // Where the untrained net is about opposite to the fallback, the
            // short way between them flips: an inherent seam of any blend on
            // the circle, weighted by the small `c` such a region has.
            let gap = angle::diff(net.output_with_variance(m).0, net.fallback(m)).abs();
            if gap < deg(170.0) {
                worst = worst.max(angle::diff(h, last).abs());
            }
            last = h;
        }
        assert!(worst < deg(0.1), "largest step {:.3}°", worst.to_degrees());
        // A count that ticks moves the net's weight by at most 2 / n_full,
        // and the output by that share of the net–fallback gap, not a jump.
        let full = net.cfg.blend_full_after as f64;
        for m in [deg(100.0), deg(150.0), deg(-120.0)] {
            let bin = angle::sector(m, BLEND_BINS);
            let (c0, h0) = (net.confidence(m), net.predict(&input(m)).heading_rad);
            net.blend_counts[bin] += 1;
            net.trust = trust_at_bins(&net.cfg, &net.blend_counts);
            let (c1, h1) = (net.confidence(m), net.predict(&input(m)).heading_rad);
            let gap = angle::diff(net.output_with_variance(m).0, net.fallback(m)).abs();
            assert!(
                (0.0..=2.0 / full + 1e-12).contains(&(c1 - c0)),
                "{c0} → {c1}"
            );
            assert!(angle::diff(h1, h0).abs() <= (c1 - c0) * gap + 1e-9);
        }
    }

    #[test]
    fn learns_the_deviation_curve_in_three_laps() {
        let mut rng = SplitMix64::new(2008);
        let net = trained(3, &mut rng);
        let score = score_fresh_lap(&net, &mut rng);
        assert!(
            score.rms_deg <= 0.5,
            "RMS after 3 laps {:.3}° (raw {:.3}°)",
            score.rms_deg,
            score.raw_rms_deg
        );
        assert!(score.raw_rms_deg > 5.0, "raw RMS {:.3}°", score.raw_rms_deg);
        assert_eq!(net.stats().accepted, 3 * LAP as u64);
    }

    #[test]
    fn reported_variance_is_calibrated() {
        let mut rng = SplitMix64::new(1);
        let net = trained(3, &mut rng);
        let score = score_fresh_lap(&net, &mut rng);
        assert!(
            (0.5..=0.9).contains(&score.within_1_sigma),
            "{:.1} % of errors within 1σ",
            100.0 * score.within_1_sigma
        );
    }

    #[test]
    fn untrained_net_returns_about_the_raw_heading() {
        let net = PaperNet::new(&PaperConfig::default());
        let (mut worst, mut sum) = (0.0f64, 0.0);
        for k in 0..720 {
            let m = angle::wrap_pi(deg(k as f64 * 0.5));
            let err = angle::diff(net.predict(&input(m)).heading_rad, m).abs();
            worst = worst.max(err);
            sum += err;
        }
        assert!(
            sum / 720.0 < deg(0.3),
            "mean {:.3}°",
            (sum / 720.0).to_degrees()
        );
        assert!(worst < deg(2.0), "worst {:.3}°", worst.to_degrees());
    }

    #[test]
    fn initialisation_is_deterministic_in_the_seed() {
        let cfg = PaperConfig::default();
        assert_eq!(PaperNet::new(&cfg), PaperNet::new(&cfg));
        let other = PaperConfig {
            seed: cfg.seed + 1,
            ..cfg.clone()
        };
        assert_ne!(
            PaperNet::new(&cfg).weights(),
            PaperNet::new(&other).weights()
        );
    }

    #[test]
    fn a_90_degree_outlier_is_gated_once_trained() {
        let mut rng = SplitMix64::new(9);
        let mut net = trained(3, &mut rng);
        let before = net.clone();
        let probes: Vec<f64> = (0..36).map(|k| deg(k as f64 * 10.0 - 175.0)).collect();
        let theta = deg(40.0);
        let out = net.train(&input(raw(theta, &mut rng)), theta + deg(90.0));
        assert!(!out.accepted);
        assert!((out.innovation_rad - deg(90.0)).abs() < deg(2.0));
        assert_eq!(net.stats().rejected_gate, before.stats().rejected_gate + 1);
        for &m in &probes {
            let (a, b) = (net.predict(&input(m)), before.predict(&input(m)));
            assert!(angle::diff(a.heading_rad, b.heading_rad).abs() < deg(0.01));
        }
        // A good sample right after is accepted.
        assert!(net.train(&input(raw(theta, &mut rng)), theta).accepted);
    }

    #[test]
    fn early_samples_are_not_gated() {
        // 20° off from the start: an untrained net is this wrong, and learns.
        let mut net = PaperNet::new(&PaperConfig::default());
        for k in 0..40 {
            let m = deg(k as f64);
            assert!(net.train(&input(m), m + deg(20.0)).accepted);
        }
        assert_eq!(net.stats().rejected_gate, 0);
    }

    #[test]
    fn a_lasting_change_reopens_the_gate_and_is_relearned() {
        let mut rng = SplitMix64::new(4);
        let mut net = trained(3, &mut rng);
        // The deviation jumps by 30° (say, a new payload) and stays.
        for _ in 0..3 {
            for theta in lap_headings(-3.0, 0.0) {
                let m = angle::wrap_pi(raw(theta, &mut rng) + deg(30.0));
                net.train(&input(m), theta);
            }
        }
        assert!(net.stats().gate_reopened >= 1);
        let mut se = 0.0;
        for theta in lap_headings(-3.0, 0.5) {
            let m = angle::wrap_pi(raw(theta, &mut rng) + deg(30.0));
            se += angle::diff(net.predict(&input(m)).heading_rad, theta).powi(2);
        }
        let rms = (se / LAP as f64).sqrt().to_degrees();
        assert!(rms < 1.0, "RMS after the change {rms:.3}°");
    }

    #[test]
    fn non_finite_samples_are_skipped_and_counted() {
        let mut rng = SplitMix64::new(6);
        let mut net = trained(1, &mut rng);
        let before = net.clone();
        for (m, d) in [
            (f64::NAN, 0.0),
            (0.0, f64::NAN),
            (f64::INFINITY, 1.0),
            (1.0, f64::NEG_INFINITY),
        ] {
            let out = net.train(&input(m), d);
            assert!(!out.accepted);
            assert!(out.innovation_rad.is_nan());
        }
        assert_eq!(net.stats().non_finite, 4);
        assert_eq!(net.weights(), before.weights());
        assert_eq!(net.covariance(), before.covariance());
        let est = net.predict(&input(f64::NAN));
        assert!(est.heading_rad.is_nan() && est.variance_rad2 == f64::INFINITY);
    }

    #[test]
    fn an_unvalidated_config_does_not_panic() {
        let cfg = PaperConfig {
            hidden: 0,
            buffer_sectors: 0,
            buffer: usize::MAX,
            innovation_window: 0,
            r_deg: 0.0,
            p0: -1.0,
            ..PaperConfig::default()
        };
        assert!(cfg.validate().is_err());
        let mut net = PaperNet::new(&cfg);
        for k in 0..100 {
            let m = deg(k as f64 * 7.0);
            net.train(&input(m), m);
            assert!(net.weights().iter().all(|w| w.is_finite()));
        }
        let _ = net.predict(&input(1.0));
    }

    #[test]
    fn revisits_cycle_through_every_buffered_sample() {
        let mut buf = ReplayBuffer::new(12, 3);
        // Sector 0: 4 samples (ring of 4, one overwritten); sector 2: 2.
        for k in 0..5 {
            buf.push(
                0,
                Sample {
                    u: k as f64,
                    reference_rad: 0.0,
                },
            );
        }
        for k in 0..2 {
            buf.push(
                2,
                Sample {
                    u: 10.0 + k as f64,
                    reference_rad: 0.0,
                },
            );
        }
        let mut seen: Vec<f64> = (0..12)
            .filter_map(|_| buf.next_revisit())
            .map(|s| s.u)
            .collect();
        seen.sort_by(f64::total_cmp);
        assert_eq!(
            seen,
            [1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 10.0, 10.0, 11.0, 11.0]
        );
        assert!(ReplayBuffer::new(0, 12).next_revisit().is_none());
    }

    #[test]
    fn config_defaults_validate_and_errors_name_the_key() {
        assert_eq!(PaperConfig::default().validate(), Ok(()));
        let bad = PaperConfig {
            hidden: 0,
            ..PaperConfig::default()
        };
        assert_eq!(
            bad.validate().map_err(|e| e.to_string()),
            Err("compensator.paper.hidden = 0: must be between 1 and 64".to_string())
        );
        let bad = PaperConfig {
            r_deg: f64::NAN,
            ..PaperConfig::default()
        };
        assert_eq!(
            bad.validate().map_err(|e| e.key),
            Err("compensator.paper.r_deg".to_string())
        );
        let bad = PaperConfig {
            buffer: 5,
            ..PaperConfig::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn config_reads_partial_toml_and_refuses_unknown_keys() {
        let cfg: PaperConfig = toml::from_str("hidden = 12\nr_deg = 0.5").unwrap();
        assert_eq!(cfg.hidden, 12);
        assert_eq!(cfg.buffer, PaperConfig::default().buffer);
        assert!(toml::from_str::<PaperConfig>("hiden = 12").is_err());
    }

    #[test]
    fn state_round_trips_through_serde_and_bad_state_is_refused() {
        let mut rng = SplitMix64::new(8);
        let mut net = trained(1, &mut rng);
        let json = serde_json::to_string(&net).unwrap();
        let mut back: PaperNet = serde_json::from_str(&json).unwrap();
        // serde_json parses floats to within an ulp (exact with its
        // `float_roundtrip` feature), so compare closely, not bit for bit.
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-15 * x.abs().max(1e-300))
        };
        assert!(close(back.weights(), net.weights()));
        assert!(close(back.covariance(), net.covariance()));
        assert_eq!(back.buffer.len, net.buffer.len);
        assert_eq!(back.buffer.cursor, net.buffer.cursor);
        assert_eq!(back.stats(), net.stats());
        assert_symmetric_positive_definite(&back);
        // Both go on alike.
        let theta = deg(33.0);
        let m = raw(theta, &mut rng);
        let (a, b) = (net.train(&input(m), theta), back.train(&input(m), theta));
        assert!((a.innovation_rad - b.innovation_rad).abs() < 1e-12);
        let (a, b) = (net.predict(&input(m)), back.predict(&input(m)));
        assert!((a.heading_rad - b.heading_rad).abs() < 1e-12);

        let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
        value["p"].as_array_mut().unwrap().pop();
        assert!(serde_json::from_value::<PaperNet>(value).is_err());
        let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
        value["buffer"]["cursor"] = serde_json::json!(1_000_000);
        assert!(serde_json::from_value::<PaperNet>(value).is_err());
    }

    mod props {
        use super::*;
        use proptest::prelude::*;

        /// A training sample: heading and reference anywhere (seam, repeats,
        /// 180° outliers), now and then a non-finite one.
        fn sample() -> impl Strategy<Value = (f64, f64)> {
            let heading = || {
                prop_oneof![
                    8 => -PI..=PI,
                    1 => Just(PI),
                    1 => Just(-PI + 1e-12),
                    1 => Just(f64::NAN),
                    1 => -1e6..1e6f64,
                ]
            };
            (heading(), heading())
        }

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(48))]

            /// For any sequence of samples, accepted or gated, and any network
            /// size: the weight covariance stays symmetric positive definite
            /// with its diagonal in [p_min, p0], and the weights finite.
            #[test]
            fn covariance_stays_spd_for_any_samples(
                samples in prop::collection::vec(sample(), 1..400),
                hidden in 1usize..=12,
                gate_after in 0u64..60,
                revisits in 0usize..=3,
            ) {
                let cfg = PaperConfig {
                    hidden,
                    gate_after,
                    revisit_per_sample: revisits,
                    ..PaperConfig::default()
                };
                prop_assume!(cfg.validate().is_ok());
                let mut net = PaperNet::new(&cfg);
                for (k, &(m, d)) in samples.iter().enumerate() {
                    net.train(&input(m), d);
                    if k % 50 == 49 {
                        assert_symmetric_positive_definite(&net);
                    }
                }
                assert_symmetric_positive_definite(&net);
                prop_assert!(net.weights().iter().all(|w| w.is_finite()));
                let est = net.predict(&input(0.3));
                prop_assert!(est.heading_rad.is_finite() && est.variance_rad2 > 0.0);
            }
        }
    }
}
