//! The feed-forward net: its output, its analytic Jacobian, the periodic
//! extension of its input past the seam, and its initial weights.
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

use std::f64::consts::PI;

use crate::estimator::angle;
use crate::estimator::rng::SplitMix64;

#[inline]
pub(super) fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// `u = wrap_pi(m) / π ∈ (−1, 1]`: the input seam is at ±π.
#[inline]
pub(super) fn normalise(m: f64) -> f64 {
    angle::wrap_pi(m) / PI
}

/// The other point of the extended domain `[−1 − μ, 1 + μ]` that stands for
/// the same heading as `u ∈ (−1, 1]`, if there is one: `u ∓ 2` within `μ`
/// of the seam. Its target is the reference `∓ 2π`, which the wrapped
/// innovation makes the reference itself.
#[inline]
pub(super) fn seam_image(u: f64, mu: f64) -> Option<f64> {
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
pub(super) fn output(w: &[f64], s: usize, u: f64) -> f64 {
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
pub(super) fn output_and_jacobian(w: &[f64], s: usize, u: f64, jac: &mut [f64]) -> f64 {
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
pub(super) fn sym_mat_vec(p: &[f64], n: usize, x: &[f64], out: &mut [f64]) {
    for (o, row) in out.iter_mut().zip(p.chunks_exact(n)) {
        *o = dot(row, x);
    }
}

/// Dot product with four independent partial sums, which the compiler can
/// keep in vector lanes (a single running sum would serialise the adds).
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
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
pub(super) fn initial_weights(s: usize, seed: u64, mu: f64) -> Vec<f64> {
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
