//! A wrap-safe residual network: a correction `δ` added to
//! the raw heading, from the heading's harmonics, the tilt, the field's
//! departure from the WMM and the battery current.
//!
//! # Model
//! The heading enters only through `sin m, cos m, sin 2m, cos 2m`, so the
//! model has no seam: `m = ±180°` is one point of its input. Inputs,
//! normalised to about ±1:
//!
//! ```text
//! x = [sin m, cos m, sin 2m, cos 2m, φ/T, θ/T, ΔF/F₀, ΔI/I₀, i/C]
//!     T = 20°, ΔF = |m_body| / |B_wmm| − 1 (F₀ = 0.1), ΔI = inclination
//!     of the levelled field − the WMM's (I₀ = 6°), i = battery current (C = 10 A)
//! δ(x) = wᵀ ψ(x) + Σⱼ vⱼ tanh(aⱼᵀ [x, 1])          (radians)
//! heading = wrap(m + δ)
//! ```
//!
//! `ψ` is a functional-link layer with the first-order physics of a
//! residual iron error: a body-frame bias `e` the heading was not corrected
//! for gives `Δψ ≈ −(eₓ sin ψ + e_y cos ψ)/H − e_z(θ sin ψ − φ cos ψ)/H`,
//! and a current-proportional one the same with `e = c·i`: products of the
//! heading's harmonics with 1, the tilt and the current.
//!
//! ```text
//! ψ = [1, s, c, s₂, c₂, φs, φc, θs, θc, φ, θ, ΔF, ΔI, i, i s, i c]
//! ```
//!
//! The `hidden` tanh neurons see all of `x` and learn what the physics
//! terms miss. Output weights `w`, `v` start at zero, so an untrained model
//! is the raw heading; hidden weights `aⱼ` start small and seeded.
//!
//! Missing inputs: without the Earth's field (no position) `ΔF = ΔI = 0`
//! for `predict` and the sample does not train (counted); without a
//! current reading `i = 0` and those terms say nothing. A vehicle that
//! never reports current keeps its current weights at the prior.
//!
//! # Training: decoupled EKF
//! The weights are the state of a Kalman filter with a random walk (so the
//! model follows slow change, e.g. a drifting hard iron) and `δ` as the
//! measurement function. The weights are split into groups (the output
//! layer `[w, v]`, and each hidden neuron's `aⱼ`), each with its own
//! covariance `Pᵢ`, cross-covariances dropped (Puskorius & Feldkamp's
//! decoupled EKF): the cost is `Σ nᵢ²` instead of `(Σ nᵢ)²`.
//!
//! ```text
//! ν = diff(d, m + δ)                  innovation, the short way round
//! Hᵢ = ∂δ/∂θᵢ                         analytic
//! S = Σᵢ Hᵢ Pᵢ Hᵢᵀ + R,  R = max(r², R̂)
//! gᵢ = Pᵢ Hᵢᵀ;  θᵢ ← θᵢ + gᵢ ν / S;  Pᵢ ← Pᵢ − gᵢ gᵢᵀ / S + Qᵢ dt
//! ```
//!
//! The downdate is a rank-one product of one vector with itself, so `Pᵢ`
//! stays exactly symmetric; `S > Hᵢ Pᵢ Hᵢᵀ` keeps it positive definite, and
//! the diagonal is floored (`P_FLOOR` of the prior) against round-off and
//! capped at the prior (the random walk saturates) against wind-up in
//! directions the data does not excite. `Qᵢ = process_noise_per_s · P₀ᵢ`
//! per second of sample time.
//!
//! # Gating
//! Once `gate_after` samples are accepted, a sample with
//! `ν² > gate_sigma² S` is rejected (the χ² test, one degree of freedom),
//! counted, and the model left as it was; after `gate_reopen_after`
//! rejections in a row the next is accepted and `R̂` raised to its `ν²`.
//!
//! # Variance
//! `predict` reports `Σᵢ Hᵢ Pᵢ Hᵢᵀ + max(R̂, r²)`, floored at
//! `sigma_floor_deg`²: the weights' uncertainty at this input plus the
//! innovation noise, `R̂` the running mean of `ν² − Σ Hᵢ Pᵢ Hᵢᵀ` over
//! accepted new samples.

use serde::{Deserialize, Serialize};

use crate::estimator::compensator::gate::{Gate, GateRule};

use super::{CompInput, Compensator, Estimate, ModelState, TrainOutcome, Uncertainty};
use crate::estimator::angle;
use crate::estimator::config_check::{ConfigError, Section};
use crate::estimator::heading;
use crate::estimator::rng::SplitMix64;

const KEY: &str = "compensator.residual";

/// Tilt scale `T`, radians (20°).
const TILT_SCALE_RAD: f64 = 0.349;
/// Scale of the relative field magnitude error `F₀`.
const MAGNITUDE_SCALE: f64 = 0.1;
/// Scale of the inclination error `I₀`, radians (6°).
const INCLINATION_SCALE_RAD: f64 = 0.105;
/// Current scale `C`, A.
const CURRENT_SCALE_A: f64 = 10.0;
/// Inputs of the hidden layer.
const N_IN: usize = 9;
/// Functional-link terms.
const N_LINK: usize = 16;
/// Diagonal floor of each covariance, as a fraction of its prior.
const P_FLOOR: f64 = 1e-9;

/// `[compensator.residual]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResidualConfig {
    /// Hidden tanh neurons (0: the functional-link layer alone).
    pub hidden: usize,
    /// Prior σ of each output weight (`w`, `v`), degrees of heading.
    pub prior_sigma_deg: f64,
    /// Prior σ of each hidden input weight (inputs are normalised).
    pub hidden_prior_sigma: f64,
    /// Random walk of the weights: variance added per second, as a share of the prior.
    pub process_noise_per_s: f64,
    /// Floor of the innovation noise σ, degrees.
    pub r_deg: f64,
    /// Innovation gate, standard deviations.
    pub gate_sigma: f64,
    /// Accepted samples before the gate is applied.
    pub gate_after: u64,
    /// Consecutive rejections after which the next sample is accepted anyway.
    pub gate_reopen_after: u32,
    /// Length, in accepted new samples, of the running mean that estimates R̂.
    pub innovation_window: u32,
    /// Floor of the reported standard deviation, degrees.
    pub sigma_floor_deg: f64,
    /// Seed of the hidden weights.
    pub seed: u64,
}

impl Default for ResidualConfig {
    fn default() -> Self {
        ResidualConfig {
            hidden: 6,
            prior_sigma_deg: 10.0,
            hidden_prior_sigma: 1.0,
            process_noise_per_s: 3e-7,
            r_deg: 0.5,
            gate_sigma: 5.0,
            gate_after: 100,
            gate_reopen_after: 50,
            innovation_window: 500,
            sigma_floor_deg: 0.2,
            seed: 0x5EED_0F_4E57,
        }
    }
}

const SECTION: Section = Section(KEY);

impl ResidualConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// The first bad value, with its full key and what would be accepted.
    pub fn validate(&self) -> Result<(), ConfigError> {
        SECTION.check_range("hidden", self.hidden, 0, 32)?;
        SECTION.check_range("prior_sigma_deg", self.prior_sigma_deg, 0.1, 180.0)?;
        SECTION.check_range("hidden_prior_sigma", self.hidden_prior_sigma, 1e-3, 10.0)?;
        SECTION.check_range("process_noise_per_s", self.process_noise_per_s, 0.0, 1.0)?;
        SECTION.check_range("r_deg", self.r_deg, 1e-3, 90.0)?;
        SECTION.check_range("gate_sigma", self.gate_sigma, 1.0, 1e6)?;
        SECTION.check_range("gate_reopen_after", self.gate_reopen_after, 1, u32::MAX)?;
        SECTION.check_range("innovation_window", self.innovation_window, 1, 1_000_000)?;
        SECTION.check_range("sigma_floor_deg", self.sigma_floor_deg, 1e-4, 90.0)?;
        Ok(())
    }
}

/// Counters: nothing refused is hidden.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResidualStats {
    pub new_samples: u64,
    pub accepted: u64,
    pub rejected_gate: u64,
    pub gate_reopened: u64,
    /// A heading, attitude, field, current or reference NaN or infinite: skipped.
    pub non_finite: u64,
    /// No Earth field to compare the field with (no position yet): skipped.
    pub no_earth_field: u64,
    /// Updates refused because they would not stay finite.
    pub numeric_skipped: u64,
}

/// One group of weights and its covariance (row-major, `n × n`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Group {
    theta: Vec<f64>,
    p: Vec<f64>,
    /// Prior variance: the cap of the diagonal and the scale of `Q`.
    p0: f64,
}

impl Group {
    fn new(theta: Vec<f64>, p0: f64) -> Group {
        let n = theta.len();
        let mut p = vec![0.0; n * n];
        for i in 0..n {
            p[i * n + i] = p0;
        }
        Group { theta, p, p0 }
    }

    fn n(&self) -> usize {
        self.theta.len()
    }

    /// `H P Hᵀ`, from the upper triangle (P is symmetric).
    fn quadratic(&self, h: &[f64]) -> f64 {
        let n = self.n();
        let mut q = 0.0;
        for i in 0..n {
            let row = &self.p[i * n..(i + 1) * n];
            let off: f64 = row[i + 1..]
                .iter()
                .zip(&h[i + 1..])
                .map(|(p, x)| p * x)
                .sum();
            q += h[i] * (row[i] * h[i] + 2.0 * off);
        }
        q
    }

    /// `P Hᵀ`.
    fn p_h(&self, h: &[f64]) -> Vec<f64> {
        let n = self.n();
        (0..n)
            .map(|i| (0..n).map(|j| self.p[i * n + j] * h[j]).sum())
            .collect()
    }

    fn is_valid(&self) -> bool {
        let n = self.n();
        self.p.len() == n * n
            && self.p0.is_finite()
            && self.p0 > 0.0
            && self.theta.iter().chain(&self.p).all(|v| v.is_finite())
            && (0..n).all(|i| self.p[i * n + i] > 0.0)
            && (0..n).all(|i| (0..i).all(|j| self.p[i * n + j] == self.p[j * n + i]))
    }
}

/// The inputs of one sample: `x` for the hidden layer, `ψ` for the link layer.
struct Features {
    x: [f64; N_IN],
    link: [f64; N_LINK],
}

fn features(cx: &CompInput) -> Option<Features> {
    let m = cx.raw_heading_rad;
    let current = cx.current_a.unwrap_or(0.0);
    if !([m, cx.roll_rad, cx.pitch_rad, current]
        .iter()
        .all(|v| v.is_finite())
        && cx.field_body_mgauss.iter().all(|v| v.is_finite()))
    {
        return None;
    }
    let (s, c) = m.sin_cos();
    let (s2, c2) = (2.0 * s * c, c * c - s * s);
    let roll = cx.roll_rad / TILT_SCALE_RAD;
    let pitch = cx.pitch_rad / TILT_SCALE_RAD;
    let (dmag, dinc) = field_departure(cx).unwrap_or((0.0, 0.0));
    let i = current / CURRENT_SCALE_A;
    Some(Features {
        x: [s, c, s2, c2, roll, pitch, dmag, dinc, i],
        link: [
            1.0,
            s,
            c,
            s2,
            c2,
            roll * s,
            roll * c,
            pitch * s,
            pitch * c,
            roll,
            pitch,
            dmag,
            dinc,
            i,
            i * s,
            i * c,
        ],
    })
}

/// The measured field against the WMM's: magnitude and inclination errors,
/// normalised; `None` without a usable Earth field.
fn field_departure(cx: &CompInput) -> Option<(f64, f64)> {
    let [n, e, d] = cx.earth_field_ned_mgauss?;
    let total = (n * n + e * e + d * d).sqrt();
    if !(total.is_finite() && total > 1.0) {
        return None;
    }
    let [xh, yh, zv] = heading::level_field(cx.field_body_mgauss, cx.roll_rad, cx.pitch_rad);
    let measured = (xh * xh + yh * yh + zv * zv).sqrt();
    let dmag = (measured / total - 1.0) / MAGNITUDE_SCALE;
    let dinc = (zv.atan2(xh.hypot(yh)) - d.atan2(n.hypot(e))) / INCLINATION_SCALE_RAD;
    // A saturated or absent field would make these huge: clamp so one bad
    // sample cannot throw the tanh layer far from where it was trained.
    (dmag.is_finite() && dinc.is_finite()).then_some((dmag.clamp(-5.0, 5.0), dinc.clamp(-5.0, 5.0)))
}

/// The residual network and its filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResidualNet {
    cfg: ResidualConfig,
    /// `groups[0]`: the output layer `[w (N_LINK), v (hidden)]`;
    /// `groups[1 + j]`: hidden neuron `j`'s `[aⱼ (N_IN), bias]`.
    groups: Vec<Group>,
    /// R̂, the innovation noise the weights do not explain, rad².
    noise_var: f64,
    /// Sample time of the last accepted update, for the random walk.
    last_t_s: Option<f64>,
    #[serde(rename = "consecutive_rejections")]
    gate: Gate,
    stats: ResidualStats,
}

/// `δ` and its Jacobian, one slice per group.
struct Forward {
    delta: f64,
    jac: Vec<Vec<f64>>,
}

impl ResidualNet {
    fn gate_rule(&self) -> GateRule {
        GateRule {
            after: self.cfg.gate_after,
            reopen_after: self.cfg.gate_reopen_after,
        }
    }

    pub fn new(cfg: &ResidualConfig) -> ResidualNet {
        let mut rng = SplitMix64::new(cfg.seed);
        let p_out = cfg.prior_sigma_deg.to_radians().powi(2);
        let p_hid = cfg.hidden_prior_sigma.powi(2);
        let mut groups = vec![Group::new(vec![0.0; N_LINK + cfg.hidden], p_out)];
        // Small random input weights: each neuron a different, nearly linear
        // function of the inputs until the data shapes it.
        let spread = 1.0 / (N_IN as f64).sqrt();
        for _ in 0..cfg.hidden {
            let a = (0..=N_IN).map(|_| spread * rng.normal()).collect();
            groups.push(Group::new(a, p_hid));
        }
        ResidualNet {
            groups,
            noise_var: cfg.r_deg.to_radians().powi(2),
            last_t_s: None,
            gate: Gate::default(),
            stats: ResidualStats::default(),
            cfg: cfg.clone(),
        }
    }

    pub fn stats(&self) -> ResidualStats {
        self.stats
    }

    /// The settings the model was built with.
    pub fn config(&self) -> &ResidualConfig {
        &self.cfg
    }

    /// A restored state that can be trained and predicted from: groups of
    /// the configured shape, each covariance symmetric with a positive
    /// diagonal, everything finite.
    pub fn is_valid(&self) -> bool {
        self.groups.len() == 1 + self.cfg.hidden
            && self.groups[0].n() == N_LINK + self.cfg.hidden
            && self.groups[1..].iter().all(|g| g.n() == N_IN + 1)
            && self.groups.iter().all(Group::is_valid)
            && self.noise_var.is_finite()
            && self.last_t_s.is_none_or(f64::is_finite)
    }

    fn r2(&self) -> f64 {
        self.cfg.r_deg.to_radians().powi(2)
    }

    fn r(&self) -> f64 {
        self.noise_var.max(self.r2())
    }

    fn forward(&self, f: &Features) -> Forward {
        let out = &self.groups[0].theta;
        let mut jac = Vec::with_capacity(self.groups.len());
        let mut j_out = Vec::with_capacity(out.len());
        j_out.extend_from_slice(&f.link);
        let mut delta: f64 = out.iter().zip(&f.link).map(|(w, p)| w * p).sum();
        let mut j_hidden = Vec::with_capacity(self.cfg.hidden);
        for (k, g) in self.groups[1..].iter().enumerate() {
            let a = &g.theta;
            let z = a[N_IN] + a.iter().zip(&f.x).map(|(w, x)| w * x).sum::<f64>();
            let h = z.tanh();
            let v = out[N_LINK + k];
            delta += v * h;
            j_out.push(h);
            let slope = v * (1.0 - h * h);
            let mut jg: Vec<f64> = f.x.iter().map(|x| slope * x).collect();
            jg.push(slope);
            j_hidden.push(jg);
        }
        jac.push(j_out);
        jac.extend(j_hidden);
        Forward { delta, jac }
    }

    /// `Σᵢ Hᵢ Pᵢ Hᵢᵀ`.
    fn weight_variance(&self, jac: &[Vec<f64>]) -> f64 {
        self.groups
            .iter()
            .zip(jac)
            .map(|(g, h)| g.quadratic(h))
            .sum()
    }

    /// The random walk over `dt_s` seconds, saturating at the prior.
    fn diffuse(&mut self, dt_s: f64) {
        let share = self.cfg.process_noise_per_s * dt_s;
        for g in &mut self.groups {
            let n = g.n();
            for i in 0..n {
                let d = &mut g.p[i * n + i];
                *d = (*d + share * g.p0).min(g.p0.max(*d));
            }
        }
    }

    /// One EKF step; `false` (and the weights unchanged) if it would not stay finite.
    fn update(&mut self, jac: &[Vec<f64>], nu: f64) -> bool {
        let gains: Vec<Vec<f64>> = self.groups.iter().zip(jac).map(|(g, h)| g.p_h(h)).collect();
        let hph: f64 = gains
            .iter()
            .zip(jac)
            .map(|(u, h)| u.iter().zip(h).map(|(a, b)| a * b).sum::<f64>())
            .sum();
        let s = hph + self.r();
        if !(s > 0.0
            && s.is_finite()
            && nu.is_finite()
            && gains.iter().flatten().all(|v| v.is_finite()))
        {
            return false;
        }
        for (g, u) in self.groups.iter_mut().zip(&gains) {
            let n = g.n();
            for i in 0..n {
                g.theta[i] += u[i] * nu / s;
                // One triangle, mirrored: P stays exactly symmetric.
                for j in i..n {
                    let v = g.p[i * n + j] - u[i] * u[j] / s;
                    g.p[i * n + j] = v;
                    g.p[j * n + i] = v;
                }
                let floor = P_FLOOR * g.p0;
                if g.p[i * n + i] < floor {
                    g.p[i * n + i] = floor;
                }
            }
        }
        true
    }
}

impl Compensator for ResidualNet {
    fn name(&self) -> &'static str {
        "residual"
    }

    fn predict(&self, x: &CompInput) -> Estimate {
        let m = x.raw_heading_rad;
        let Some(f) = features(x) else {
            return Estimate {
                heading_rad: if m.is_finite() {
                    angle::wrap_pi(m)
                } else {
                    f64::NAN
                },
                variance_rad2: if m.is_finite() {
                    std::f64::consts::PI.powi(2) / 3.0
                } else {
                    f64::INFINITY
                },
            };
        };
        let fw = self.forward(&f);
        let var = self.weight_variance(&fw.jac) + self.r();
        Estimate {
            heading_rad: angle::wrap_pi(m + fw.delta),
            variance_rad2: var.max(self.cfg.sigma_floor_deg.to_radians().powi(2)),
        }
    }

    /// The weights' share `H P Hᵀ` and the measured noise `R`; a uniform
    /// error where the features cannot be formed.
    fn predicted_uncertainty(&self, x: &CompInput) -> Uncertainty {
        let Some(f) = features(x) else {
            return Uncertainty {
                parameter_rad2: std::f64::consts::PI.powi(2) / 3.0,
                noise_rad2: 0.0,
            };
        };
        let fw = self.forward(&f);
        Uncertainty {
            parameter_rad2: self.weight_variance(&fw.jac),
            noise_rad2: self.r().max(self.cfg.sigma_floor_deg.to_radians().powi(2)),
        }
    }

    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
        let skipped = |innovation_rad| TrainOutcome {
            innovation_rad,
            accepted: false,
        };
        let Some(f) = features(x).filter(|_| reference_rad.is_finite() && x.t_s.is_finite()) else {
            self.stats.non_finite += 1;
            return skipped(f64::NAN);
        };
        let fw = self.forward(&f);
        let nu = angle::diff(reference_rad, x.raw_heading_rad + fw.delta);
        if field_departure(x).is_none() {
            self.stats.no_earth_field += 1;
            return skipped(nu);
        }
        self.stats.new_samples += 1;
        let hph = self.weight_variance(&fw.jac);
        let s = hph + self.r();
        let check = self.gate.check(self.gate_rule(), self.stats.accepted);
        if check.tested && !(nu * nu <= self.cfg.gate_sigma.powi(2) * s) {
            self.stats.rejected_gate += 1;
            self.gate.refused();
            return skipped(nu);
        }
        // The random walk since the last update, then the measurement.
        let dt = self.last_t_s.map_or(0.0, |t| (x.t_s - t).clamp(0.0, 1.0));
        self.diffuse(dt);
        if !self.update(&fw.jac, nu) {
            self.stats.numeric_skipped += 1;
            return skipped(nu);
        }
        self.stats.accepted += 1;
        self.last_t_s = Some(x.t_s);
        let len = self
            .stats
            .accepted
            .clamp(1, u64::from(self.cfg.innovation_window.max(1))) as f64;
        let v = if check.reopening {
            self.stats.gate_reopened += 1;
            self.noise_var.max(nu * nu)
        } else {
            self.noise_var
        };
        self.noise_var = v + (nu * nu - hph - v) / len;
        self.gate.learned();
        TrainOutcome {
            innovation_rad: nu,
            accepted: true,
        }
    }

    fn save(&self) -> ModelState {
        ModelState::Residual(self.clone())
    }

    fn frozen(&self) -> Box<dyn Compensator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::compensator::deviation::{DeviationConfig, DeviationCurve};

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    const NED: [f64; 3] = [240.0, 50.0, -520.0];
    const HARD: [f64; 3] = [60.0, -45.0, 70.0];

    /// A tilting vehicle with hard iron (its vertical part makes the error
    /// depend on tilt) and a current-proportional field.
    fn sample(roll: f64, pitch: f64, yaw: f64, current: f64, rng: &mut SplitMix64) -> CompInput {
        let b = heading::ned_to_body(NED, roll, pitch, yaw);
        let m: [f64; 3] = std::array::from_fn(|r| {
            b[r] + HARD[r] + [1.5, -2.0, 0.5][r] * current + 0.5 * rng.normal()
        });
        let decl = NED[1].atan2(NED[0]);
        CompInput {
            t_s: 0.0,
            raw_heading_rad: angle::wrap_pi(heading::magnetic_heading(m, roll, pitch) + decl),
            roll_rad: roll,
            pitch_rad: pitch,
            field_body_mgauss: m,
            current_a: Some(current),
            declination_rad: decl,
            earth_field_ned_mgauss: Some(NED),
        }
    }

    fn motion(k: usize) -> (f64, f64, f64, f64) {
        let t = k as f64 * 0.05;
        (
            deg(20.0) * (0.37 * t).sin(),
            deg(15.0) * (0.23 * t).cos(),
            angle::wrap_pi(0.13 * t),
            8.0 + 6.0 * (0.05 * t).sin(),
        )
    }

    fn trained(n: usize, seed: u64) -> (ResidualNet, SplitMix64) {
        let mut net = ResidualNet::new(&ResidualConfig::default());
        let mut rng = SplitMix64::new(seed);
        for k in 0..n {
            let (roll, pitch, yaw, i) = motion(k);
            let mut x = sample(roll, pitch, yaw, i, &mut rng);
            x.t_s = k as f64 * 0.05;
            net.train(&x, yaw);
        }
        (net, rng)
    }

    #[test]
    fn untrained_is_the_raw_heading() {
        let net = ResidualNet::new(&ResidualConfig::default());
        let mut rng = SplitMix64::new(1);
        for k in 0..50 {
            let (roll, pitch, yaw, i) = motion(k * 97);
            let x = sample(roll, pitch, yaw, i, &mut rng);
            let e = net.predict(&x);
            assert_eq!(e.heading_rad, x.raw_heading_rad);
            assert!(e.variance_rad2 > deg(5.0).powi(2), "{}", e.variance_rad2);
        }
    }

    #[test]
    fn learns_a_tilt_and_current_dependent_error_a_deviation_curve_cannot() {
        let (net, mut rng) = trained(30_000, 2);
        let mut curve = DeviationCurve::new(&DeviationConfig::default());
        let mut rng2 = SplitMix64::new(2);
        for k in 0..30_000 {
            let (roll, pitch, yaw, i) = motion(k);
            curve.train(&sample(roll, pitch, yaw, i, &mut rng2), yaw);
        }
        let (mut raw, mut res, mut dev, n) = (0.0, 0.0, 0.0, 3000);
        for k in 0..n {
            let (roll, pitch, yaw, i) = motion(k * 11 + 5);
            let x = sample(roll, pitch, yaw, i, &mut rng);
            raw += angle::diff(x.raw_heading_rad, yaw).powi(2) / n as f64;
            res += angle::diff(net.predict(&x).heading_rad, yaw).powi(2) / n as f64;
            dev += angle::diff(curve.predict(&x).heading_rad, yaw).powi(2) / n as f64;
        }
        let [raw, res, dev] = [raw, res, dev].map(|v| v.sqrt().to_degrees());
        assert!(
            res < 0.8 && res < 0.2 * dev,
            "raw {raw}° residual {res}° deviation5 {dev}°"
        );
        assert_eq!(net.stats().accepted, 30_000);
    }

    #[test]
    fn the_seam_is_one_point_of_the_input() {
        let mut net = ResidualNet::new(&ResidualConfig::default());
        let mut rng = SplitMix64::new(3);
        // A constant 4° error plus 3° cos m: the reference wraps past ±180°.
        let err = |m: f64| deg(4.0) + deg(3.0) * m.cos();
        for k in 0..5000 {
            let m = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            let mut x = sample(0.0, 0.0, 0.0, 0.0, &mut rng);
            x.raw_heading_rad = m;
            x.t_s = k as f64 * 0.1;
            assert!(net.train(&x, angle::wrap_pi(m + err(m))).accepted);
        }
        let mut x = sample(0.0, 0.0, 0.0, 0.0, &mut rng);
        let mut at = |m_deg: f64| {
            x.raw_heading_rad = angle::wrap_pi(deg(m_deg));
            net.predict(&x).heading_rad
        };
        let (below, above) = (at(179.99), at(-179.99));
        assert!(
            angle::diff(above, below).abs() < deg(0.05),
            "{below} {above}"
        );
        for m_deg in [-179.99, -120.0, 0.0, 90.0, 179.99, 180.0] {
            let got = at(m_deg);
            let want = angle::wrap_pi(deg(m_deg) + err(deg(m_deg)));
            assert!(
                angle::diff(got, want).abs() < deg(0.2),
                "{m_deg}: {got} vs {want}"
            );
            assert!(got > -std::f64::consts::PI && got <= std::f64::consts::PI);
        }
    }

    #[test]
    fn outliers_are_gated_counted_and_the_gate_reopens() {
        let (mut net, mut rng) = trained(3000, 4);
        let before = net.clone();
        let (roll, pitch, yaw, i) = motion(17);
        let x = sample(roll, pitch, yaw, i, &mut rng);
        assert!(!net.train(&x, yaw + deg(40.0)).accepted);
        assert_eq!(net.groups, before.groups);
        assert!(!net.train(&x, f64::NAN).accepted);
        let mut bad = x;
        bad.current_a = Some(f64::INFINITY);
        assert!(!net.train(&bad, yaw).accepted);
        let mut far = x;
        far.earth_field_ned_mgauss = None;
        assert!(!net.train(&far, yaw).accepted);
        assert!(net.predict(&far).heading_rad.is_finite());
        let s = net.stats();
        assert_eq!((s.rejected_gate, s.non_finite, s.no_earth_field), (1, 2, 1));
        assert_eq!(net.groups, before.groups);
        // A lasting change (the magnetometer turned by 40°): after
        // gate_reopen_after rejections in a row, the model relearns.
        let reopen = net.config().gate_reopen_after as usize;
        let mut accepted = 0;
        for k in 0..reopen + 200 {
            let (roll, pitch, yaw, i) = motion(3000 + k);
            let mut x = sample(roll, pitch, yaw, i, &mut rng);
            x.t_s = (3000 + k) as f64 * 0.05;
            accepted += usize::from(net.train(&x, angle::wrap_pi(yaw + deg(40.0))).accepted);
        }
        assert!(
            net.stats().gate_reopened >= 1 && accepted > 100,
            "{:?}",
            net.stats()
        );
    }

    #[test]
    fn every_covariance_stays_symmetric_positive_definite() {
        let (net, _) = trained(20_000, 5);
        for g in &net.groups {
            let n = g.n();
            let p = nalgebra::DMatrix::from_row_slice(n, n, &g.p);
            assert_eq!(p, p.transpose());
            assert!(p.clone().cholesky().is_some(), "{p}");
            for i in 0..n {
                assert!(p[(i, i)] >= P_FLOOR * g.p0 && p[(i, i)] <= g.p0);
            }
        }
        assert!(net.is_valid());
    }

    #[test]
    fn the_reported_variance_follows_the_error() {
        let (net, mut rng) = trained(20_000, 6);
        let (mut within, n) = (0, 2000);
        for k in 0..n {
            let (roll, pitch, yaw, i) = motion(k * 7 + 3);
            let e = net.predict(&sample(roll, pitch, yaw, i, &mut rng));
            if angle::diff(e.heading_rad, yaw).powi(2) <= e.variance_rad2 {
                within += 1;
            }
        }
        let share = within as f64 / n as f64;
        assert!((0.55..0.9).contains(&share), "{share}");
    }

    #[test]
    fn config_errors_name_the_key() {
        assert!(ResidualConfig::default().validate().is_ok());
        let bad = ResidualConfig {
            hidden: 99,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "compensator.residual.hidden = 99: must be between 0 and 32"
        );
    }
}
