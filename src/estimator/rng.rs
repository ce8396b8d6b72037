//! The seedable PRNGs, so no dependency is needed and a seed always gives
//! the same numbers. Not for cryptography.
//! - [`SplitMix64`] (Steele, Lea, Flood 2014): one `u64` of state, for weight
//!   initialisation and seeded tests; its state is saved with a model.
//! - [`Xoshiro256`]: the simulator's, with independent streams.
//!
//! Both give uniforms with 53 bits (`next_f64`, `uniform(lo, hi)`) and
//! Box–Muller normals (`normal`).

use std::f64::consts::TAU;

use serde::{Deserialize, Serialize};

/// SplitMix64 state: one `u64` advanced by the golden-ratio increment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1), 53 bits of resolution.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Standard normal (Box–Muller; one of the pair is discarded, which keeps
    /// the state a single `u64`).
    pub fn normal(&mut self) -> f64 {
        // 1 − U lies in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
    }
}

/// xoshiro256** (Blackman & Vigna), seeded through SplitMix64, with a cached
/// second Box–Muller normal: the simulator's generator, one independent
/// stream per subsystem (`stream` is mixed into the seed), so changing one
/// part of a scenario leaves the random numbers of the others as they were.
#[derive(Debug, Clone)]
pub struct Xoshiro256 {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

impl Xoshiro256 {
    pub fn new(seed: u64, stream: u64) -> Self {
        let mix = SplitMix64::new(seed).next_u64() ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mut state = SplitMix64::new(mix);
        // SplitMix64 never yields four zero words in a row, so the state is valid.
        let s = [
            state.next_u64(),
            state.next_u64(),
            state.next_u64(),
            state.next_u64(),
        ];
        Xoshiro256 {
            s,
            spare_normal: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1), 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Magnitude uniform in [lo, hi), random sign.
    pub fn signed(&mut self, lo: f64, hi: f64) -> f64 {
        let m = self.uniform(lo, hi);
        if self.next_u64() >> 63 == 0 {
            m
        } else {
            -m
        }
    }

    /// Standard normal (Box–Muller; the second value of each pair is kept).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = 1.0 - self.next_f64(); // (0, 1]: ln is finite
        let u2 = self.next_f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (TAU * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }
}

/// First-order Gauss–Markov process with standard deviation `sigma` and
/// correlation time `tau`, sampled every `dt`:
/// x ← φ·x + σ·√(1 − φ²)·w, φ = exp(−dt/τ).
#[derive(Debug, Clone)]
pub struct GaussMarkov {
    x: f64,
    phi: f64,
    q: f64,
}

impl GaussMarkov {
    /// Starts at `x0` (0 for a drift that starts from nothing, a draw of
    /// σ·N(0,1) for a process already in its steady state).
    pub fn new(sigma: f64, tau_s: f64, dt_s: f64, x0: f64) -> Self {
        let phi = (-dt_s / tau_s).exp();
        GaussMarkov {
            x: x0,
            phi,
            q: sigma * (1.0 - phi * phi).sqrt(),
        }
    }

    /// A process in its steady state from the first sample.
    pub fn stationary(sigma: f64, tau_s: f64, dt_s: f64, rng: &mut Xoshiro256) -> Self {
        let x0 = sigma * rng.normal();
        GaussMarkov::new(sigma, tau_s, dt_s, x0)
    }

    pub fn step(&mut self, rng: &mut Xoshiro256) -> f64 {
        self.x = self.phi * self.x + self.q * rng.normal();
        self.x
    }

    pub fn value(&self) -> f64 {
        self.x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_reference_sequence() {
        // First outputs for seed 1234567 of the reference algorithm (Vigna, splitmix64.c).
        let mut r = SplitMix64::new(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
        assert_eq!(r.next_u64(), 9817491932198370423);
    }

    #[test]
    fn normal_has_unit_moments() {
        let mut r = SplitMix64::new(7);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let x = r.normal();
            s += x;
            s2 += x * x;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let mut a = Xoshiro256::new(42, 3);
        let mut b = Xoshiro256::new(42, 3);
        let mut c = Xoshiro256::new(42, 6);
        let mut d = Xoshiro256::new(43, 3);
        let xa: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        let xd: Vec<u64> = (0..8).map(|_| d.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
        assert_ne!(xa, xd);
    }

    #[test]
    fn normals_have_unit_variance() {
        let mut r = Xoshiro256::new(7, 1);
        let n = 200_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let z = r.normal();
            s1 += z;
            s2 += z * z;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
        let u: Vec<f64> = (0..1000).map(|_| r.next_f64()).collect();
        assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
    }

    #[test]
    fn gauss_markov_keeps_its_sigma() {
        let mut r = Xoshiro256::new(3, 1);
        let mut gm = GaussMarkov::stationary(2.0, 1.0, 0.01, &mut r);
        let n = 400_000;
        let mut s2 = 0.0;
        for _ in 0..n {
            let x = gm.step(&mut r);
            s2 += x * x;
        }
        let sigma = (s2 / n as f64).sqrt();
        assert!((sigma - 2.0).abs() < 0.15, "sigma {sigma}");
    }
}
