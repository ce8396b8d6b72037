//! Training: the global EKF on the weights, its conditioning, the update at
//! a sample's seam image, and the adaptive estimate of the noise.
//!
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

use super::network::{dot, output_and_jacobian, seam_image, sym_mat_vec};
use super::{PaperNet, MAX_WEIGHTS};
use crate::estimator::angle;

/// What one EKF update did.
pub(super) enum Update {
    /// Learned; also carries the pre-update `H P Hᵀ`.
    Accepted { innovation: f64, hph: f64 },
    /// Rejected by the innovation gate; the model is untouched.
    Gated,
    /// Skipped: the update would have made the weights or `P` non-finite.
    Numeric,
}

impl PaperNet {
    /// One GEKF update on (u, d); `gate_var` is the measurement part of the
    /// gate's variance, `None` to accept unconditionally.
    pub(super) fn ekf_update(&mut self, u: f64, d: f64, gate_var: Option<f64>) -> Update {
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
    pub(super) fn condition_covariance(&mut self) {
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
    pub(super) fn learn_seam_image(&mut self, u: f64, reference_rad: f64) {
        let Some(image) = seam_image(u, self.cfg.seam_overlap()) else {
            return;
        };
        self.stats.seam_images += 1;
        if let Update::Numeric = self.ekf_update(image, reference_rad, None) {
            self.stats.numeric_skipped += 1;
        }
    }

    /// `R̂ ← R̂ + α (ν² − H P Hᵀ − R̂)`: innovation-based adaptive estimation
    /// of the measurement noise (Mehra 1972; Mohamed and Schwarz 1999). The
    /// weights' own share `H P Hᵀ` is taken out so that `H P Hᵀ + R̂`, the
    /// reported variance, matches the innovations instead of counting the
    /// weight uncertainty twice. α = 1/n over the first samples, then an EWMA.
    pub(super) fn record_innovation(&mut self, innovation: f64, hph: f64) {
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
