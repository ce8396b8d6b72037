//! Yaw carried by the gyro alone.
//!
//! Once the autopilot fuses our heading its ATTITUDE.yaw follows us: carrying
//! our heading with ATTITUDE's increments would feed our own error back. The
//! gyro does not know what we send. Its yaw rate is the Euler yaw rate
//! `ψ̇ = (q sin φ + r cos φ) / cos θ` less what is learned while a reference
//! yaw (the GPS-aided autopilot yaw) is good: a body-z bias `b` (entering as
//! `b cos φ / cos θ`) and a scale error `s` (`s ψ̇`), so that
//! `ψ̇ = ψ̇_raw − b·cos φ/cos θ − s·ψ̇_raw`. A scale error matters as much as a
//! bias for a vehicle that circles: 1 % of ten turns is 36°.
//!
//! The filter keeps the running integrals `G = ∫ψ̇_raw`, `C = ∫cos φ/cos θ`
//! and the integration variance `V` in a time-indexed history, so the
//! increment between any two times in it is
//! `ΔG − b ΔC − s ΔG` with the current `b` and `s`, and its variance
//! `ΔV + [ΔC ΔG] P_bs [ΔC ΔG]ᵀ + σ²_bw Δt³/3` (the bias's random walk
//! through the interval). A three-state Kalman filter on `[ψ, b, s]` learns
//! `b` and `s` by comparing its gyro-carried yaw with the reference.
//!
//! The core uses it as: keep a fused heading at `t0`; heading at `t` is
//! `carry(YawAt { t0, heading, variance }, t)`.

use std::collections::VecDeque;

use crate::estimator::angle;

/// `cos θ` is floored here (pitch ±80°): closer to vertical, yaw is not defined.
const MIN_COS_PITCH: f64 = 0.17;
/// A reference or an increment may reach this far past the last gyro sample,
/// extrapolated with the last rate: RAW_IMU may come at a few hertz (the
/// stream rate a ground station asked for, in a log), and a heading carried
/// by a gyro sample 250 ms old but stopped 100 ms past it lags a vehicle
/// turning at 15°/s by 2°.
const MAX_EXTRAPOLATION_S: f64 = 0.5;
const MIN_REFERENCE_VARIANCE_RAD2: f64 = 1e-8;
const MIN_VARIANCE: f64 = 1e-16;
/// Whatever the input rate, the history holds at most this many samples.
const MAX_MARKS: usize = 200_000;
/// Beyond any gyro's range (2000°/s is 35 rad/s): a corrupt sample.
const MAX_RATE_RAD_S: f64 = 50.0;
/// A reference's variance is capped here (a σ of π: it says nothing).
const MAX_REFERENCE_VARIANCE_RAD2: f64 = 10.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GyroYawConfig {
    /// Angle random walk of the yaw rate, rad/√s: the gyro's noise density
    /// plus the error of integrating 25–50 Hz samples of a turning vehicle.
    pub arw_rad_sqrt_s: f64,
    /// Random walk of the body-z bias, rad/s/√s.
    pub bias_walk_rad_s_sqrt_s: f64,
    /// Prior σ of the body-z bias, rad/s.
    pub initial_bias_sigma_rad_s: f64,
    /// Prior σ of the scale error (1 = 100 %).
    pub initial_scale_sigma: f64,
    /// Random walk of the scale error, 1/√s.
    pub scale_walk_per_sqrt_s: f64,
    /// References closer together than this are skipped: the reference's
    /// own errors (a compass-dependent degree) change slowly, so fusing every
    /// ATTITUDE would count the same error many times.
    pub min_reference_interval_s: f64,
    /// χ² gate (1 degree of freedom) on the reference innovation.
    pub gate_chi2: f64,
    /// After this many references rejected in a row the yaw is re-aligned to
    /// the reference (it jumped: a reset of the autopilot's EKF).
    pub realign_after_rejections: u32,
    /// A longer step between gyro samples is a gap the gyro cannot bridge.
    pub max_dt_s: f64,
    /// How far back increments can be asked for, s.
    pub history_s: f64,
}

impl Default for GyroYawConfig {
    fn default() -> Self {
        Self {
            arw_rad_sqrt_s: 1e-3,
            bias_walk_rad_s_sqrt_s: 1e-5,
            initial_bias_sigma_rad_s: 0.5_f64.to_radians(),
            initial_scale_sigma: 0.01,
            scale_walk_per_sqrt_s: 1e-6,
            min_reference_interval_s: 0.5,
            // 99.9 % for one degree of freedom.
            gate_chi2: 10.83,
            realign_after_rejections: 5,
            max_dt_s: 0.5,
            history_s: 600.0,
        }
    }
}

/// A yaw at a time, with its variance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawAt {
    pub t_s: f64,
    pub yaw_rad: f64,
    pub variance_rad2: f64,
}

/// The gyro's yaw change between two times (not wrapped: turns count).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawIncrement {
    pub yaw_rad: f64,
    pub variance_rad2: f64,
}

/// What one gyro sample did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GyroStep {
    /// The first sample (or the first after a gap): the integrals start here.
    Started,
    Integrated,
    /// Longer than `max_dt_s` since the previous sample: history and yaw dropped,
    /// the learned bias and scale kept.
    Gap,
    /// Not finite, or not after the previous sample: ignored.
    Invalid,
}

/// What one reference yaw did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceStep {
    /// The yaw state (re)started from it.
    Aligned,
    Fused,
    /// Inside `min_reference_interval_s` of the last one fused.
    Skipped,
    Rejected,
    /// Rejected too many times in a row: the yaw was reset to it.
    Realigned,
    /// Not finite, or not covered by the gyro history.
    Invalid,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GyroYawCounters {
    pub invalid_gyro: u64,
    pub gaps: u64,
    pub fused: u64,
    pub rejected: u64,
    pub realigned: u64,
    pub invalid_reference: u64,
}

/// Running integrals at one gyro sample.
#[derive(Debug, Clone, Copy)]
struct Mark {
    t_s: f64,
    /// `∫ψ̇_raw dt`, rad.
    g: f64,
    /// `∫cos φ / cos θ dt`, s: how much a body-z bias enters the yaw.
    c: f64,
    /// Integration variance accumulated, rad².
    v: f64,
    /// The same as the carry claims it: on steps short enough to show how
    /// the rate moved, the rate's noise as measured (`sample_noise_rad2_s2`,
    /// at least the configured walk) in place of the trapezoid's bound, which
    /// takes a fast but smooth change of rate for noise; rad².
    w: f64,
    /// The yaw rate and bias coefficient at this sample, for extrapolation.
    rate: f64,
    coef: f64,
}

#[derive(Debug, Clone)]
pub struct GyroYaw {
    config: GyroYawConfig,
    marks: VecDeque<Mark>,
    /// `[ψ, b, s]`; ψ unwrapped, valid only while `yaw_known`.
    x: [f64; 3],
    p: [[f64; 3]; 3],
    yaw_known: bool,
    /// The yaw integrated with the bias and scale known at each step: smooth,
    /// unlike `G` corrected afterwards, which jumps when the bias is updated.
    integrated_rad: f64,
    last_reference_s: Option<f64>,
    rejections_in_a_row: u32,
    /// How many times the configured bias walk the references show: a bias
    /// that moves faster than the configuration says (a gyro warming up,
    /// SITL's drifting one) makes the innovations too large for their
    /// variance, and the walk grows until they fit.
    walk_scale: f64,
    /// Running mean of the normalised squared innovations.
    nis_mean: f64,
    /// The variance of one rate sample's error, (rad/s)², measured from how
    /// far each sample lies off the line through its neighbours; `None`
    /// before the first three samples close enough together.
    sample_noise_rad2_s2: Option<f64>,
    noise_samples: u32,
    counters: GyroYawCounters,
}

/// Memory of the measured rate noise, s.
const NOISE_MEMORY_S: f64 = 10.0;
/// Steps longer than this do not show what the rate did between samples:
/// the trapezoid's bound is kept for them.
const MAX_SMOOTH_STEP_S: f64 = 0.1;

/// The bias walk grows at most to this many times the configured one.
const MAX_WALK_SCALE: f64 = 50.0;
/// References the mean of the normalised innovations remembers (about).
const NIS_MEMORY: f64 = 50.0;
/// Above this mean the walk grows by `WALK_GROWTH` per reference; below
/// `NIS_LOW` it shrinks by `WALK_SHRINK` (a mean of 1 is a filter that fits).
const NIS_HIGH: f64 = 2.0;
const NIS_LOW: f64 = 1.2;
const WALK_GROWTH: f64 = 1.05;
const WALK_SHRINK: f64 = 1.02;

impl Default for GyroYaw {
    fn default() -> Self {
        Self::new(GyroYawConfig::default())
    }
}

impl GyroYaw {
    pub fn new(config: GyroYawConfig) -> Self {
        let mut p = [[0.0; 3]; 3];
        p[1][1] = config.initial_bias_sigma_rad_s.powi(2).max(MIN_VARIANCE);
        p[2][2] = config.initial_scale_sigma.powi(2).max(MIN_VARIANCE);
        Self {
            config,
            marks: VecDeque::new(),
            x: [0.0; 3],
            p,
            walk_scale: 1.0,
            nis_mean: 1.0,
            yaw_known: false,
            integrated_rad: 0.0,
            last_reference_s: None,
            rejections_in_a_row: 0,
            sample_noise_rad2_s2: None,
            noise_samples: 0,
            counters: GyroYawCounters::default(),
        }
    }

    /// Forgets everything, the learned bias and scale included.
    pub fn reset(&mut self) {
        *self = Self::new(self.config);
    }

    pub fn counters(&self) -> GyroYawCounters {
        self.counters
    }

    /// Body-z gyro bias learned, rad/s (subtract from `r`).
    pub fn bias_rad_s(&self) -> f64 {
        self.x[1]
    }

    pub fn bias_variance(&self) -> f64 {
        self.p[1][1]
    }

    /// Gyro yaw scale error learned (0.01: the gyro reads 1 % high).
    pub fn scale_error(&self) -> f64 {
        self.x[2]
    }

    pub fn scale_variance(&self) -> f64 {
        self.p[2][2]
    }

    /// Time of the last gyro sample integrated.
    pub fn last_time_s(&self) -> Option<f64> {
        self.marks.back().map(|m| m.t_s)
    }

    /// The reference-aligned yaw at the last gyro sample: the last reference
    /// carried by the gyro since. `None` before a reference or after a gap.
    pub fn yaw(&self) -> Option<YawAt> {
        let last = self.marks.back()?;
        self.yaw_known.then(|| YawAt {
            t_s: last.t_s,
            yaw_rad: angle::wrap_pi(self.x[0]),
            variance_rad2: self.p[0][0],
        })
    }

    /// The gyro-integrated yaw at the last sample (unwrapped, from an
    /// arbitrary origin, each step corrected with the bias and scale known
    /// then): a smooth, time-true yaw for comparing changes, e.g. against the
    /// magnetometer's.
    pub fn integrated_yaw_rad(&self) -> Option<f64> {
        self.marks.back().map(|_| self.integrated_rad)
    }

    /// One gyro sample at `t_s`: body rates (FRD, rad/s) and the roll and pitch
    /// that project them on the yaw axis (ours, not the autopilot's once
    /// those degrade).
    pub fn propagate(
        &mut self,
        t_s: f64,
        gyro_rad_s: [f64; 3],
        roll_rad: f64,
        pitch_rad: f64,
    ) -> GyroStep {
        let inputs = [
            t_s,
            gyro_rad_s[0],
            gyro_rad_s[1],
            gyro_rad_s[2],
            roll_rad,
            pitch_rad,
        ];
        if inputs.iter().any(|v| !v.is_finite())
            || gyro_rad_s.iter().any(|w| w.abs() > MAX_RATE_RAD_S)
        {
            self.counters.invalid_gyro += 1;
            return GyroStep::Invalid;
        }
        let (sf, cf) = roll_rad.sin_cos();
        let ct = pitch_rad.cos().max(MIN_COS_PITCH);
        let rate = (gyro_rad_s[1] * sf + gyro_rad_s[2] * cf) / ct;
        let coef = cf / ct;
        let Some(last) = self.marks.back().copied() else {
            self.marks.push_back(Mark {
                t_s,
                g: 0.0,
                c: 0.0,
                v: 0.0,
                w: 0.0,
                rate,
                coef,
            });
            return GyroStep::Started;
        };
        let dt = t_s - last.t_s;
        if !(dt > 0.0) {
            self.counters.invalid_gyro += 1;
            return GyroStep::Invalid;
        }
        if dt > self.config.max_dt_s {
            self.counters.gaps += 1;
            self.marks.clear();
            self.marks.push_back(Mark {
                t_s,
                g: 0.0,
                c: 0.0,
                v: 0.0,
                w: 0.0,
                rate,
                coef,
            });
            self.forget_yaw();
            return GyroStep::Gap;
        }
        let dg = 0.5 * (last.rate + rate) * dt;
        let dc = 0.5 * (last.coef + coef) * dt;
        // The trapezoid is exact for a rate linear in time; a rate that turned
        // within the step is off by up to its change over the step.
        let walk = self.config.arw_rad_sqrt_s.powi(2) * dt;
        let dv = walk + ((rate - last.rate) * dt).powi(2) / 12.0;
        let dw = match self.measure_sample_noise(t_s, rate) {
            Some(n) if dt <= MAX_SMOOTH_STEP_S => walk.max(n * dt * dt),
            _ => dv,
        };
        self.marks.push_back(Mark {
            t_s,
            g: last.g + dg,
            c: last.c + dc,
            v: last.v + dv,
            w: last.w + dw,
            rate,
            coef,
        });
        while self.marks.len() > MAX_MARKS
            || self
                .marks
                .front()
                .is_some_and(|m| t_s - m.t_s > self.config.history_s)
        {
            self.marks.pop_front();
        }
        self.predict(dt, dg, dc, dv);
        GyroStep::Integrated
    }

    /// The bias walk in use, rad/s/√s.
    pub fn bias_walk(&self) -> f64 {
        self.config.bias_walk_rad_s_sqrt_s * self.walk_scale
    }

    fn adapt_walk(&mut self, nis: f64) {
        self.nis_mean += (nis - self.nis_mean) / NIS_MEMORY;
        if self.nis_mean > NIS_HIGH {
            self.walk_scale = (self.walk_scale * WALK_GROWTH).min(MAX_WALK_SCALE);
        } else if self.nis_mean < NIS_LOW {
            self.walk_scale = (self.walk_scale / WALK_SHRINK).max(1.0);
        }
    }

    /// x ← F x, P ← F P Fᵀ + Q with ψ += dg − b dc − s dg, F = [[1, −dc, −dg], [0, 1, 0], [0, 0, 1]].
    fn predict(&mut self, dt: f64, dg: f64, dc: f64, dv: f64) {
        let [yaw, b, s] = self.x;
        self.x[0] = yaw + dg - b * dc - s * dg;
        self.integrated_rad += dg - b * dc - s * dg;
        let f = [[1.0, -dc, -dg], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut p = mul_abt(&mul(&f, &self.p), &f);
        p[0][0] += dv;
        p[1][1] += self.bias_walk().powi(2) * dt;
        p[2][2] += self.config.scale_walk_per_sqrt_s.powi(2) * dt;
        self.p = p;
        self.tidy();
    }

    fn forget_yaw(&mut self) {
        self.yaw_known = false;
        self.x[0] = 0.0;
        self.p[0] = [0.0; 3];
        for row in self.p.iter_mut() {
            row[0] = 0.0;
        }
        self.rejections_in_a_row = 0;
    }

    /// A reference yaw (the autopilot's while GPS is good) at `t_s` with its
    /// variance. Only feed it while the reference is independent of what we
    /// send: never once the autopilot fuses our heading.
    pub fn observe_reference(
        &mut self,
        t_s: f64,
        yaw_rad: f64,
        variance_rad2: f64,
    ) -> ReferenceStep {
        if !(t_s.is_finite()
            && yaw_rad.is_finite()
            && variance_rad2.is_finite()
            && variance_rad2 >= 0.0)
        {
            self.counters.invalid_reference += 1;
            return ReferenceStep::Invalid;
        }
        let r = variance_rad2.clamp(MIN_REFERENCE_VARIANCE_RAD2, MAX_REFERENCE_VARIANCE_RAD2);
        let Some(last) = self.marks.back().copied() else {
            self.counters.invalid_reference += 1;
            return ReferenceStep::Invalid;
        };
        // The integrals between the last gyro sample and the reference's time.
        let Some(at_ref) = self.cumulative_at(t_s) else {
            self.counters.invalid_reference += 1;
            return ReferenceStep::Invalid;
        };
        let (dg, dc, dv) = (
            at_ref.0 - last.g,
            at_ref.1 - last.c,
            (at_ref.2 - last.v).abs(),
        );
        let [yaw, b, s] = self.x;
        if !self.yaw_known {
            // Start the yaw from the reference, carried to the last gyro sample.
            self.x[0] = yaw_rad - (dg - b * dc - s * dg);
            self.p[0] = [r + dv, 0.0, 0.0];
            for row in self.p.iter_mut().skip(1) {
                row[0] = 0.0;
            }
            self.yaw_known = true;
            self.last_reference_s = Some(t_s);
            self.rejections_in_a_row = 0;
            return ReferenceStep::Aligned;
        }
        if self
            .last_reference_s
            .is_some_and(|t0| (t_s - t0).abs() < self.config.min_reference_interval_s)
        {
            return ReferenceStep::Skipped;
        }
        // Predicted reference: ψ + (ΔG − b ΔC − s ΔG); H = ∂/∂[ψ, b, s].
        let predicted = yaw + dg - b * dc - s * dg;
        let h = [1.0, -dc, -dg];
        let nu = angle::diff(yaw_rad, predicted);
        let ph: [f64; 3] = [0, 1, 2].map(|i| (0..3).map(|j| self.p[i][j] * h[j]).sum());
        let sv = (0..3).map(|i| h[i] * ph[i]).sum::<f64>() + r + dv;
        if !(sv > 0.0 && sv.is_finite()) {
            self.counters.invalid_reference += 1;
            return ReferenceStep::Invalid;
        }
        self.last_reference_s = Some(t_s);
        self.adapt_walk((nu * nu / sv).min(self.config.gate_chi2));
        if !(nu * nu / sv <= self.config.gate_chi2) {
            self.counters.rejected += 1;
            self.rejections_in_a_row += 1;
            if self.rejections_in_a_row >= self.config.realign_after_rejections {
                self.counters.realigned += 1;
                self.yaw_known = false;
                self.observe_reference(t_s, yaw_rad, variance_rad2);
                return ReferenceStep::Realigned;
            }
            return ReferenceStep::Rejected;
        }
        self.rejections_in_a_row = 0;
        let k = ph.map(|v| v / sv);
        for i in 0..3 {
            self.x[i] += k[i] * nu;
        }
        // Joseph form: P = (I − k hᵀ) P (I − k hᵀ)ᵀ + k (r + dv) kᵀ.
        let mut ikh = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                ikh[i][j] = f64::from(u8::from(i == j)) - k[i] * h[j];
            }
        }
        let mut p = mul_abt(&mul(&ikh, &self.p), &ikh);
        for i in 0..3 {
            for j in 0..3 {
                p[i][j] += k[i] * k[j] * (r + dv);
            }
        }
        self.p = p;
        self.tidy();
        self.counters.fused += 1;
        ReferenceStep::Fused
    }

    /// The gyro's yaw change from `t0_s` to `t1_s` (either order), with the
    /// bias and scale as now known; `None` outside the history.
    pub fn increment(&self, t0_s: f64, t1_s: f64) -> Option<YawIncrement> {
        let a = self.cumulative_at(t0_s)?;
        let b = self.cumulative_at(t1_s)?;
        let (dg, dc, dv) = (b.0 - a.0, b.1 - a.1, (b.2 - a.2).abs());
        let yaw = dg - self.x[1] * dc - self.x[2] * dg;
        let j = [dc, dg];
        let pbs = [[self.p[1][1], self.p[1][2]], [self.p[2][1], self.p[2][2]]];
        let from_estimates = j[0] * (pbs[0][0] * j[0] + pbs[0][1] * j[1])
            + j[1] * (pbs[1][0] * j[0] + pbs[1][1] * j[1]);
        let span = (t1_s - t0_s).abs();
        let walk = self.bias_walk().powi(2) * span.powi(3) / 3.0;
        Some(YawIncrement {
            yaw_rad: yaw,
            variance_rad2: dv + from_estimates.max(0.0) + walk,
        })
    }

    /// What a constant drift does not explain of the gyro's yaw carried to
    /// `t_s`, as a heading fusion of time constant `tau_s` sees it, rad²:
    /// the integrated noise, the scale error over the turning done, the
    /// bias's walk. The fusion's offset is a mean over the samples of the
    /// last minutes weighted `e^(−lag/τ)`, and a filter that follows a
    /// constant drift on its own keeps only this. An increment `s` seconds
    /// before `t_s` is in the carry of every sample older than it, a share
    /// `e^(−s/τ)` of the weight: its variance (`W`, the noise as measured)
    /// counts `e^(−2s/τ)` (a walk's `q·τ` over the last τ becomes `q·τ/2`),
    /// the turning a scale error multiplies `e^(−s/τ)`. `None` where the
    /// history does not reach `t_s`.
    pub fn fused_wander_variance(&self, t_s: f64, tau_s: f64) -> Option<f64> {
        let (noise, turning) = self.fused_noise_and_turning(t_s, tau_s)?;
        if !(tau_s.is_finite() && tau_s > 0.0) {
            return Some(0.0);
        }
        let walk = self.bias_walk().powi(2) * tau_s.powi(3) / 3.0;
        Some(noise + (self.p[2][2] * turning * turning).max(0.0) + walk)
    }

    /// The integrated noise (`W`, weighted `e^(−2s/τ)`) and the turning
    /// (weighted `e^(−s/τ)`) in the carry to `t_s`.
    fn fused_noise_and_turning(&self, t_s: f64, tau_s: f64) -> Option<(f64, f64)> {
        let (g_now, _, _, w_now) = self.cumulative_at(t_s)?;
        if !(tau_s.is_finite() && tau_s > 0.0) {
            return Some((0.0, 0.0));
        }
        let (mut prev_t, mut prev_g, mut prev_w) = (t_s, g_now, w_now);
        let (mut noise, mut turning) = (0.0, 0.0);
        for m in self.marks.iter().rev().skip_while(|m| m.t_s > t_s) {
            let k = (-(t_s - 0.5 * (prev_t + m.t_s)) / tau_s).exp();
            noise += (prev_w - m.w).max(0.0) * k * k;
            turning += (prev_g - m.g) * k;
            (prev_t, prev_g, prev_w) = (m.t_s, m.g, m.w);
            if t_s - m.t_s > 5.0 * tau_s {
                break;
            }
        }
        Some((noise, turning))
    }

    /// The error variance of one rate sample, (rad/s)², updated with a new
    /// sample at `t_s`: the middle one of the last three lies off the line
    /// through its neighbours by its own error less theirs interpolated, a
    /// variance `1 + a² + b²` times one sample's for white noise (`a`, `b`
    /// the interpolation weights). The rate's own curvature counts as
    /// noise; so does a vibration the gyro sees. Steps longer than
    /// `MAX_SMOOTH_STEP_S` are not measured.
    fn measure_sample_noise(&mut self, t_s: f64, rate: f64) -> Option<f64> {
        let n = self.marks.len();
        if n >= 2 {
            let (m0, m1) = (self.marks[n - 2], self.marks[n - 1]);
            let span = t_s - m0.t_s;
            if span > 0.0
                && t_s - m1.t_s <= MAX_SMOOTH_STEP_S
                && m1.t_s - m0.t_s <= MAX_SMOOTH_STEP_S
            {
                let a = (t_s - m1.t_s) / span;
                let b = 1.0 - a;
                let off = m1.rate - (a * m0.rate + b * rate);
                let sample = off * off / (1.0 + a * a + b * b);
                self.noise_samples = self.noise_samples.saturating_add(1);
                let w = (1.0 / f64::from(self.noise_samples))
                    .max(1.0 - (-(t_s - m1.t_s) / NOISE_MEMORY_S).exp());
                let prev = self.sample_noise_rad2_s2.unwrap_or(sample);
                self.sample_noise_rad2_s2 = Some(prev + w * (sample - prev));
            }
        }
        self.sample_noise_rad2_s2
    }

    /// The increment from `t0_s` to the last gyro sample.
    pub fn increment_since(&self, t0_s: f64) -> Option<YawIncrement> {
        self.increment(t0_s, self.last_time_s()?)
    }

    /// A yaw known at `anchor.t_s` carried by the gyro to `t_s`: the anchor's
    /// variance plus the increment's.
    pub fn carry(&self, anchor: YawAt, t_s: f64) -> Option<YawAt> {
        if !(anchor.yaw_rad.is_finite() && anchor.variance_rad2.is_finite()) {
            return None;
        }
        let inc = self.increment(anchor.t_s, t_s)?;
        Some(YawAt {
            t_s,
            yaw_rad: angle::wrap_pi(anchor.yaw_rad + inc.yaw_rad),
            variance_rad2: anchor.variance_rad2.max(0.0) + inc.variance_rad2,
        })
    }

    /// `(G, C, V, W)` at `t_s`: interpolated inside the history,
    /// extrapolated with the last rate (and the configured walk) a little
    /// past its end.
    fn cumulative_at(&self, t_s: f64) -> Option<(f64, f64, f64, f64)> {
        if !t_s.is_finite() {
            return None;
        }
        let first = self.marks.front()?;
        let last = self.marks.back()?;
        if t_s < first.t_s {
            return None;
        }
        if t_s >= last.t_s {
            let tau = t_s - last.t_s;
            if tau > MAX_EXTRAPOLATION_S {
                return None;
            }
            let v = self.config.arw_rad_sqrt_s.powi(2) * tau;
            return Some((
                last.g + last.rate * tau,
                last.c + last.coef * tau,
                last.v + v,
                last.w + v,
            ));
        }
        let i = self.marks.partition_point(|m| m.t_s <= t_s);
        let (m0, m1) = (self.marks.get(i.checked_sub(1)?)?, self.marks.get(i)?);
        let w = (t_s - m0.t_s) / (m1.t_s - m0.t_s);
        let lerp = |a: f64, b: f64| a + w * (b - a);
        Some((
            lerp(m0.g, m1.g),
            lerp(m0.c, m1.c),
            lerp(m0.v, m1.v),
            lerp(m0.w, m1.w),
        ))
    }

    fn tidy(&mut self) {
        let p = &mut self.p;
        for i in 0..3 {
            for j in (i + 1)..3 {
                let m = 0.5 * (p[i][j] + p[j][i]);
                p[i][j] = m;
                p[j][i] = m;
            }
            p[i][i] = p[i][i].max(MIN_VARIANCE);
        }
        if p.iter().flatten().any(|v| !v.is_finite()) || self.x.iter().any(|v| !v.is_finite()) {
            let fresh = Self::new(self.config);
            self.p = fresh.p;
            self.x = fresh.x;
            self.yaw_known = false;
        }
    }
}

fn mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// `A Bᵀ`.
fn mul_abt(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[j][k]).sum();
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    #[test]
    fn given_a_level_turn_when_integrated_then_the_increment_is_the_turn() {
        let mut g = GyroYaw::default();
        for k in 0..=500 {
            g.propagate(f64::from(k) * 0.02, [0.0, 0.0, deg(36.0)], 0.0, 0.0);
        }
        let inc = g.increment(0.0, 10.0).unwrap();
        assert!(
            (inc.yaw_rad - deg(360.0)).abs() < 1e-9,
            "{}",
            inc.yaw_rad.to_degrees()
        );
        let half = g.increment(2.5, 7.51).unwrap();
        assert!((half.yaw_rad - deg(36.0 * 5.01)).abs() < 1e-9);
        assert!(inc.variance_rad2 > half.variance_rad2);
        assert!(g.increment(-1.0, 5.0).is_none());
    }

    #[test]
    fn given_an_unlearned_bias_when_asked_what_a_constant_drift_does_not_explain_then_the_bias_is_left_out(
    ) {
        let (mut still, mut turning) = (GyroYaw::default(), GyroYaw::default());
        for k in 0..=1000 {
            let t = f64::from(k) * 0.02;
            still.propagate(t, [0.0, 0.0, 0.0], 0.0, 0.0);
            turning.propagate(t, [0.0, 0.0, deg(36.0)], 0.0, 0.0);
        }
        let full = still.increment(5.0, 20.0).unwrap().variance_rad2;
        let wander = still.fused_wander_variance(20.0, 15.0).unwrap();
        // The prior bias over 15 s is most of the increment's variance.
        assert!(wander > 0.0 && wander < 0.1 * full, "{wander} vs {full}");
        // Turning, the scale error's share counts.
        let turned = turning.fused_wander_variance(20.0, 15.0).unwrap();
        assert!(turned > 10.0 * wander, "{turned} vs {wander}");
        assert!(still.fused_wander_variance(-5.0, 15.0).is_none());
    }

    #[test]
    fn given_a_long_history_the_fused_noise_is_half_the_walk_over_tau() {
        let mut g = GyroYaw::default();
        for k in 0..=10_000 {
            g.propagate(f64::from(k) * 0.02, [0.0; 3], 0.0, 0.0);
        }
        let (tau, arw): (f64, f64) = (15.0, GyroYawConfig::default().arw_rad_sqrt_s);
        let walk = g.bias_walk().powi(2) * tau.powi(3) / 3.0;
        let noise = g.fused_wander_variance(200.0, tau).unwrap() - walk;
        let half = arw * arw * tau / 2.0;
        assert!((noise / half - 1.0).abs() < 0.01, "{noise} vs {half}");
    }

    /// The noise part of the carry at 200 s (fusion τ 15 s) of a level
    /// vehicle whose yaw rate, sampled at 20 Hz, is `rate(t)`, and what the
    /// trapezoid's bound `(Δrate·dt)²/12` a step would have made of it.
    fn carried_noise(mut rate: impl FnMut(f64) -> f64) -> (f64, f64) {
        let tau: f64 = 15.0;
        let mut g = GyroYaw::default();
        let mut bound = 0.0;
        let mut last: Option<f64> = None;
        for k in 0..=4000 {
            let t = f64::from(k) * 0.05;
            let r = rate(t);
            g.propagate(t, [0.0, 0.0, r], 0.0, 0.0);
            if let Some(p) = last {
                let w = (-(200.0 - (t - 0.025)) / tau).exp();
                bound += ((r - p) * 0.05f64).powi(2) / 12.0 * w * w;
            }
            last = Some(r);
        }
        (g.fused_noise_and_turning(200.0, tau).unwrap().0, bound)
    }

    /// What the configured walk alone gives over a long history.
    fn configured_noise() -> f64 {
        let (tau, arw): (f64, f64) = (15.0, GyroYawConfig::default().arw_rad_sqrt_s);
        arw * arw * tau / 2.0
    }

    #[test]
    fn given_a_smooth_fast_changing_turn_then_the_carry_claims_the_configured_walk_not_the_trapezoids_bound(
    ) {
        // S-curves: ±60°/s, a period of 3 s: the rate changes by up to
        // 6°/s a step, smoothly.
        let (noise, bound) =
            carried_noise(|t| deg(60.0) * (2.0 * std::f64::consts::PI * t / 3.0).sin());
        let walk = configured_noise();
        assert!(bound > 5.0 * walk, "the bound {bound} vs the walk {walk}");
        assert!((noise / walk - 1.0).abs() < 0.02, "{noise} vs {walk}");
    }

    #[test]
    fn given_a_noisy_gyro_then_the_carry_claims_its_measured_noise() {
        // 20 mrad/s of white noise a sample at 20 Hz: a walk of
        // 0.02·√0.05 = 4.5e-3 rad/√s, 4.5 times the configured one.
        let mut rng = crate::estimator::rng::Xoshiro256::new(7, 0);
        let (noise, _) = carried_noise(|_| 0.02 * rng.normal());
        let expected = 0.02f64.powi(2) * 0.05 * 15.0 / 2.0;
        assert!(expected > 10.0 * configured_noise());
        assert!(
            (noise / expected - 1.0).abs() < 0.25,
            "{noise} vs {expected}"
        );
    }

    #[test]
    fn given_a_banked_vehicle_when_turning_then_the_rate_is_projected_on_the_yaw_axis() {
        // Banked 30° in a level 20°/s turn: q = ψ̇ sin φ, r = ψ̇ cos φ.
        let (phi, rate) = (deg(30.0), deg(20.0));
        let mut g = GyroYaw::default();
        for k in 0..=100 {
            g.propagate(
                f64::from(k) * 0.02,
                [0.0, rate * phi.sin(), rate * phi.cos()],
                phi,
                0.0,
            );
        }
        assert!((g.increment_since(0.0).unwrap().yaw_rad - deg(40.0)).abs() < 1e-9);
    }

    #[test]
    fn given_a_reference_and_a_biased_gyro_when_observed_then_bias_is_learned() {
        let mut g = GyroYaw::default();
        let bias = deg(0.3);
        for k in 0..(200 * 50) {
            let t = f64::from(k) * 0.02;
            g.propagate(t, [0.0, 0.0, bias], 0.0, 0.0);
            g.observe_reference(t, 0.0, deg(1.0).powi(2));
        }
        assert!(
            (g.bias_rad_s() - bias).abs() < deg(0.005),
            "{}",
            g.bias_rad_s().to_degrees()
        );
        assert!(g.bias_variance().sqrt() < deg(0.01));
        let c = g.counters();
        assert!(c.fused > 390 && c.fused < 410, "{c:?}");
    }

    #[test]
    fn given_bad_inputs_when_fed_then_they_are_ignored_and_counted() {
        let mut g = GyroYaw::default();
        assert_eq!(g.observe_reference(0.0, 0.0, 1e-4), ReferenceStep::Invalid);
        assert_eq!(g.propagate(0.0, [0.0; 3], 0.0, 0.0), GyroStep::Started);
        assert_eq!(g.propagate(f64::NAN, [0.0; 3], 0.0, 0.0), GyroStep::Invalid);
        assert_eq!(
            g.propagate(0.02, [f64::INFINITY, 0.0, 0.0], 0.0, 0.0),
            GyroStep::Invalid
        );
        assert_eq!(g.propagate(0.0, [0.0; 3], 0.0, 0.0), GyroStep::Invalid);
        assert_eq!(
            g.propagate(0.02, [0.0; 3], 0.0, deg(90.0)),
            GyroStep::Integrated
        );
        assert_eq!(
            g.observe_reference(0.02, f64::NAN, 1e-4),
            ReferenceStep::Invalid
        );
        assert_eq!(g.observe_reference(0.02, 0.0, -1.0), ReferenceStep::Invalid);
        assert_eq!(g.observe_reference(5.0, 0.0, 1e-4), ReferenceStep::Invalid);
        assert_eq!(g.observe_reference(0.02, 0.0, 0.0), ReferenceStep::Aligned);
        assert_eq!(g.propagate(1e12, [0.0; 3], 0.0, 0.0), GyroStep::Gap);
        assert!(g.yaw().is_none());
        assert!(g.increment(0.0, 0.02).is_none());
        assert!(g
            .carry(
                YawAt {
                    t_s: 1e12,
                    yaw_rad: f64::NAN,
                    variance_rad2: 0.0
                },
                1e12
            )
            .is_none());
        assert_eq!(g.counters().invalid_gyro, 3);
        assert_eq!(g.counters().invalid_reference, 4);
    }

    #[test]
    fn given_a_jumped_reference_when_rejected_in_a_row_then_the_yaw_realigns() {
        let mut g = GyroYaw::default();
        let mut steps = Vec::new();
        for k in 0..(30 * 50) {
            let t = f64::from(k) * 0.02;
            g.propagate(t, [0.0; 3], 0.0, 0.0);
            let reference = if t < 20.0 { 0.0 } else { deg(30.0) };
            steps.push(g.observe_reference(t, reference, deg(0.5).powi(2)));
        }
        assert_eq!(g.counters().realigned, 1);
        assert_eq!(g.counters().rejected, 5);
        assert!(angle::diff(g.yaw().unwrap().yaw_rad, deg(30.0)).abs() < deg(0.1));
        assert!(steps.contains(&ReferenceStep::Realigned));
    }
}
