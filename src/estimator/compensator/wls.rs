//! Regularised, exponentially weighted least squares in information form,
//! for linear models with five regressors and one or more outputs that share
//! them (the three rows of a field calibration, the one curve of a deviation
//! fit).
//!
//! ```text
//! yᵣ ≈ θᵣ · φ                       r = 0 … rows−1, φ ∈ ℝ⁵ shared
//! Λ  ← λ Λ  + (1 − λ) Λ₀ + φ φᵀ     information, in samples
//! ηᵣ ← λ ηᵣ + (1 − λ) Λ₀ θ₀ᵣ + φ yᵣ
//! θᵣ = Λ⁻¹ ηᵣ                       (Cholesky, Λ = L Lᵀ)
//! ```
//!
//! The prior `(θ₀, Λ₀)` is refreshed with the weight the data forgets, so it
//! never fades: a direction the data does not excite (the vertical row of a
//! car's field calibration, a heading never driven) stays at the prior instead
//! of winding up, and the fit degrades gracefully to it. With `λ = 1` this is
//! ordinary Bayesian least squares. Parameter covariance of row `r` is
//! `σᵣ² Λ⁻¹`, with `σᵣ²` the caller's noise variance; `φᵀ Λ⁻¹ φ` (the
//! leverage) is what a prediction's variance needs.
//!
//! `Λ` is symmetric by construction (`φᵢ φⱼ = φⱼ φᵢ` exactly) and bounded
//! below by `Λ₀` when `λ = 1`, by `(1 − λ) Λ₀` in any case, so it stays
//! positive definite. Its trace is capped (information and `η` scaled
//! together, which leaves `θ` unchanged): the parameter variances are floored
//! even without forgetting. An update that would make anything non-finite, or
//! whose factorisation fails, is refused and leaves the state as it was.

use serde::{Deserialize, Serialize};

/// Regressors.
pub const N: usize = 5;

/// Most information the filter holds, in samples (trace of `Λ`).
const MAX_TRACE: f64 = 1e9;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Wls {
    forgetting: f64,
    /// `Λ₀`, diagonal, in samples.
    prior_info: [f64; N],
    prior_theta: Vec<[f64; N]>,
    info: [[f64; N]; N],
    eta: Vec<[f64; N]>,
    theta: Vec<[f64; N]>,
    /// Lower Cholesky factor of `info`.
    chol: [[f64; N]; N],
}

/// `L` with `L Lᵀ = a`, or `None` when `a` is not (numerically) positive definite.
fn cholesky(a: &[[f64; N]; N]) -> Option<[[f64; N]; N]> {
    let mut l = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    Some(l)
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// `z` with `L z = b`.
fn forward(l: &[[f64; N]; N], b: &[f64; N]) -> [f64; N] {
    let mut z = [0.0; N];
    for i in 0..N {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * z[k];
        }
        z[i] = s / l[i][i];
    }
    z
}

/// `x` with `Lᵀ x = z`.
fn backward(l: &[[f64; N]; N], z: &[f64; N]) -> [f64; N] {
    let mut x = [0.0; N];
    for i in (0..N).rev() {
        let mut s = z[i];
        for k in i + 1..N {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    x
}

fn dot(a: &[f64; N], b: &[f64; N]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Wls {
    /// A filter at its prior: `prior_theta` (one row per output) with
    /// information `prior_info` (diagonal, in samples, each > 0; a bad value
    /// is replaced by 1e-6). `forgetting` is clamped to [0.5, 1].
    pub fn new(prior_theta: &[[f64; N]], prior_info: [f64; N], forgetting: f64) -> Wls {
        let prior_info = prior_info.map(|p| if p > 0.0 && p.is_finite() { p } else { 1e-6 });
        let forgetting = if forgetting.is_finite() {
            forgetting.clamp(0.5, 1.0)
        } else {
            1.0
        };
        let mut info = [[0.0; N]; N];
        let mut chol = [[0.0; N]; N];
        for i in 0..N {
            info[i][i] = prior_info[i];
            chol[i][i] = prior_info[i].sqrt();
        }
        let eta = prior_theta
            .iter()
            .map(|t| std::array::from_fn(|i| prior_info[i] * t[i]))
            .collect();
        Wls {
            forgetting,
            prior_info,
            prior_theta: prior_theta.to_vec(),
            info,
            eta,
            theta: prior_theta.to_vec(),
            chol,
        }
    }

    /// A deserialised fit that is safe to use: `outputs` rows everywhere,
    /// every number finite, `info` positive definite and `chol` its factor.
    pub fn is_valid(&self, outputs: usize) -> bool {
        let rows_ok = |v: &Vec<[f64; N]>| v.len() == outputs && v.iter().all(|r| finite(r));
        let flat = |m: &[[f64; N]; N]| m.iter().all(|r| finite(r));
        let Some(l) = cholesky(&self.info) else {
            return false;
        };
        let same_factor = l
            .iter()
            .flatten()
            .zip(self.chol.iter().flatten())
            .all(|(a, b)| (a - b).abs() <= 1e-9 * a.abs().max(1.0));
        (0.5..=1.0).contains(&self.forgetting)
            && self.prior_info.iter().all(|p| p.is_finite() && *p > 0.0)
            && rows_ok(&self.prior_theta)
            && rows_ok(&self.eta)
            && rows_ok(&self.theta)
            && flat(&self.info)
            && flat(&self.chol)
            && same_factor
    }

    /// The estimate, one row per output.
    pub fn theta(&self) -> &[[f64; N]] {
        &self.theta
    }

    /// `θᵣ · φ` of row `r` (0 for a row that does not exist).
    pub fn output(&self, r: usize, phi: &[f64; N]) -> f64 {
        self.theta.get(r).map_or(0.0, |t| dot(t, phi))
    }

    /// `φᵀ Λ⁻¹ φ`: a prediction's variance over the noise variance.
    pub fn leverage(&self, phi: &[f64; N]) -> f64 {
        let z = forward(&self.chol, phi);
        dot(&z, &z)
    }

    /// `φᵀ (Λ − D)⁻¹ φ`, the leverage with the diagonal `remove` taken out of
    /// the information first: the information that noise in the regressors
    /// themselves put there, which says nothing about the parameters (a
    /// direction the regressors only vary in by noise looks learned to
    /// least squares). Where `Λ − D` would not stay positive definite, `D`
    /// is halved until it does, and then halved once more, so that at least
    /// half of the weakest direction's information is left; `Λ` alone where
    /// nothing of `D` can be taken out. Not below [`Wls::leverage`].
    pub fn leverage_without(&self, phi: &[f64; N], remove: &[f64; N]) -> f64 {
        let plain = self.leverage(phi);
        if !remove.iter().all(|v| v.is_finite() && *v >= 0.0) {
            return plain;
        }
        let mut scale = 1.0;
        for _ in 0..40 {
            let mut info = self.info;
            for (i, row) in info.iter_mut().enumerate() {
                row[i] -= scale * remove[i];
            }
            if cholesky(&info).is_some() {
                if scale < 1.0 {
                    for (i, row) in info.iter_mut().enumerate() {
                        row[i] += 0.5 * scale * remove[i];
                    }
                }
                let Some(l) = cholesky(&info) else {
                    return plain;
                };
                let z = forward(&l, phi);
                let lev = dot(&z, &z);
                return if lev.is_finite() {
                    lev.max(plain)
                } else {
                    plain
                };
            }
            scale *= 0.5;
        }
        plain
    }

    /// `Λ⁻¹`, symmetric (for tests and reports; not on the hot path).
    pub fn covariance(&self) -> [[f64; N]; N] {
        let mut p = [[0.0; N]; N];
        for j in 0..N {
            let mut e = [0.0; N];
            e[j] = 1.0;
            let col = backward(&self.chol, &forward(&self.chol, &e));
            for i in 0..N {
                p[i][j] = col[i];
            }
        }
        for i in 0..N {
            for j in 0..i {
                let m = 0.5 * (p[i][j] + p[j][i]);
                p[i][j] = m;
                p[j][i] = m;
            }
        }
        p
    }

    /// The information matrix `Λ`.
    pub fn information(&self) -> &[[f64; N]; N] {
        &self.info
    }

    /// Learns one sample: `y[r]` is the target of row `r`. Returns false, and
    /// changes nothing, when the sample or the result is not finite or the
    /// factorisation fails.
    pub fn update(&mut self, phi: &[f64; N], y: &[f64]) -> bool {
        self.update_forgetting(phi, y, 1.0)
    }

    /// [`Wls::update`] with the information forgotten by a further factor
    /// `extra` in [0.5, 1] (a forgetting over time, for samples that come at
    /// any rate).
    pub fn update_forgetting(&mut self, phi: &[f64; N], y: &[f64], extra: f64) -> bool {
        if y.len() != self.theta.len()
            || !phi.iter().chain(y).all(|v| v.is_finite())
            || !extra.is_finite()
        {
            return false;
        }
        let lam = self.forgetting * extra.clamp(0.5, 1.0);
        let mut info = [[0.0; N]; N];
        let mut trace = 0.0;
        for i in 0..N {
            for j in 0..N {
                let prior = if i == j {
                    (1.0 - lam) * self.prior_info[i]
                } else {
                    0.0
                };
                info[i][j] = lam * self.info[i][j] + prior + phi[i] * phi[j];
            }
            trace += info[i][i];
        }
        let scale = if trace > MAX_TRACE {
            MAX_TRACE / trace
        } else {
            1.0
        };
        if scale < 1.0 {
            for row in info.iter_mut() {
                for v in row.iter_mut() {
                    *v *= scale;
                }
            }
        }
        let Some(chol) = cholesky(&info) else {
            return false;
        };
        let rows = self.theta.len();
        let mut eta = [[0.0; N]; 8];
        let mut theta = [[0.0; N]; 8];
        if rows > eta.len() {
            return false;
        }
        for r in 0..rows {
            for i in 0..N {
                let prior = (1.0 - lam) * self.prior_info[i] * self.prior_theta[r][i];
                eta[r][i] = scale * (lam * self.eta[r][i] + prior + phi[i] * y[r]);
            }
            theta[r] = backward(&chol, &forward(&chol, &eta[r]));
            if !theta[r].iter().all(|v| v.is_finite()) {
                return false;
            }
        }
        self.info = info;
        self.chol = chol;
        self.eta.copy_from_slice(&eta[..rows]);
        self.theta.copy_from_slice(&theta[..rows]);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::rng::SplitMix64;

    #[test]
    fn recovers_a_linear_model_and_keeps_unexcited_directions_at_the_prior() {
        let truth = [[0.5, -1.0, 2.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0]];
        let prior = [[0.0; N], [0.0; N]];
        let mut w = Wls::new(&prior, [1e-3; N], 0.999);
        let mut rng = SplitMix64::new(3);
        for _ in 0..5000 {
            // The last two regressors are never excited.
            let phi = [1.0, rng.normal(), rng.normal(), 0.0, 0.0];
            let y = [dot(&truth[0], &phi), dot(&truth[1], &phi)];
            assert!(w.update(&phi, &y));
        }
        for (got, want) in w.theta().iter().zip(&truth) {
            for (g, t) in got.iter().zip(want) {
                // The refreshed prior biases by about (1 − λ)·Λ₀ / Λ: 1e-6.
                assert!((g - t).abs() < 1e-5, "{got:?} vs {want:?}");
            }
        }
        let p = w.covariance();
        for i in 0..N {
            for j in 0..N {
                assert_eq!(p[i][j], p[j][i]);
            }
        }
        // Unexcited: the prior's variance (1 / 1e-3), not wound up past it.
        assert!(
            (p[3][3] - 1e3).abs() < 1.0 && (p[4][4] - 1e3).abs() < 1.0,
            "{p:?}"
        );
        assert!(p[1][1] > 0.0 && p[1][1] < 1e-2);
    }

    #[test]
    fn non_finite_samples_change_nothing() {
        let mut w = Wls::new(&[[0.0; N]], [1.0; N], 1.0);
        let before = w.clone();
        assert!(!w.update(&[f64::NAN, 0.0, 0.0, 0.0, 0.0], &[1.0]));
        assert!(!w.update(&[1.0; N], &[f64::INFINITY]));
        assert!(!w.update(&[1.0; N], &[1.0, 2.0]));
        assert!(!w.update(&[1e200; N], &[1.0]));
        assert_eq!(w, before);
    }

    #[test]
    fn information_is_capped_without_moving_the_estimate() {
        let mut w = Wls::new(&[[0.0; N]], [1e-3; N], 1.0);
        for k in 0..2000 {
            let phi = [1e4, (k as f64).sin() * 1e4, 0.0, 0.0, 0.0];
            assert!(w.update(&phi, &[3e4]));
        }
        let tr: f64 = (0..N).map(|i| w.information()[i][i]).sum();
        assert!(tr <= MAX_TRACE * (1.0 + 1e-12), "{tr}");
        assert!((w.output(0, &[1.0, 0.0, 0.0, 0.0, 0.0]) - 3.0).abs() < 1e-6);
    }
}

#[cfg(test)]
mod props {
    use super::*;
    use proptest::prelude::*;

    /// A regressor value: ordinary, zero, huge, tiny, or now and then not finite.
    fn value() -> impl Strategy<Value = f64> {
        prop_oneof![
            8 => -10.0..10.0f64,
            2 => Just(0.0),
            1 => -1e8..1e8f64,
            1 => Just(1e150),
            1 => Just(1e-200),
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        /// For any samples, accepted or refused: the information stays
        /// symmetric positive definite with `chol` its factor, the trace
        /// capped, the estimate finite; a refused update changes nothing.
        #[test]
        fn information_stays_positive_definite(
            samples in prop::collection::vec((prop::array::uniform5(value()), value(), value()), 1..300),
            forgetting in prop_oneof![Just(1.0), 0.5..1.0f64],
            prior in prop_oneof![Just(1e-6), Just(1e-3), Just(1.0), Just(1e3)],
        ) {
            let mut w = Wls::new(&[[0.0; N], [1.0; N]], [prior; N], forgetting);
            for (phi, y0, y1) in samples {
                let before = w.clone();
                if !w.update(&phi, &[y0, y1]) {
                    prop_assert_eq!(&w, &before);
                }
                let info = w.information();
                for i in 0..N {
                    for j in 0..N {
                        prop_assert_eq!(info[i][j], info[j][i]);
                    }
                }
                prop_assert!(cholesky(info).is_some(), "info not positive definite: {:?}", info);
                let trace: f64 = (0..N).map(|i| info[i][i]).sum();
                prop_assert!(trace <= MAX_TRACE * (1.0 + 1e-12));
                prop_assert!(w.is_valid(2));
            }
        }
    }
}
