//! The persisted form of [`PaperNet`], checked against its own
//! configuration before it becomes one.

use serde::Deserialize;

use super::blend::trust_at_bins;
use super::buffer::ReplayBuffer;
use super::{PaperConfig, PaperNet, PaperStats, BLEND_BINS};
use crate::estimator::compensator::gate::Gate;

/// The serialised form of [`PaperNet`], checked before it becomes one.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct PaperNetState {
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
            gate: Gate::with_refusals(st.consecutive_rejections),
            stats: st.stats,
        })
    }
}
