//! The classical five-term deviation curve, fitted online: a baseline.
//!
//! ```text
//! δ(m) = A + B sin m + C cos m + D sin 2m + E cos 2m     (m = raw heading)
//! heading = wrap(m + δ(m))
//! ```
//!
//! The coefficients are fitted by recursive least squares ([`super::wls`],
//! very slow forgetting, the prior at zero: an untrained curve is the raw
//! heading). The seam: the target of a sample is `δ(m) + ν` with the
//! innovation `ν = diff(d, m + δ(m))` taken the short way round, so a
//! reference at −179° for a prediction at +179° is a 2° step, not −358°;
//! since φ is periodic in `m`, the curve itself has no seam.
//!
//! Gating: `ν² > gate_sigma² σ² (1 + φᵀΛ⁻¹φ)`, once `gate_after` samples are
//! accepted, the gate forced open after `gate_reopen_after` consecutive
//! rejections. `σ²` is the running mean of `ν² / (1 + φᵀΛ⁻¹φ)` over new
//! samples (the noise part of the pre-update innovation), floored at `r`.
//! `predict`'s variance is the least-squares predictive variance
//! `σ² (1 + φᵀΛ⁻¹φ)`, floored: large at headings never trained, where the
//! prior holds.

use serde::{Deserialize, Serialize};

use crate::estimator::compensator::gate::{Gate, GateRule};

use super::wls::{Wls, N};
use super::{CompInput, Compensator, Estimate, ModelState, TrainOutcome, Uncertainty};
use crate::estimator::angle;
use crate::estimator::config_check::{ConfigError, Section};

const KEY: &str = "compensator.deviation5";

/// `[compensator.deviation5]`. Angles in degrees at the edge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviationConfig {
    /// Per-sample forgetting factor λ (1: none; memory ≈ 1 / (1 − λ) samples).
    pub forgetting: f64,
    /// Prior standard deviation of each coefficient, degrees.
    pub prior_sigma_deg: f64,
    /// Floor of the heading noise σ, degrees.
    pub r_deg: f64,
    /// Innovation gate, standard deviations.
    pub gate_sigma: f64,
    /// Accepted samples before the gate is applied.
    pub gate_after: u64,
    /// Consecutive rejections after which the next sample is accepted anyway.
    pub gate_reopen_after: u32,
    /// Length, in new samples, of the running mean that estimates σ².
    pub innovation_window: u32,
    /// Floor of the reported standard deviation, degrees.
    pub sigma_floor_deg: f64,
}

impl Default for DeviationConfig {
    fn default() -> Self {
        DeviationConfig {
            forgetting: 0.9999,
            prior_sigma_deg: 30.0,
            r_deg: 0.5,
            gate_sigma: 5.0,
            gate_after: 50,
            gate_reopen_after: 50,
            innovation_window: 200,
            sigma_floor_deg: 0.2,
        }
    }
}

const SECTION: Section = Section(KEY);

impl DeviationConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// The first bad value, with its full key and what would be accepted.
    pub fn validate(&self) -> Result<(), ConfigError> {
        SECTION.check_range("forgetting", self.forgetting, 0.9, 1.0)?;
        SECTION.check_range("prior_sigma_deg", self.prior_sigma_deg, 0.1, 180.0)?;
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
pub struct DeviationStats {
    pub new_samples: u64,
    pub accepted: u64,
    pub rejected_gate: u64,
    pub gate_reopened: u64,
    /// Heading or reference NaN or infinite: skipped.
    pub non_finite: u64,
    /// Updates the least squares refused (would not stay finite).
    pub numeric_skipped: u64,
}

/// The fitted five-term curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviationCurve {
    cfg: DeviationConfig,
    fit: Wls,
    /// σ², the noise part of the innovation variance, rad².
    noise_var: f64,
    #[serde(rename = "consecutive_rejections")]
    gate: Gate,
    stats: DeviationStats,
}

/// `[1, sin m, cos m, sin 2m, cos 2m]`.
fn regressors(m: f64) -> [f64; N] {
    let (s, c) = m.sin_cos();
    [1.0, s, c, 2.0 * s * c, c * c - s * s]
}

impl DeviationCurve {
    fn gate_rule(&self) -> GateRule {
        GateRule {
            after: self.cfg.gate_after,
            reopen_after: self.cfg.gate_reopen_after,
        }
    }

    pub fn new(cfg: &DeviationConfig) -> DeviationCurve {
        let r2 = cfg.r_deg.to_radians().powi(2);
        let p0 = cfg.prior_sigma_deg.to_radians().powi(2);
        DeviationCurve {
            fit: Wls::new(&[[0.0; N]], [r2 / p0; N], cfg.forgetting),
            noise_var: r2,
            gate: Gate::default(),
            stats: DeviationStats::default(),
            cfg: cfg.clone(),
        }
    }

    pub fn stats(&self) -> DeviationStats {
        self.stats
    }

    /// The settings the curve was built with.
    pub fn config(&self) -> &DeviationConfig {
        &self.cfg
    }

    /// A restored state that can be trained and predicted from.
    pub fn is_valid(&self) -> bool {
        self.fit.is_valid(1) && self.noise_var.is_finite() && self.noise_var >= 0.0
    }

    /// `[A, B, C, D, E]`, radians.
    pub fn coefficients(&self) -> [f64; N] {
        self.fit.theta().first().copied().unwrap_or([0.0; N])
    }

    fn r2(&self) -> f64 {
        self.cfg.r_deg.to_radians().powi(2)
    }

    fn sigma2(&self) -> f64 {
        self.noise_var.max(self.r2())
    }
}

impl Compensator for DeviationCurve {
    fn name(&self) -> &'static str {
        "deviation5"
    }

    fn predict(&self, x: &CompInput) -> Estimate {
        let m = x.raw_heading_rad;
        if !m.is_finite() {
            return Estimate {
                heading_rad: f64::NAN,
                variance_rad2: f64::INFINITY,
            };
        }
        let phi = regressors(m);
        let var = self.sigma2() * (1.0 + self.fit.leverage(&phi));
        Estimate {
            heading_rad: angle::wrap_pi(m + self.fit.output(0, &phi)),
            variance_rad2: var.max(self.cfg.sigma_floor_deg.to_radians().powi(2)),
        }
    }

    /// `σ² φᵀΛ⁻¹φ` for the coefficients, `σ²` the noise.
    fn predicted_uncertainty(&self, x: &CompInput) -> Uncertainty {
        let m = x.raw_heading_rad;
        if !m.is_finite() {
            return Uncertainty {
                parameter_rad2: f64::INFINITY,
                noise_rad2: 0.0,
            };
        }
        let phi = regressors(m);
        Uncertainty {
            parameter_rad2: self.sigma2() * self.fit.leverage(&phi),
            noise_rad2: self
                .sigma2()
                .max(self.cfg.sigma_floor_deg.to_radians().powi(2)),
        }
    }

    fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
        let m = x.raw_heading_rad;
        if !(m.is_finite() && reference_rad.is_finite()) {
            self.stats.non_finite += 1;
            return TrainOutcome {
                innovation_rad: f64::NAN,
                accepted: false,
            };
        }
        self.stats.new_samples += 1;
        let phi = regressors(m);
        let delta = self.fit.output(0, &phi);
        let nu = angle::diff(reference_rad, m + delta);
        let spread = 1.0 + self.fit.leverage(&phi);
        let check = self.gate.check(self.gate_rule(), self.stats.accepted);
        if check.tested && nu * nu > self.cfg.gate_sigma.powi(2) * self.sigma2() * spread {
            self.stats.rejected_gate += 1;
            self.gate.refused();
            return TrainOutcome {
                innovation_rad: nu,
                accepted: false,
            };
        }
        if !self.fit.update(&phi, &[delta + nu]) {
            self.stats.numeric_skipped += 1;
            return TrainOutcome {
                innovation_rad: nu,
                accepted: false,
            };
        }
        self.stats.accepted += 1;
        let len = self
            .stats
            .accepted
            .clamp(1, u64::from(self.cfg.innovation_window.max(1)));
        self.noise_var += (nu * nu / spread - self.noise_var) / len as f64;
        if check.reopening {
            self.stats.gate_reopened += 1;
            self.noise_var = self.noise_var.max(nu * nu);
        }
        self.gate.learned();
        TrainOutcome {
            innovation_rad: nu,
            accepted: true,
        }
    }

    fn save(&self) -> ModelState {
        ModelState::Deviation5(self.clone())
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

    fn input(m: f64) -> CompInput {
        CompInput {
            t_s: 0.0,
            raw_heading_rad: m,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            field_body_mgauss: [0.0; 3],
            current_a: None,
            declination_rad: 0.0,
            earth_field_ned_mgauss: None,
        }
    }

    const TRUE: [f64; N] = [12.0, -9.0, 6.0, 4.0, -3.0];

    fn curve(m: f64) -> f64 {
        let phi = regressors(m);
        TRUE.iter().zip(&phi).map(|(c, p)| deg(*c) * p).sum()
    }

    #[test]
    fn fits_a_noise_free_curve_exactly_and_across_the_seam() {
        let mut d = DeviationCurve::new(&DeviationConfig::default());
        let mut rng = SplitMix64::new(11);
        for _ in 0..3000 {
            let m = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            // δ(±180°) = 12 − 6 − 3 = 3°: references past the seam wrap.
            let out = d.train(&input(m), angle::wrap_pi(m + curve(m)));
            assert!(out.accepted);
        }
        for (got, want) in d.coefficients().iter().zip(TRUE) {
            assert!((got.to_degrees() - want).abs() < 1e-4, "{got} vs {want}");
        }
        for m_deg in [-179.99, -179.0, 0.0, 90.0, 178.5, 179.99, 180.0] {
            let m = deg(m_deg);
            let e = d.predict(&input(m));
            let want = angle::wrap_pi(m + curve(m));
            assert!(
                angle::diff(e.heading_rad, want).abs() < deg(1e-4),
                "{m_deg}"
            );
            assert!(e.heading_rad > -std::f64::consts::PI && e.heading_rad <= std::f64::consts::PI);
        }
    }

    #[test]
    fn untrained_is_raw_and_unseen_headings_are_uncertain() {
        let mut d = DeviationCurve::new(&DeviationConfig::default());
        assert_eq!(d.predict(&input(1.0)).heading_rad, 1.0);
        // Train on a 60° arc only.
        let mut rng = SplitMix64::new(5);
        for _ in 0..2000 {
            let m = rng.uniform(deg(-30.0), deg(30.0));
            d.train(&input(m), m + curve(m) + deg(0.3) * rng.normal());
        }
        let near = d.predict(&input(0.0)).variance_rad2;
        let far = d.predict(&input(deg(180.0))).variance_rad2;
        assert!(near < deg(1.0).powi(2), "{}", near.sqrt().to_degrees());
        assert!(far > 25.0 * near, "{far} vs {near}");
    }

    #[test]
    fn outliers_are_gated_and_non_finite_skipped() {
        let mut d = DeviationCurve::new(&DeviationConfig::default());
        let mut rng = SplitMix64::new(9);
        for _ in 0..500 {
            let m = rng.uniform(-3.1, 3.1);
            d.train(&input(m), m + curve(m) + deg(0.5) * rng.normal());
        }
        let before = d.coefficients();
        assert!(!d.train(&input(0.3), 0.3 + deg(90.0)).accepted);
        assert!(!d.train(&input(f64::NAN), 0.0).accepted);
        assert!(!d.train(&input(0.3), f64::INFINITY).accepted);
        assert_eq!(d.coefficients(), before);
        let s = d.stats();
        assert_eq!((s.rejected_gate, s.non_finite), (1, 2));
    }

    #[test]
    fn config_errors_name_the_key() {
        assert!(DeviationConfig::default().validate().is_ok());
        let bad = DeviationConfig {
            forgetting: 2.0,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "compensator.deviation5.forgetting = 2: must be between 0.9 and 1"
        );
    }
}
