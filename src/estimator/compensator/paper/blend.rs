//! Unseen headings: a blend of the net with a fallback.
//!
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

use std::f64::consts::TAU;

use super::network::{dot, normalise, output_and_jacobian, seam_image, sym_mat_vec};
use super::{PaperConfig, PaperNet, MAX_WEIGHTS};
use crate::estimator::angle;

/// The net's weight at each bin centre: the largest, over bins `k`, of the
/// bin's own confidence `1 − (1 − nₖ/n_full)²` (rising fastest at first,
/// like `n/(n + n₀)`, but reaching 1, so that a well-trained region keeps no
/// share of the fallback's much larger variance) times a reach kernel of
/// the distance `d` between the centres: 1 within `blend_reach_deg / 2`, 0
/// beyond `blend_reach_deg`, linear in between. The net interpolates and
/// extrapolates a little between the headings it has seen; far from them,
/// its sigmoids say nothing, and the fallback takes over. O(bins²), run only
/// when a bin that is not yet full gains a sample.
pub(super) fn trust_at_bins(cfg: &PaperConfig, counts: &[u64]) -> Vec<f64> {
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
    /// The net's weight `c` at raw heading `m`: the trust at bin centres
    /// interpolated linearly on the circle, so that `c`, and with it the
    /// output, is continuous in `m`, also across ±180°.
    pub(super) fn confidence(&self, m: f64) -> f64 {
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
    pub(super) fn fallback(&self, m: f64) -> f64 {
        angle::wrap_pi(m + self.fallback_offset)
    }

    /// The blended heading for raw heading `m` and net output `y`, with the
    /// net's weight `c`.
    pub(super) fn blend(&self, m: f64, y: f64, c: f64) -> f64 {
        if c >= 1.0 {
            angle::wrap_pi(y)
        } else {
            angle::lerp(self.fallback(m), y, c)
        }
    }

    /// Learns the fallback from an accepted sample in `sector` (counted in
    /// `coverage` already): its squared innovation into `fallback_var`, the
    /// raw error into the sector's mean, and the new constant.
    pub(super) fn learn_fallback(&mut self, m: f64, reference_rad: f64, sector: usize) {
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
    pub(super) fn seam_share(&self, u: f64) -> Option<(f64, f64)> {
        let mu = self.cfg.seam_overlap();
        let image = seam_image(u, mu)?;
        Some((image, 0.5 + 0.5 * (1.0 - u.abs()) / mu))
    }

    /// The net's heading for raw heading `m`, unwrapped: `h(u)`, and within
    /// `μ` of the seam blended with its image, `h(u ∓ 2) ± 2π`, so that the
    /// two ends of the domain give one value at ±180° however well they
    /// agree (away from the data they need not).
    pub(super) fn net_output(&self, m: f64) -> f64 {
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
    pub(super) fn output_with_variance(&self, m: f64) -> (f64, f64) {
        let (y, hph, _) = self.output_with_spreads(m);
        (y, hph)
    }

    /// [`PaperNet::output_with_variance`] and `H Hᵀ`, what `H P₀ Hᵀ` (the
    /// variance of an untrained net, `P₀ = p0 I`) is made of.
    pub(super) fn output_with_spreads(&self, m: f64) -> (f64, f64, f64) {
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
}
