//! A small deterministic PRNG, so the simulator needs no dependency and the
//! same seed gives the same bytes: xoshiro256** seeded through SplitMix64,
//! normals by Box–Muller.
//!
//! Every subsystem draws from its own [`Stream`], so that changing one part
//! of the options (say, the outage windows) leaves the random numbers of the
//! others (the magnetometer noise, the trajectory) exactly as they were.

use std::f64::consts::TAU;

/// Independent random streams, one per subsystem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stream {
    /// Error-model and mission parameters, drawn once at the start.
    Params = 1,
    /// Road roughness, turbulence, wind gusts, battery current noise.
    Trajectory = 2,
    /// Magnetometer noise and drift.
    Mag = 3,
    /// Accelerometer and gyro noise.
    Imu = 4,
    /// The autopilot's attitude estimate errors.
    Attitude = 5,
    /// GPS receiver errors and quality figures.
    Gps = 6,
    /// Per-outage draws (yaw drift rate, dead-reckoning error).
    Outage = 7,
    /// Transport delay of each record.
    Jitter = 8,
    /// The vehicle's mission and airframe (track orientation, survey heading,
    /// wind): kept apart so the truth can be regenerated without the sensors.
    Mission = 9,
    /// Battery monitor readings and CPU load.
    Power = 10,
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256** (Blackman & Vigna), with a cached second Box–Muller normal.
#[derive(Debug, Clone)]
pub(crate) struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

impl Rng {
    pub(crate) fn new(seed: u64, stream: Stream) -> Self {
        let mut sm = seed;
        let mix = splitmix64(&mut sm) ^ (stream as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mut state = mix;
        // SplitMix64 never yields four zero words in a row, so the state is valid.
        let s = [
            splitmix64(&mut state),
            splitmix64(&mut state),
            splitmix64(&mut state),
            splitmix64(&mut state),
        ];
        Rng {
            s,
            spare_normal: None,
        }
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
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
    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Magnitude uniform in [lo, hi), random sign.
    pub(crate) fn signed(&mut self, lo: f64, hi: f64) -> f64 {
        let m = self.range(lo, hi);
        if self.next_u64() >> 63 == 0 {
            m
        } else {
            -m
        }
    }

    /// Standard normal (Box–Muller; the second value of each pair is kept).
    pub(crate) fn gauss(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln is finite
        let u2 = self.uniform();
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
pub(crate) struct GaussMarkov {
    x: f64,
    phi: f64,
    q: f64,
}

impl GaussMarkov {
    /// Starts at `x0` (0 for a drift that starts from nothing, a draw of
    /// σ·N(0,1) for a process already in its steady state).
    pub(crate) fn new(sigma: f64, tau_s: f64, dt_s: f64, x0: f64) -> Self {
        let phi = (-dt_s / tau_s).exp();
        GaussMarkov {
            x: x0,
            phi,
            q: sigma * (1.0 - phi * phi).sqrt(),
        }
    }

    /// A process in its steady state from the first sample.
    pub(crate) fn stationary(sigma: f64, tau_s: f64, dt_s: f64, rng: &mut Rng) -> Self {
        let x0 = sigma * rng.gauss();
        GaussMarkov::new(sigma, tau_s, dt_s, x0)
    }

    pub(crate) fn step(&mut self, rng: &mut Rng) -> f64 {
        self.x = self.phi * self.x + self.q * rng.gauss();
        self.x
    }

    pub(crate) fn value(&self) -> f64 {
        self.x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let mut a = Rng::new(42, Stream::Mag);
        let mut b = Rng::new(42, Stream::Mag);
        let mut c = Rng::new(42, Stream::Gps);
        let mut d = Rng::new(43, Stream::Mag);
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
        let mut r = Rng::new(7, Stream::Params);
        let n = 200_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let z = r.gauss();
            s1 += z;
            s2 += z * z;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
        let u: Vec<f64> = (0..1000).map(|_| r.uniform()).collect();
        assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
    }

    #[test]
    fn gauss_markov_keeps_its_sigma() {
        let mut r = Rng::new(3, Stream::Params);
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
