//! Online 3-D field calibration: hard iron, full soft iron and a current
//! coefficient per axis, fitted against the Earth's field rotated into body
//! axes by the reference attitude.
//!
//! # Model
//! The magnetometer reads `m = S·B + h + c·I + noise`, with `B` the Earth's
//! field in body axes, `S` soft iron (with the mounting misalignment folded
//! in), `h` hard iron, `c` mG per ampere of battery current `I` (0 when not
//! reported). The inverse map is linear in 15 parameters:
//!
//! ```text
//! B ≈ A·m − b − k·I          A = S⁻¹, b = A·h, k = A·c
//! yᵣ = θᵣ · φ                φ = [m / F, 1, I / I₀],  yᵣ = Bᵣ / F   (r = x, y, z)
//! θᵣ = [Aᵣ₀, Aᵣ₁, Aᵣ₂, −bᵣ / F, −kᵣ I₀ / F]
//! ```
//!
//! `F` = 500 mG and `I₀` = 10 A only scale the numbers near 1. While GPS is
//! healthy the target is `B = R_bn(roll, pitch, yaw_ref)ᵀ · B_ned` with the
//! WMM field (its magnitude and inclination included: the vertical component
//! is learned like the others), so unlike an ellipsoid fit the rotation of
//! `S` is observed too: a mounting yaw error, or a declination error, is part
//! of the fit. The three rows share the regressor `φ` and so one 5 × 5
//! information matrix ([`super::wls`]; forgetting `λ` so the fit follows slow
//! change).
//!
//! # Identifiability
//! A level vehicle never varies `m_z`: the vertical row, and the `m_z`
//! columns of the others, are then confounded with the offsets. The prior
//! (`A = I`, `b = k = 0`, with `prior_*` standard deviations) is refreshed
//! with the weight the data forgets, so those directions stay at it instead
//! of winding up, and the heading, which a level vehicle's field does not
//! need them for, is unharmed; they are learned as soon as the vehicle tilts.
//!
//! # Heading and its variance
//! `heading = magnetic_heading(B̂, roll, pitch) + declination`, `B̂ = Θ·φ`.
//! Parameter covariance of row `r` is `σᵣ² Λ⁻¹`, `σᵣ²` the running mean of
//! the pre-update residuals `eᵣ² / (1 + φᵀΛ⁻¹φ)` floored at `field_sigma`²;
//! the heading's share, analytic: `g = ∂ψ/∂B̂ = (y_h ∂x_h − x_h ∂y_h) / H²`
//! (the levelled components), `var_param = φᵀΛ⁻¹φ · Σᵣ gᵣ² σᵣ²`. To it is
//! added `R̂ψ`, the running mean of `ν² − var_param` over the pre-update
//! heading innovations `ν` of new samples (what the field model lacks:
//! reference noise, unmodelled interference), floored at `sigma_floor_deg`².
//!
//! # Gating
//! A sample whose field residual has `Σᵣ eᵣ² / (σᵣ² (1 + φᵀΛ⁻¹φ)) >
//! gate_chi2` (χ², 3 degrees of freedom) is rejected and counted, once
//! `gate_after` samples are accepted; after `gate_reopen_after` rejections
//! in a row the next sample is accepted anyway and `σᵣ²` raised to it.

use serde::{Deserialize, Serialize};

use crate::estimator::compensator::gate::{Gate, GateRule};

use super::wls::{Wls, N};
use super::{CompInput, Compensator, Estimate, ModelState, TrainOutcome, Uncertainty};
use crate::estimator::angle;
use crate::estimator::config_check::{ConfigError, Section};
use crate::estimator::heading;

const KEY: &str = "compensator.field";

/// Field scale `F`, mG.
const FIELD_SCALE_MG: f64 = 500.0;
/// Current scale `I₀`, A.
const CURRENT_SCALE_A: f64 = 10.0;

/// `[compensator.field]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FieldConfig {
    /// Per-sample forgetting factor λ (1: none; memory ≈ 1 / (1 − λ) samples).
    pub forgetting: f64,
    /// Memory of the fit in seconds of sample time: the information is
    /// forgotten by `e^(−Δt / memory_s)` between samples, so the memory is
    /// the same at any magnetometer rate (0: none; on top of `forgetting`).
    pub memory_s: f64,
    /// Floor of the per-axis residual σ (sensor noise, WMM error), mG.
    pub field_sigma_mgauss: f64,
    /// Prior σ of each soft-iron entry of `A` about the identity.
    pub prior_soft_sigma: f64,
    /// Prior σ of each hard-iron component, mG.
    pub prior_hard_sigma_mgauss: f64,
    /// Prior σ of each current coefficient, mG per A.
    pub prior_current_sigma_mgauss_per_a: f64,
    /// Gate on the field residual's χ² (3 degrees of freedom).
    pub gate_chi2: f64,
    /// Accepted samples before the gate is applied.
    pub gate_after: u64,
    /// Consecutive rejections after which the next sample is accepted anyway.
    pub gate_reopen_after: u32,
    /// Length, in new samples, of the running means of the residual variances.
    pub innovation_window: u32,
    /// Floor of the reported standard deviation, degrees.
    pub sigma_floor_deg: f64,
}

impl Default for FieldConfig {
    fn default() -> Self {
        FieldConfig {
            forgetting: 1.0,
            memory_s: 100.0,
            field_sigma_mgauss: 3.0,
            prior_soft_sigma: 0.2,
            prior_hard_sigma_mgauss: 500.0,
            prior_current_sigma_mgauss_per_a: 10.0,
            gate_chi2: 30.0,
            gate_after: 200,
            gate_reopen_after: 50,
            innovation_window: 500,
            sigma_floor_deg: 0.2,
        }
    }
}

const SECTION: Section = Section(KEY);

impl FieldConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// The first bad value, with its full key and what would be accepted.
    pub fn validate(&self) -> Result<(), ConfigError> {
        SECTION.check_range("forgetting", self.forgetting, 0.9, 1.0)?;
        if self.memory_s != 0.0 {
            SECTION.check_range("memory_s", self.memory_s, 10.0, 1e7)?;
        }
        SECTION.check_range("field_sigma_mgauss", self.field_sigma_mgauss, 0.01, 1000.0)?;
        SECTION.check_range("prior_soft_sigma", self.prior_soft_sigma, 1e-4, 10.0)?;
        SECTION.check_range(
            "prior_hard_sigma_mgauss",
            self.prior_hard_sigma_mgauss,
            0.1,
            1e5,
        )?;
        SECTION.check_range(
            "prior_current_sigma_mgauss_per_a",
            self.prior_current_sigma_mgauss_per_a,
            1e-3,
            1e4,
        )?;
        SECTION.check_range("gate_chi2", self.gate_chi2, 1.0, 1e9)?;
        SECTION.check_range("gate_reopen_after", self.gate_reopen_after, 1, u32::MAX)?;
        SECTION.check_range("innovation_window", self.innovation_window, 1, 1_000_000)?;
        SECTION.check_range("sigma_floor_deg", self.sigma_floor_deg, 1e-4, 90.0)?;
        Ok(())
    }
}

/// Counters: nothing refused is hidden.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldStats {
    pub new_samples: u64,
    pub accepted: u64,
    pub rejected_gate: u64,
    pub gate_reopened: u64,
    /// A field, attitude, current, declination or reference NaN or infinite: skipped.
    pub non_finite: u64,
    /// No Earth field to compare with (no position yet): skipped.
    pub no_earth_field: u64,
    /// Updates the least squares refused (would not stay finite).
    pub numeric_skipped: u64,
}

/// What the calibration has learned, in the simulator's terms:
/// `m = S·B + h + c·I`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// `S`, row-major.
    pub soft_iron: [[f64; 3]; 3],
    pub hard_iron_mgauss: [f64; 3],
    pub current_mgauss_per_a: [f64; 3],
}

/// The online field calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldModel {
    cfg: FieldConfig,
    fit: Wls,
    /// σᵣ², per-axis noise of the normalised field residual.
    noise_var: [f64; 3],
    /// R̂ψ, the heading innovation variance the parameters do not explain, rad².
    heading_var: f64,
    #[serde(rename = "consecutive_rejections")]
    gate: Gate,
    stats: FieldStats,
    /// Sample time of the last update, for the forgetting over time.
    #[serde(default)]
    last_update_t_s: Option<f64>,
}

/// `S`, `h`, `c` of the inverse map `A`, `b`, `k`; `None` while `A` is singular.
fn calibration_of(
    a: nalgebra::Matrix3<f64>,
    b: nalgebra::Vector3<f64>,
    k: nalgebra::Vector3<f64>,
) -> Option<Calibration> {
    let s = a.try_inverse()?;
    let (h, c) = (s * b, s * k);
    Some(Calibration {
        soft_iron: std::array::from_fn(|r| std::array::from_fn(|col| s[(r, col)])),
        hard_iron_mgauss: [h[0], h[1], h[2]],
        current_mgauss_per_a: [c[0], c[1], c[2]],
    })
}

/// `φ = [m / F, 1, I / I₀]`.
fn regressors(field_mgauss: &[f64; 3], current_a: f64) -> [f64; N] {
    [
        field_mgauss[0] / FIELD_SCALE_MG,
        field_mgauss[1] / FIELD_SCALE_MG,
        field_mgauss[2] / FIELD_SCALE_MG,
        1.0,
        current_a / CURRENT_SCALE_A,
    ]
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl FieldModel {
    fn gate_rule(&self) -> GateRule {
        GateRule {
            after: self.cfg.gate_after,
            reopen_after: self.cfg.gate_reopen_after,
        }
    }

    pub fn new(cfg: &FieldConfig) -> FieldModel {
        let s2 = (cfg.field_sigma_mgauss / FIELD_SCALE_MG).powi(2);
        let pa = cfg.prior_soft_sigma.powi(2);
        let pb = (cfg.prior_hard_sigma_mgauss / FIELD_SCALE_MG).powi(2);
        let pk = (cfg.prior_current_sigma_mgauss_per_a * CURRENT_SCALE_A / FIELD_SCALE_MG).powi(2);
        let prior = [
            [1.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0],
        ];
        FieldModel {
            fit: Wls::new(
                &prior,
                [s2 / pa, s2 / pa, s2 / pa, s2 / pb, s2 / pk],
                cfg.forgetting,
            ),
            noise_var: [s2; 3],
            heading_var: cfg.sigma_floor_deg.to_radians().powi(2),
            gate: Gate::default(),
            stats: FieldStats::default(),
            last_update_t_s: None,
            cfg: cfg.clone(),
        }
    }

    pub fn stats(&self) -> FieldStats {
        self.stats
    }

    /// The settings the model was built with.
    pub fn config(&self) -> &FieldConfig {
        &self.cfg
    }

    /// A restored state that can be trained and predicted from: a fit of
    /// the right shape and finite variances (`heading_var` is floored at 0
    /// now, but a state saved before may hold a negative one; `predict`
    /// floors it).
    pub fn is_valid(&self) -> bool {
        self.fit.is_valid(3)
            && self.noise_var.iter().all(|v| v.is_finite() && *v >= 0.0)
            && self.heading_var.is_finite()
    }

    /// `S`, `h`, `c` from the fitted inverse map; `None` while `A` is singular.
    pub fn learned(&self) -> Option<Calibration> {
        let (a, b, k) = self.inverse_map();
        calibration_of(a, b, k)
    }

    /// The fitted inverse map `B = A·m − b − k·I`: `A`, `b` (mG), `k` (mG/A).
    fn inverse_map(
        &self,
    ) -> (
        nalgebra::Matrix3<f64>,
        nalgebra::Vector3<f64>,
        nalgebra::Vector3<f64>,
    ) {
        let t = self.fit.theta();
        (
            nalgebra::Matrix3::from_fn(|r, c| t[r][c]),
            nalgebra::Vector3::from_fn(|r, _| -t[r][3] * FIELD_SCALE_MG),
            nalgebra::Vector3::from_fn(|r, _| -t[r][4] * FIELD_SCALE_MG / CURRENT_SCALE_A),
        )
    }

    /// σ of each parameter of each row `[A_r0, A_r1, A_r2, b_r (mG), k_r (mG/A)]`.
    pub fn parameter_sigmas(&self) -> [[f64; N]; 3] {
        let p = self.fit.covariance();
        let unit = [
            1.0,
            1.0,
            1.0,
            FIELD_SCALE_MG,
            FIELD_SCALE_MG / CURRENT_SCALE_A,
        ];
        std::array::from_fn(|r| {
            std::array::from_fn(|i| (self.sigma2(r) * p[i][i]).max(0.0).sqrt() * unit[i])
        })
    }

    /// The current's coefficient is known: its σ is below half the prior's
    /// on every axis (the current has varied while the model learned).
    pub fn current_learned(&self) -> bool {
        let half = 0.5 * self.cfg.prior_current_sigma_mgauss_per_a;
        self.parameter_sigmas().iter().all(|row| row[4] < half)
    }

    /// The vertical (the `m_z` column and the `z` row) is known: its σ is a
    /// twentieth of the prior's. A vehicle that never tilts leaves it at
    /// the prior, confounded with the offsets.
    pub fn vertical_observed(&self) -> bool {
        let limit = self.cfg.prior_soft_sigma / 20.0;
        self.parameter_sigmas().iter().all(|row| row[2] < limit)
    }

    /// The mean field the model was fitted on, mG (weighted as the fit
    /// forgets); `None` before any sample.
    pub fn mean_field_mgauss(&self) -> Option<[f64; 3]> {
        let info = self.fit.information();
        let n = info[3][3];
        (n > 1.0 && n.is_finite()).then(|| std::array::from_fn(|i| info[i][3] / n * FIELD_SCALE_MG))
    }

    /// [`FieldModel::learned`], with what the data has not shown left as it
    /// was: where the vertical is unobserved (see
    /// [`FieldModel::vertical_observed`]) the `z` row is the identity and the
    /// `m_z` column's share, at the mean `m_z` seen, moves into the
    /// horizontal offsets, so the level heading is unchanged; the current
    /// term only where [`FieldModel::current_learned`]. The flag says whether
    /// the vertical was kept.
    pub fn learned_where_observed(&self) -> Option<(Calibration, bool)> {
        let (mut a, mut b, mut k) = self.inverse_map();
        let vertical = self.vertical_observed();
        if !vertical {
            let mz = self.mean_field_mgauss()?[2];
            for r in 0..2 {
                b[r] -= a[(r, 2)] * mz;
                a[(r, 2)] = 0.0;
            }
            a[(2, 0)] = 0.0;
            a[(2, 1)] = 0.0;
            a[(2, 2)] = 1.0;
            b[2] = 0.0;
            k[2] = 0.0;
        }
        if !self.current_learned() {
            k = nalgebra::Vector3::zeros();
        }
        Some((calibration_of(a, b, k)?, vertical))
    }

    /// The parameter covariance shared by the rows, over their noise (Λ⁻¹).
    pub fn covariance(&self) -> [[f64; N]; N] {
        self.fit.covariance()
    }

    fn floor2(&self) -> f64 {
        self.cfg.sigma_floor_deg.to_radians().powi(2)
    }

    fn sigma2(&self, r: usize) -> f64 {
        let s2 = (self.cfg.field_sigma_mgauss / FIELD_SCALE_MG).powi(2);
        self.noise_var[r].max(s2)
    }

    /// The heading of the corrected field and its parameter variance, or
    /// `None` when the corrected field has no horizontal part to speak of.
    fn corrected_heading(&self, x: &CompInput, phi: &[f64; N]) -> Option<(f64, f64)> {
        let (psi, spread) = self.heading_and_spread(x, phi)?;
        Some((psi, spread * self.fit.leverage(phi)))
    }

    /// The heading's parameter variance at `x` as readiness needs it, rad²:
    /// `Σᵣ gᵣ² σᵣ² · φᵀ(Λ − D)⁻¹φ`, with `D` the information the
    /// magnetometer's own noise put into the field columns (`n σ²` each, `n`
    /// the samples the fit holds, `σ²` the per-axis residual variance). A
    /// vehicle that only ever faced one way has varied its field in the
    /// other directions by noise alone, which least squares takes for
    /// information; taken out, the heading it has not turned to is as
    /// uncertain as the prior leaves it. `None` where the corrected field
    /// has no horizontal part, or the input is not finite.
    pub fn parameter_variance_rad2(&self, x: &CompInput) -> Option<f64> {
        if !(Self::inputs_finite(x) && x.raw_heading_rad.is_finite()) {
            return None;
        }
        let phi = regressors(&x.field_body_mgauss, x.current_a.unwrap_or(0.0));
        let (_, spread) = self.heading_and_spread(x, &phi)?;
        let held = self.fit.information()[3][3];
        let noise = (0..3).map(|r| self.sigma2(r)).sum::<f64>() / 3.0;
        let d = held * noise;
        let var = spread * self.fit.leverage_without(&phi, &[d, d, d, 0.0, 0.0]);
        var.is_finite().then_some(var)
    }

    /// The heading of the corrected field and `Σᵣ gᵣ² σᵣ²`, what a unit of
    /// leverage makes of its variance.
    fn heading_and_spread(&self, x: &CompInput, phi: &[f64; N]) -> Option<(f64, f64)> {
        let b: [f64; 3] = std::array::from_fn(|r| self.fit.output(r, phi));
        let [xh, yh, _] = heading::level_field(b, x.roll_rad, x.pitch_rad);
        let h2 = xh * xh + yh * yh;
        // Below 1 % of the field scale horizontally, heading means nothing.
        if !(h2 > 1e-4 && h2.is_finite()) {
            return None;
        }
        let psi = angle::wrap_pi((-yh).atan2(xh) + x.declination_rad);
        let (sr, cr) = x.roll_rad.sin_cos();
        let (sp, cp) = x.pitch_rad.sin_cos();
        let dxh = [cp, sr * sp, cr * sp];
        let dyh = [0.0, cr, -sr];
        let spread: f64 = (0..3)
            .map(|r| {
                let g = (yh * dxh[r] - xh * dyh[r]) / h2;
                g * g * self.sigma2(r)
            })
            .sum();
        psi.is_finite().then_some((psi, spread))
    }

    fn inputs_finite(x: &CompInput) -> bool {
        finite(&x.field_body_mgauss)
            && finite(&[x.roll_rad, x.pitch_rad, x.declination_rad])
            && x.current_a.is_none_or(f64::is_finite)
    }
}

impl Compensator for FieldModel {
    fn name(&self) -> &'static str {
        "field"
    }

    /// The heading of the corrected field; the raw heading with a variance
    /// of a uniform error where that cannot be formed.
    fn predict(&self, x: &CompInput) -> Estimate {
        let m = x.raw_heading_rad;
        if !m.is_finite() {
            return Estimate {
                heading_rad: f64::NAN,
                variance_rad2: f64::INFINITY,
            };
        }
        let fallback = Estimate {
            heading_rad: angle::wrap_pi(m),
            variance_rad2: std::f64::consts::PI.powi(2) / 3.0,
        };
        if !Self::inputs_finite(x) {
            return fallback;
        }
        let phi = regressors(&x.field_body_mgauss, x.current_a.unwrap_or(0.0));
        match self.corrected_heading(x, &phi) {
            Some((psi, var)) => Estimate {
                heading_rad: psi,
                variance_rad2: var + self.heading_var.max(self.floor2()),
            },
            None => fallback,
        }
    }

    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
        let skipped = |innovation_rad| TrainOutcome {
            innovation_rad,
            accepted: false,
        };
        if !(Self::inputs_finite(x) && reference_rad.is_finite() && x.raw_heading_rad.is_finite()) {
            self.stats.non_finite += 1;
            return skipped(f64::NAN);
        }
        let phi = regressors(&x.field_body_mgauss, x.current_a.unwrap_or(0.0));
        let said = self.corrected_heading(x, &phi);
        let nu = angle::diff(
            reference_rad,
            said.map_or(x.raw_heading_rad, |(psi, _)| psi),
        );
        let Some(ned) = x.earth_field_ned_mgauss.filter(|v| finite(v)) else {
            self.stats.no_earth_field += 1;
            return skipped(nu);
        };
        self.stats.new_samples += 1;
        let body = heading::ned_to_body(ned, x.roll_rad, x.pitch_rad, reference_rad);
        let y = body.map(|v| v / FIELD_SCALE_MG);
        let lev = self.fit.leverage(&phi);
        let e: [f64; 3] = std::array::from_fn(|r| y[r] - self.fit.output(r, &phi));
        let chi2: f64 = (0..3)
            .map(|r| e[r] * e[r] / (self.sigma2(r) * (1.0 + lev)))
            .sum();
        let check = self.gate.check(self.gate_rule(), self.stats.accepted);
        let reopening = check.reopening;
        if check.tested && (chi2.is_nan() || chi2 > self.cfg.gate_chi2) {
            self.stats.rejected_gate += 1;
            self.gate.refused();
            return skipped(nu);
        }
        // Forgetting over the time since the last update. A gap counts as a
        // second at most (the fit is not worn away while nothing trains it,
        // say through an outage), time going back as none.
        let extra = match (self.last_update_t_s, self.cfg.memory_s > 0.0) {
            (Some(t0), true) => (-(x.t_s - t0).clamp(0.0, 1.0) / self.cfg.memory_s).exp(),
            _ => 1.0,
        };
        if !self.fit.update_forgetting(&phi, &y, extra) {
            self.stats.numeric_skipped += 1;
            return skipped(nu);
        }
        self.stats.accepted += 1;
        if x.t_s.is_finite() {
            self.last_update_t_s = Some(x.t_s);
        }
        let len = self
            .stats
            .accepted
            .clamp(1, u64::from(self.cfg.innovation_window.max(1))) as f64;
        for (r, er) in e.iter().enumerate() {
            let v = if reopening {
                self.noise_var[r].max(er * er)
            } else {
                self.noise_var[r]
            };
            self.noise_var[r] = v + (er * er / (1.0 + lev) - v) / len;
        }
        if let Some((_, var_param)) = said {
            // Floored at 0: early samples, whose parameter variance is far
            // above their innovation, would otherwise wind the mean below
            // zero and hold the reported variance at its floor for minutes.
            let h = (self.heading_var + (nu * nu - var_param - self.heading_var) / len).max(0.0);
            self.heading_var = if reopening { h.max(nu * nu) } else { h };
        }
        if reopening {
            self.stats.gate_reopened += 1;
        }
        self.gate.learned();
        TrainOutcome {
            innovation_rad: nu,
            accepted: true,
        }
    }

    /// The parameter share with the magnetometer's noise taken out of the
    /// information (see [`FieldModel::parameter_variance_rad2`]; a uniform
    /// error where no heading can be formed), and the heading noise
    /// training measured.
    fn predicted_uncertainty(&self, x: &CompInput) -> Uncertainty {
        Uncertainty {
            parameter_rad2: self
                .parameter_variance_rad2(x)
                .unwrap_or(std::f64::consts::PI.powi(2) / 3.0),
            noise_rad2: self.heading_var.max(self.floor2()),
        }
    }

    fn calibration(&self) -> Option<Calibration> {
        self.learned()
    }

    fn save(&self) -> ModelState {
        ModelState::Field(self.clone())
    }

    fn frozen(&self) -> Box<dyn Compensator> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::rng::SplitMix64;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    /// Canberra-like field, mG.
    const NED: [f64; 3] = [240.0, 50.0, -520.0];
    const HARD: [f64; 3] = [80.0, -60.0, 40.0];
    const SOFT: [[f64; 3]; 3] = [[1.06, 0.04, 0.02], [0.04, 0.95, -0.03], [0.02, -0.03, 1.01]];
    const CURRENT: [f64; 3] = [1.5, -0.8, 2.0];

    struct Vehicle {
        /// Sample time, s.
        t: f64,
        roll: f64,
        pitch: f64,
        yaw: f64,
        current: f64,
    }

    fn sample(v: &Vehicle, noise_mg: f64, rng: &mut SplitMix64) -> CompInput {
        let b = heading::ned_to_body(NED, v.roll, v.pitch, v.yaw);
        let m: [f64; 3] = std::array::from_fn(|r| {
            (0..3).map(|c| SOFT[r][c] * b[c]).sum::<f64>()
                + HARD[r]
                + CURRENT[r] * v.current
                + noise_mg * rng.normal()
        });
        let decl = NED[1].atan2(NED[0]);
        CompInput {
            t_s: v.t,
            raw_heading_rad: angle::wrap_pi(heading::magnetic_heading(m, v.roll, v.pitch) + decl),
            roll_rad: v.roll,
            pitch_rad: v.pitch,
            field_body_mgauss: m,
            current_a: Some(v.current),
            declination_rad: decl,
            earth_field_ned_mgauss: Some(NED),
        }
    }

    fn tumbling(k: usize, rng: &mut SplitMix64) -> Vehicle {
        let t = k as f64 * 0.02;
        Vehicle {
            t,
            roll: deg(25.0) * (0.7 * t).sin(),
            pitch: deg(20.0) * (0.43 * t).cos(),
            yaw: angle::wrap_pi(0.3 * t),
            current: 10.0 + 8.0 * (0.11 * t).sin() + rng.normal(),
        }
    }

    #[test]
    fn recovers_hard_soft_iron_and_current_with_attitude_variety() {
        let mut f = FieldModel::new(&FieldConfig::default());
        let mut rng = SplitMix64::new(1);
        for k in 0..20_000 {
            let v = tumbling(k, &mut rng);
            f.train(&sample(&v, 1.0, &mut rng), v.yaw);
        }
        let c = f.learned().unwrap();
        for r in 0..3 {
            assert!((c.hard_iron_mgauss[r] - HARD[r]).abs() < 1.0, "{c:?}");
            assert!(
                (c.current_mgauss_per_a[r] - CURRENT[r]).abs() < 0.1,
                "{c:?}"
            );
            for col in 0..3 {
                assert!((c.soft_iron[r][col] - SOFT[r][col]).abs() < 0.005, "{c:?}");
            }
        }
        let mut rms = 0.0;
        for k in 0..2000 {
            let v = tumbling(k * 7 + 3, &mut rng);
            let e = angle::diff(f.predict(&sample(&v, 1.0, &mut rng)).heading_rad, v.yaw);
            rms += e * e / 2000.0;
        }
        assert!(rms.sqrt().to_degrees() < 0.3, "{}", rms.sqrt().to_degrees());
        assert_eq!(f.stats().accepted, 20_000);
    }

    #[test]
    fn a_level_vehicle_gets_its_heading_right_and_the_vertical_stays_at_the_prior() {
        let mut f = FieldModel::new(&FieldConfig::default());
        let mut rng = SplitMix64::new(2);
        for k in 0..6000 {
            let v = Vehicle {
                t: k as f64 * 0.1,
                roll: 0.0,
                pitch: 0.0,
                yaw: angle::wrap_pi(k as f64 * 0.005),
                current: 0.0,
            };
            f.train(&sample(&v, 1.0, &mut rng), v.yaw);
        }
        let mut worst = 0f64;
        for k in 0..360 {
            let v = Vehicle {
                t: 600.0,
                roll: 0.0,
                pitch: 0.0,
                yaw: deg(k as f64 - 179.5),
                current: 0.0,
            };
            let e = angle::diff(f.predict(&sample(&v, 0.0, &mut rng)).heading_rad, v.yaw);
            worst = worst.max(e.abs());
        }
        assert!(worst.to_degrees() < 0.5, "{}", worst.to_degrees());
        let p = f.covariance();
        for i in 0..N {
            for j in 0..N {
                assert_eq!(p[i][j], p[j][i]);
            }
            assert!(p[i][i] > 0.0);
        }
        // m_z and the offset are confounded; their information stays bounded.
        assert!(p[2][2] > 100.0 * p[0][0], "{p:?}");
    }

    #[test]
    fn untrained_is_raw_with_a_large_variance() {
        let f = FieldModel::new(&FieldConfig::default());
        let mut rng = SplitMix64::new(3);
        let x = sample(&tumbling(10, &mut rng), 0.0, &mut rng);
        let e = f.predict(&x);
        assert!(angle::diff(e.heading_rad, x.raw_heading_rad).abs() < 1e-9);
        assert!(e.variance_rad2 > deg(20.0).powi(2));
    }

    #[test]
    fn outliers_are_gated_and_bad_input_never_poisons_the_state() {
        let mut f = FieldModel::new(&FieldConfig::default());
        let mut rng = SplitMix64::new(4);
        for k in 0..3000 {
            let v = tumbling(k, &mut rng);
            f.train(&sample(&v, 1.0, &mut rng), v.yaw);
        }
        let before = f.clone();
        let v = tumbling(5, &mut rng);
        let mut x = sample(&v, 1.0, &mut rng);
        x.field_body_mgauss[0] += 300.0;
        assert!(!f.train(&x, v.yaw).accepted);
        let mut x = sample(&v, 1.0, &mut rng);
        x.field_body_mgauss[1] = f64::NAN;
        assert!(!f.train(&x, v.yaw).accepted);
        let e = f.predict(&x);
        assert!(e.heading_rad.is_finite() && e.variance_rad2.is_finite());
        let mut x = sample(&v, 1.0, &mut rng);
        x.current_a = Some(f64::INFINITY);
        assert!(!f.train(&x, v.yaw).accepted);
        let mut x = sample(&v, 1.0, &mut rng);
        x.earth_field_ned_mgauss = None;
        assert!(!f.train(&x, v.yaw).accepted);
        assert!(!f.train(&sample(&v, 1.0, &mut rng), f64::NAN).accepted);
        assert_eq!(f.fit, before.fit);
        let s = f.stats();
        assert_eq!((s.rejected_gate, s.non_finite, s.no_earth_field), (1, 3, 1));
    }

    #[test]
    fn the_reported_variance_is_about_right() {
        let mut f = FieldModel::new(&FieldConfig::default());
        let mut rng = SplitMix64::new(6);
        for k in 0..10_000 {
            let v = tumbling(k, &mut rng);
            f.train(&sample(&v, 3.0, &mut rng), v.yaw);
        }
        let (mut within, n) = (0, 2000);
        for k in 0..n {
            let v = tumbling(k * 5 + 1, &mut rng);
            let e = f.predict(&sample(&v, 3.0, &mut rng));
            if angle::diff(e.heading_rad, v.yaw).powi(2) <= e.variance_rad2 {
                within += 1;
            }
        }
        let share = within as f64 / n as f64;
        assert!((0.55..0.85).contains(&share), "{share}");
    }

    #[test]
    fn config_errors_name_the_key() {
        assert!(FieldConfig::default().validate().is_ok());
        let bad = FieldConfig {
            forgetting: 2.0,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "compensator.field.forgetting = 2: must be between 0.9 and 1"
        );
    }
}
