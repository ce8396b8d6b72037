//! The paper's wavelet denoising (3-level Daubechies DWT, soft thresholding
//! with the universal threshold), made causal: a sliding window over the
//! most recent samples of one field axis, of which only the newest, denoised,
//! is returned. One [`WaveletDenoiser`] per axis.
//!
//! Per sample: the window's least-squares line is taken out, the rest is
//! extended, transformed (3 levels of db4, periodic on the extended signal),
//! every detail coefficient is soft-thresholded at `λ = σ √(2 ln N)` (Donoho
//! and Johnstone 1994) with `σ = MAD / 0.6745` of the finest details, the
//! newest sample is reconstructed and the line put back.
//!
//! # The edge, which is the sample we output
//! A DWT on a finite window needs an extension past its ends, and the newest
//! sample sits on one of them. Whatever the extension makes of the signal
//! there turns into large coefficients, which survive the threshold shrunk
//! by `λ`, and that error lands on the output.
//! - Periodic extension puts the oldest sample next to the newest: a trend
//!   across the window becomes a jump right at the output.
//! - Half-sample symmetric extension (the window followed by its mirror
//!   image, `x₀ … x_{N−1} x_{N−1} … x₀`, transformed periodically at length
//!   2N) joins the newest sample to itself: no jump, but the slope turns, a
//!   kink as large as the trend.
//! - Removing the least-squares line first leaves only the curvature at the
//!   ends for either extension to distort.
//!
//! Symmetric extension of the detrended window is the default: on a slow
//! signal it is within about 10 % of periodic (RMS error 0.55 against 0.50
//! of the raw noise on a turn every 500 samples), and it is much better as
//! soon as the signal changes within the window: after a step its worst
//! error is 4 % of the step against 10 % for periodic, and on a turn every
//! 200 samples it is 1.8 against 2.2 times the raw noise at low noise. That
//! last case is the limit of a causal denoiser: for a 32-sample window a
//! signal that curves that fast is better left alone (or given a shorter
//! window). (An antisymmetric extension, `2x_{N−1} − x_{N−1−k}`, would keep
//! the slope, but pivots on the newest sample itself, so that sample's noise
//! passes through undamped: 1.3 times the raw noise, whatever the signal.)
//! The symmetric extension costs a transform of twice the window.

use crate::estimator::config_check::ConfigError;

/// Daubechies scaling filter with 4 vanishing moments ("db4", 8 taps),
/// normalised to Σh = √2: the 16-digit values of Daubechies, *Ten Lectures
/// on Wavelets* (1992), orthonormal to about 1e-16. (The values PyWavelets
/// ships are only orthonormal to 1e-12.)
const DB4: [f64; 8] = [
    0.230_377_813_308_896_5,
    0.714_846_570_552_915_7,
    0.630_880_767_929_858_9,
    -0.027_983_769_416_859_9,
    -0.187_034_811_719_093_1,
    0.030_841_381_835_560_7,
    0.032_883_011_666_885_2,
    -0.010_597_401_785_069_0,
];

/// Levels of the transform, as in the paper.
pub const LEVELS: usize = 3;
/// Smallest accepted window: each of the 3 levels halves it.
pub const MIN_WINDOW: usize = 8;
/// Largest accepted window (the cost per sample grows linearly with it).
pub const MAX_WINDOW: usize = 4096;
/// Consistency constant of the MAD for Gaussian noise: σ = MAD / 0.6745.
const MAD_TO_SIGMA: f64 = 0.674_489_750_196_081_7;

/// The quadrature-mirror high-pass filter `g[j] = (−1)ʲ h[F−1−j]`.
const fn high_pass(h: &[f64; 8]) -> [f64; 8] {
    let mut g = [0.0; 8];
    let mut j = 0;
    while j < 8 {
        let v = h[7 - j];
        g[j] = if j % 2 == 0 { v } else { -v };
        j += 1;
    }
    g
}

const DB4_HIGH: [f64; 8] = high_pass(&DB4);

/// How the window is extended past its ends before the transform.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Extension {
    /// The window repeats: the newest sample is followed by the oldest.
    Periodic,
    /// The window is followed by its mirror image, so the newest sample is
    /// followed by itself; see the module docs.
    Symmetric,
}

/// Causal sliding-window wavelet denoiser for one signal.
#[derive(Debug, Clone)]
pub struct WaveletDenoiser {
    window: usize,
    extension: Extension,
    /// Multiplies the universal threshold; 1 normally, 0 for no denoising.
    threshold_scale: f64,
    /// The last `window` samples, oldest at `head` once full.
    ring: Vec<f64>,
    head: usize,
    filled: usize,
    /// The extended window, then its coefficients (Mallat layout).
    work: Vec<f64>,
    scratch: Vec<f64>,
    /// |finest details|, for the median.
    magnitudes: Vec<f64>,
    skipped_non_finite: u64,
}

impl WaveletDenoiser {
    /// A denoiser over the last `window` samples (a power of two, at least
    /// 8; 32 is a good start), with symmetric extension and the universal
    /// threshold.
    ///
    /// # Errors
    /// `window` is not a power of two between 8 and 4096.
    pub fn new(window: usize) -> Result<Self, ConfigError> {
        Self::with_options(window, Extension::Symmetric, 1.0)
    }

    /// As [`new`](Self::new), choosing the extension and a factor on the
    /// threshold (0 turns denoising off: the transform then reconstructs its
    /// input exactly).
    ///
    /// # Errors
    /// `window` is not a power of two between 8 and 4096, or
    /// `threshold_scale` is negative or not finite.
    pub fn with_options(
        window: usize,
        extension: Extension,
        threshold_scale: f64,
    ) -> Result<Self, ConfigError> {
        if !(window.is_power_of_two() && (MIN_WINDOW..=MAX_WINDOW).contains(&window)) {
            return Err(ConfigError::new(
                "wavelet.window",
                window,
                format!("must be a power of two between {MIN_WINDOW} and {MAX_WINDOW}"),
            ));
        }
        if !(threshold_scale.is_finite() && threshold_scale >= 0.0) {
            return Err(ConfigError::new(
                "wavelet.threshold_scale",
                threshold_scale,
                "must be a number ≥ 0",
            ));
        }
        let len = match extension {
            Extension::Periodic => window,
            Extension::Symmetric => 2 * window,
        };
        Ok(WaveletDenoiser {
            window,
            extension,
            threshold_scale,
            ring: vec![0.0; window],
            head: 0,
            filled: 0,
            work: vec![0.0; len],
            scratch: vec![0.0; len],
            magnitudes: vec![0.0; window / 2],
            skipped_non_finite: 0,
        })
    }

    pub fn window(&self) -> usize {
        self.window
    }

    pub fn extension(&self) -> Extension {
        self.extension
    }

    /// True once `window` samples have been pushed (denoising has begun).
    pub fn is_full(&self) -> bool {
        self.filled == self.window
    }

    /// Samples refused because they were NaN or infinite.
    pub fn skipped_non_finite(&self) -> u64 {
        self.skipped_non_finite
    }

    /// Forgets the window (say, after a gap in the data).
    pub fn reset(&mut self) {
        self.head = 0;
        self.filled = 0;
    }

    /// Adds a sample and returns the denoised value of it, the newest of the
    /// window. Until the window is full, samples pass through unchanged. A
    /// NaN or infinite sample is returned as is, counted, and kept out of the
    /// window, so it cannot spoil the samples after it.
    pub fn push(&mut self, x: f64) -> f64 {
        if !x.is_finite() {
            self.skipped_non_finite += 1;
            return x;
        }
        self.ring[self.head] = x;
        self.head = (self.head + 1) % self.window;
        if self.filled < self.window {
            self.filled += 1;
            if self.filled < self.window {
                return x;
            }
        }
        self.denoise_newest()
    }

    fn denoise_newest(&mut self) -> f64 {
        let n = self.window;
        // Oldest first: ring[head..] then ring[..head].
        let (newer, older) = self.ring.split_at(self.head);
        self.work[..older.len()].copy_from_slice(older);
        self.work[older.len()..n].copy_from_slice(newer);
        // Take out the least-squares line x̄ + b (i − ī): the ends then meet
        // without the trend's jump (periodic) or kink (symmetric).
        let centre = (n as f64 - 1.0) / 2.0;
        let spread = n as f64 * ((n * n) as f64 - 1.0) / 12.0; // Σ (i − ī)²
        let (mut sum, mut moment) = (0.0, 0.0);
        for (i, &x) in self.work[..n].iter().enumerate() {
            sum += x;
            moment += (i as f64 - centre) * x;
        }
        let (mean, slope) = (sum / n as f64, moment / spread);
        for (i, x) in self.work[..n].iter_mut().enumerate() {
            *x -= mean + slope * (i as f64 - centre);
        }
        if self.extension == Extension::Symmetric {
            let (head, tail) = self.work.split_at_mut(n);
            for (t, &h) in tail.iter_mut().zip(head.iter().rev()) {
                *t = h;
            }
        }
        let len = self.work.len();
        for level in 0..LEVELS {
            forward_level(&mut self.work[..len >> level], &mut self.scratch);
        }
        let lambda = self.threshold_scale * self.noise_sigma() * (2.0 * (n as f64).ln()).sqrt();
        if lambda > 0.0 {
            for d in &mut self.work[len >> LEVELS..] {
                *d = soft_threshold(*d, lambda);
            }
        }
        newest_sample(&mut self.work, &mut self.scratch, n - 1) + mean + slope * centre
    }

    /// σ = median(|finest details|) / 0.6745, over the `window / 2` finest
    /// details that start in the window itself: those of a mirrored half
    /// would only repeat them.
    fn noise_sigma(&mut self) -> f64 {
        let len = self.work.len();
        let finest = &self.work[len / 2..len / 2 + self.window / 2];
        for (m, d) in self.magnitudes.iter_mut().zip(finest) {
            *m = d.abs();
        }
        // window / 2 is even (≥ 4): the median is the mean of the two middle
        // values, the lower one being the largest of the lower half.
        let k = self.magnitudes.len();
        let (lower_half, &mut upper, _) = self
            .magnitudes
            .select_nth_unstable_by(k / 2, f64::total_cmp);
        let lower = lower_half.iter().copied().fold(0.0, f64::max);
        let median = 0.5 * (lower + upper);
        median / MAD_TO_SIGMA
    }
}

/// `sign(d) · max(|d| − λ, 0)`.
#[inline]
fn soft_threshold(d: f64, lambda: f64) -> f64 {
    let m = d.abs() - lambda;
    if m > 0.0 {
        m.copysign(d)
    } else {
        0.0
    }
}

/// One analysis step, periodic, in place: `x` (length a power of two ≥ 2)
/// becomes `[a | d]` with `a[k] = Σⱼ h[j] x[2k + j]`, `d[k] = Σⱼ g[j] x[2k + j]`,
/// indices modulo the length.
fn forward_level(x: &mut [f64], scratch: &mut [f64]) {
    let len = x.len();
    let half = len / 2;
    let mask = len - 1;
    let (a, d) = scratch[..len].split_at_mut(half);
    for k in 0..half {
        let (mut sa, mut sd) = (0.0, 0.0);
        if let Some(taps) = x.get(2 * k..2 * k + DB4.len()) {
            for j in 0..DB4.len() {
                sa += DB4[j] * taps[j];
                sd += DB4_HIGH[j] * taps[j];
            }
        } else {
            // The last few wrap round (all of them when len < 8).
            for j in 0..DB4.len() {
                let v = x[(2 * k + j) & mask];
                sa += DB4[j] * v;
                sd += DB4_HIGH[j] * v;
            }
        }
        a[k] = sa;
        d[k] = sd;
    }
    x.copy_from_slice(&scratch[..len]);
}

/// The inverse of [`forward_level`], in place: its transpose, because the
/// periodic db4 transform is orthogonal.
#[cfg(test)]
fn inverse_level(x: &mut [f64], scratch: &mut [f64]) {
    let len = x.len();
    for (i, out) in scratch[..len].iter_mut().enumerate() {
        *out = reconstruct_one(x, i);
    }
    x.copy_from_slice(&scratch[..len]);
}

/// Sample `i` of the signal whose [`LEVELS`]-level transform is `coeffs`,
/// reconstructing only the approximations it depends on. Sample `i` of a
/// level needs the approximations `⌊i/2⌋ − 3 ..= ⌊i/2⌋` of the next coarser
/// one (8 taps), so a handful per level instead of the whole window. The
/// approximations are written over `coeffs` in place of those they come from.
fn newest_sample(coeffs: &mut [f64], scratch: &mut [f64], i: usize) -> f64 {
    // Needed index ranges per level, unwrapped (negative wraps round).
    let mut lo = [i as i64; LEVELS];
    let mut hi = [i as i64; LEVELS];
    for l in 1..LEVELS {
        lo[l] = (lo[l - 1] >> 1) - 3;
        hi[l] = hi[l - 1] >> 1;
    }
    let len = coeffs.len();
    for l in (1..LEVELS).rev() {
        let mask = (len >> l) - 1;
        let count = (hi[l] - lo[l] + 1) as usize;
        // All first, then written back: they read what they overwrite.
        let at = |t: usize| (lo[l] + t as i64) as usize & mask;
        for (t, out) in scratch[..count].iter_mut().enumerate() {
            *out = reconstruct_one(&coeffs[..len >> l], at(t));
        }
        for (t, &v) in scratch[..count].iter().enumerate() {
            coeffs[at(t)] = v;
        }
    }
    reconstruct_one(coeffs, i)
}

/// Sample `i` of the inverse of one level, from its `[a | d]`: the sum of
/// `h[j] a[k] + g[j] d[k]` over the pairs with `2k + j ≡ i`, one `k` for each
/// `j` of the parity of `i`.
fn reconstruct_one(coeffs: &[f64], i: usize) -> f64 {
    let len = coeffs.len();
    let half = len / 2;
    let mask = len - 1;
    let mut y = 0.0;
    for j in ((i & 1)..DB4.len()).step_by(2) {
        let k = (i.wrapping_sub(j) & mask) >> 1;
        y += DB4[j] * coeffs[k] + DB4_HIGH[j] * coeffs[half + k];
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::rng::SplitMix64;
    use std::f64::consts::TAU;

    #[test]
    fn db4_is_an_orthonormal_filter_with_four_vanishing_moments() {
        let sum: f64 = DB4.iter().sum();
        assert!((sum - 2f64.sqrt()).abs() < 1e-15);
        for shift in 0..4 {
            let c: f64 = (0..8 - 2 * shift)
                .map(|k| DB4[k] * DB4[k + 2 * shift])
                .sum();
            let expected = if shift == 0 { 1.0 } else { 0.0 };
            assert!((c - expected).abs() < 1e-15, "shift {shift}: {c}");
        }
        for p in 0..4 {
            let moment: f64 = (0..8).map(|j| (j as f64).powi(p) * DB4_HIGH[j]).sum();
            assert!(moment.abs() < 1e-13, "moment {p}: {moment}");
        }
    }

    #[test]
    fn three_levels_reconstruct_the_whole_window() {
        let mut rng = SplitMix64::new(1);
        for len in [8, 16, 64] {
            let x: Vec<f64> = (0..len).map(|_| rng.uniform(-5.0, 5.0)).collect();
            let mut c = x.clone();
            let mut scratch = vec![0.0; len];
            for level in 0..LEVELS {
                forward_level(&mut c[..len >> level], &mut scratch);
            }
            let energy = |v: &[f64]| v.iter().map(|a| a * a).sum::<f64>();
            assert!((energy(&c) - energy(&x)).abs() < 1e-9 * energy(&x));
            let mut full = c.clone();
            for level in (0..LEVELS).rev() {
                inverse_level(&mut full[..len >> level], &mut scratch);
            }
            for (i, &xi) in x.iter().enumerate() {
                assert!((full[i] - xi).abs() < 1e-12);
                let mut partial = c.clone();
                assert!((newest_sample(&mut partial, &mut scratch, i) - xi).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn with_threshold_zero_the_output_is_the_input() {
        let mut rng = SplitMix64::new(2);
        for ext in [Extension::Periodic, Extension::Symmetric] {
            for window in [8, 32] {
                let mut dn = WaveletDenoiser::with_options(window, ext, 0.0).unwrap();
                for _ in 0..200 {
                    let x = rng.uniform(-100.0, 100.0);
                    assert!((dn.push(x) - x).abs() < 1e-10, "{ext:?}, window {window}");
                }
            }
        }
    }

    #[test]
    fn noise_sigma_is_the_mad_of_the_finest_details() {
        let mut dn = WaveletDenoiser::new(16).unwrap();
        // Finest details of the window: |d| = 1, 2, …, 8; median (4 + 5) / 2.
        let len = dn.work.len();
        for (k, d) in dn.work[len / 2..].iter_mut().enumerate() {
            *d = if k < 8 { -(k as f64 + 1.0) } else { 1000.0 };
        }
        assert!((dn.noise_sigma() - 4.5 / MAD_TO_SIGMA).abs() < 1e-12);
    }

    #[test]
    fn samples_pass_through_until_the_window_is_full() {
        let mut dn = WaveletDenoiser::new(16).unwrap();
        for k in 0..15 {
            let x = (k * k) as f64 * 0.37 - 3.0;
            assert_eq!(dn.push(x), x);
            assert!(!dn.is_full());
        }
        dn.push(1.0);
        assert!(dn.is_full());
    }

    /// RMS error against the clean signal, raw and denoised, after the fill.
    fn rms_errors(
        ext: Extension,
        clean: impl Fn(usize) -> f64,
        noise: f64,
        seed: u64,
    ) -> (f64, f64) {
        let window = 32;
        let mut dn = WaveletDenoiser::with_options(window, ext, 1.0).unwrap();
        let mut rng = SplitMix64::new(seed);
        let (mut se_raw, mut se_dn, mut n) = (0.0, 0.0, 0);
        for k in 0..5000 {
            let truth = clean(k);
            let x = truth + noise * rng.normal();
            let y = dn.push(x);
            if k >= window {
                se_raw += (x - truth).powi(2);
                se_dn += (y - truth).powi(2);
                n += 1;
            }
        }
        ((se_raw / n as f64).sqrt(), (se_dn / n as f64).sqrt())
    }

    fn sinusoid(k: usize) -> f64 {
        // A field axis while turning: 300 mG, one turn every 500 samples
        // (25 s at 20 Hz).
        300.0 * (TAU * k as f64 / 500.0).sin()
    }

    #[test]
    fn reduces_noise_on_a_noisy_sinusoid() {
        let (raw, denoised) = rms_errors(Extension::Symmetric, sinusoid, 3.0, 7);
        assert!(denoised < 0.7 * raw, "raw {raw:.3}, denoised {denoised:.3}");
    }

    /// Largest error in the 40 samples after a 100σ step, and RMS error from
    /// 40 to 100 samples after it.
    fn step_errors(ext: Extension) -> (f64, f64) {
        let mut dn = WaveletDenoiser::with_options(32, ext, 1.0).unwrap();
        let mut rng = SplitMix64::new(3);
        for _ in 0..100 {
            dn.push(rng.normal());
        }
        let errors: Vec<f64> = (0..100)
            .map(|_| dn.push(100.0 + rng.normal()) - 100.0)
            .collect();
        let worst = errors[..40].iter().fold(0.0f64, |m, e| m.max(e.abs()));
        let settled = (errors[40..].iter().map(|e| e * e).sum::<f64>() / 60.0).sqrt();
        (worst, settled)
    }

    #[test]
    fn follows_a_step_at_once() {
        // From the first sample on within 5 % of the step, no lag; once the
        // step has left the window, back to denoising.
        let (worst, settled) = step_errors(Extension::Symmetric);
        assert!(worst < 5.0, "worst error after the step {worst:.3}");
        assert!(settled < 0.7, "RMS once settled {settled:.3} (noise 1)");
    }

    #[test]
    fn symmetric_extension_follows_a_step_better_than_periodic() {
        let (symmetric, _) = step_errors(Extension::Symmetric);
        let (periodic, _) = step_errors(Extension::Periodic);
        assert!(
            2.0 * symmetric < periodic,
            "worst error after the step: symmetric {symmetric:.3}, periodic {periodic:.3}"
        );
    }

    #[test]
    fn constant_input_stays_constant_and_finite() {
        for ext in [Extension::Periodic, Extension::Symmetric] {
            let mut dn = WaveletDenoiser::with_options(32, ext, 1.0).unwrap();
            for _ in 0..100 {
                let y = dn.push(412.5);
                assert!(y.is_finite());
                assert!((y - 412.5).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn non_finite_samples_are_skipped_and_counted() {
        let mut dn = WaveletDenoiser::new(8).unwrap();
        for k in 0..20 {
            dn.push(k as f64);
        }
        assert!(dn.push(f64::NAN).is_nan());
        assert_eq!(dn.push(f64::INFINITY), f64::INFINITY);
        assert_eq!(dn.skipped_non_finite(), 2);
        for k in 20..40 {
            assert!(dn.push(k as f64).is_finite());
        }
    }

    #[test]
    fn window_must_be_a_power_of_two_from_8() {
        for bad in [0, 4, 12, 33, 8192] {
            let e = WaveletDenoiser::new(bad).unwrap_err();
            assert_eq!(e.key, "wavelet.window");
            assert_eq!(e.value, bad.to_string());
        }
        assert!(WaveletDenoiser::new(8).is_ok());
        assert!(WaveletDenoiser::with_options(32, Extension::Symmetric, f64::NAN).is_err());
    }
}
