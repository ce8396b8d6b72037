//! Small fixed-size matrix helpers for the filters.

use super::{MAX_ANGLE_VARIANCE_RAD2, MIN_ANGLE_VARIANCE_RAD2, MIN_BIAS_VARIANCE};

pub(super) fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

pub(super) fn identity<const N: usize>() -> [[f64; N]; N] {
    let mut m = [[0.0; N]; N];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

pub(super) fn mul<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
    let mut m = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            m[i][j] = (0..N).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// `A Bᵀ`.
pub(super) fn mul_abt<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
    let mut m = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            m[i][j] = (0..N).map(|k| a[i][k] * b[j][k]).sum();
        }
    }
    m
}

/// Symmetric, variances floored and capped, and reset to wide if anything went non-finite.
pub(super) fn tidy(p: &mut [[f64; 4]; 4]) {
    for i in 0..4 {
        for j in (i + 1)..4 {
            let m = 0.5 * (p[i][j] + p[j][i]);
            p[i][j] = m;
            p[j][i] = m;
        }
    }
    for i in 0..2 {
        p[i][i] = p[i][i].clamp(MIN_ANGLE_VARIANCE_RAD2, MAX_ANGLE_VARIANCE_RAD2);
    }
    for i in 2..4 {
        p[i][i] = p[i][i].max(MIN_BIAS_VARIANCE);
    }
    if p.iter().flatten().any(|v| !v.is_finite()) {
        *p = [[0.0; 4]; 4];
        p[0][0] = MAX_ANGLE_VARIANCE_RAD2;
        p[1][1] = MAX_ANGLE_VARIANCE_RAD2;
        p[2][2] = 1e-4;
        p[3][3] = 1e-4;
    }
}

pub(super) fn inv2(m: [[f64; 2]; 2]) -> Option<[[f64; 2]; 2]> {
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    if !(det.is_finite() && det > 0.0) {
        return None;
    }
    Some([
        [m[1][1] / det, -m[0][1] / det],
        [-m[1][0] / det, m[0][0] / det],
    ])
}

pub(super) fn quad2(m: &[[f64; 2]; 2], v: [f64; 2]) -> f64 {
    v[0] * (m[0][0] * v[0] + m[0][1] * v[1]) + v[1] * (m[1][0] * v[0] + m[1][1] * v[1])
}
