//! The heading sent between magnetometer samples: the compensated heading
//! fused with the autopilot's short-term yaw change.

#[cfg(doc)]
use crate::estimator::ageing::Ageing;
use crate::estimator::ageing::AgeingCurve;
use crate::estimator::angle;
use crate::estimator::compensator::Estimate;
use crate::estimator::readiness::Standing;

/// Carries a heading between magnetometer samples with the autopilot's yaw.
///
/// The autopilot's ATTITUDE.yaw is right over seconds (gyro-integrated) but
/// drifts without GPS; the compensated magnetometer heading does not drift
/// but is noisy and has heading-dependent residuals. The filter tracks their
/// difference, the offset `o = ψ_mag − ψ_att`, and its rate (the autopilot's
/// yaw drift) with a critically damped alpha-beta filter of time constant
/// `tau_s`: the offset is the mean of the samples' `z` weighted by their
/// inverse variance and by `e^(−age/τ)` (α = w / Σw; for samples of equal
/// variance α = 1 − e^(−dt/τ)), so that an anomalous sample counts for
/// less; β = α²/(2 − α) / 10, α at most the equal-variance one: the rate is
/// learned ten times slower than the offset, so that heading-dependent
/// residuals met while turning are not taken for drift. Both start again at
/// the first sample of a model that has learned (readiness's rules that do
/// not depend on the input): before, its variance measures nothing yet, and
/// its convergence is not drift. The output `ψ_att + o` (ψ_att: the
/// propagated yaw, see [`crate::estimator::propagation`]) is continuous
/// between magnetometer samples, averages their noise and heading-dependent
/// residuals over τ, and follows a constant drift without lag.
///
/// Variance: the model's own per-sample variance, scaled by how much the
/// fusion lowers the error. While training, the offset is the fused output's
/// error against the reference and `z` the per-sample one; their mean
/// squares over the last `VARIANCE_WINDOW_S` give the ratio (scored once the
/// model is ready). Since the last training sample the variance grows as
/// [`Ageing`] measured on frozen copies of the model, and at least by
/// `STALE_SIGMA_RAD_PER_S` per second (iron drifts, the model does not know
/// it).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct HeadingFusion {
    tau_s: f64,
    offset_rad: Option<f64>,
    /// d(offset)/dt, rad/s: minus the autopilot's yaw drift.
    rate_rad_s: f64,
    last_t_s: f64,
    variance_rad2: f64,
    /// Mean squares over training of the fused error and the per-sample one, rad².
    fused_ms_rad2: f64,
    sample_ms_rad2: f64,
    /// Training samples scored into the means.
    scored: u32,
    /// Σ of the fused samples' inverse variances, each decayed over τ.
    weight_sum: f64,
    /// Growth of the error variance with time since the last training
    /// sample, as [`Ageing`] measured it.
    ageing: Option<AgeingCurve>,
    last_trained_t_s: Option<f64>,
    extra_variance_rad2: f64,
    /// Whether a sample has come from a model that had learned enough to be
    /// judged by its own variance, since the start or the last reset.
    #[serde(default)]
    learned: bool,
}

/// Memory of the fused/per-sample variance ratio, seconds.
const VARIANCE_WINDOW_S: f64 = 120.0;
/// Least growth of the heading's standard deviation with time since the
/// last training sample: 0.1° a minute.
const STALE_SIGMA_RAD_PER_S: f64 = 0.1 * std::f64::consts::PI / 180.0 / 60.0;

/// Largest yaw drift the fusion follows, rad/s: a gyro worse than 0.5°/s is
/// broken, and a bound keeps one wild sample from sending the output spinning.
const MAX_DRIFT_RAD_S: f64 = 0.5 * std::f64::consts::PI / 180.0;

impl HeadingFusion {
    pub fn new(tau_s: f64) -> Self {
        HeadingFusion {
            tau_s,
            offset_rad: None,
            rate_rad_s: 0.0,
            last_t_s: f64::NEG_INFINITY,
            variance_rad2: 0.0,
            fused_ms_rad2: 0.0,
            sample_ms_rad2: 0.0,
            scored: 0,
            weight_sum: 0.0,
            ageing: None,
            last_trained_t_s: None,
            extra_variance_rad2: 0.0,
            learned: false,
        }
    }

    /// A new time constant (a setting changed while running); what was
    /// fused so far stays.
    pub fn set_tau_s(&mut self, tau_s: f64) {
        self.tau_s = tau_s;
    }

    /// How the error variance grows with time since the last training
    /// sample, as [`Ageing`] measures it; `None` until it has.
    pub fn set_ageing(&mut self, ageing: Option<AgeingCurve>) {
        self.ageing = ageing;
    }

    /// The share of the per-sample variance left after fusion, in (0, 1].
    fn variance_ratio(&self) -> f64 {
        if self.sample_ms_rad2 > 0.0 && self.fused_ms_rad2.is_finite() {
            (self.fused_ms_rad2 / self.sample_ms_rad2).clamp(0.05, 1.0)
        } else {
            1.0
        }
    }

    /// `trained`: `attitude_yaw_rad` is the GPS-aided reference the model
    /// just trained on. `standing`: errors are scored where the model is
    /// ready at this input, and the average starts again the first time it
    /// has learned.
    /// `extra_variance_rad2`: a systematic part (a field anomaly) that the
    /// fusion cannot average away.
    pub fn update(
        &mut self,
        t_s: f64,
        est: &Estimate,
        attitude_yaw_rad: f64,
        trained: bool,
        standing: Standing,
        extra_variance_rad2: f64,
    ) {
        let learned = standing != Standing::Learning;
        // Errors are scored once the model is ready: before, they are those
        // of a model still learning, and would hold the means up for minutes.
        let scored = trained && standing == Standing::Ready;
        let z = angle::diff(est.heading_rad, attitude_yaw_rad);
        if !z.is_finite() {
            return;
        }
        // A fit that has seen little may claim a fraction of a degree and
        // would outweigh the learned model's samples for minutes. Once is
        // enough: a learned model that misses a rule for a while (its
        // innovations in a hard turn) has not forgotten what it knew.
        if learned && !self.learned {
            self.offset_rad = None;
            self.learned = true;
        }
        match self.offset_rad {
            Some(prev) if self.tau_s > 0.0 && t_s > self.last_t_s => {
                let dt = t_s - self.last_t_s;
                let predicted = prev + self.rate_rad_s * dt;
                let nu = angle::diff(z, predicted);
                // An average over τ weighted by inverse variance: a sample
                // with a systematic error on top (an anomaly) counts for
                // less, and so do those of a model still learning, which
                // the ready model's samples soon outweigh.
                let w = 1.0 / (est.variance_rad2 + extra_variance_rad2.max(0.0)).max(1e-12);
                let alpha_tau = 1.0 - (-dt / self.tau_s).exp();
                self.weight_sum = self.weight_sum * (1.0 - alpha_tau) + w;
                let alpha = (w / self.weight_sum).clamp(0.0, 1.0);
                // The rate is learned at τ's pace at most.
                let a = alpha.min(alpha_tau);
                let beta = 0.1 * a * a / (2.0 - a);
                self.offset_rad = Some(angle::wrap_pi(predicted + alpha * nu));
                self.rate_rad_s =
                    (self.rate_rad_s + beta * nu / dt).clamp(-MAX_DRIFT_RAD_S, MAX_DRIFT_RAD_S);
            }
            Some(_) if self.tau_s > 0.0 => {}
            _ => {
                self.offset_rad = Some(z);
                self.rate_rad_s = 0.0;
                self.weight_sum =
                    1.0 / (est.variance_rad2 + extra_variance_rad2.max(0.0)).max(1e-12);
            }
        }
        if scored {
            if let Some(o) = self.offset_rad {
                let dt = self.last_trained_t_s.map_or(0.0, |p| (t_s - p).max(0.0));
                // A mean over the first samples, then one over the window.
                self.scored = self.scored.saturating_add(1);
                let w = (1.0 / f64::from(self.scored)).max(1.0 - (-dt / VARIANCE_WINDOW_S).exp());
                self.fused_ms_rad2 += w * (o * o - self.fused_ms_rad2);
                self.sample_ms_rad2 += w * (z * z - self.sample_ms_rad2);
            }
        }
        if trained {
            self.last_trained_t_s = Some(t_s);
        }
        // What an anomaly put into the offset leaves it with τ.
        let kept = if self.tau_s > 0.0 && t_s > self.last_t_s {
            self.extra_variance_rad2 * (-(t_s - self.last_t_s) / self.tau_s).exp()
        } else if self.tau_s > 0.0 {
            self.extra_variance_rad2
        } else {
            0.0
        };
        self.extra_variance_rad2 = extra_variance_rad2.max(kept);
        self.last_t_s = self.last_t_s.max(t_s);
        self.variance_rad2 = est.variance_rad2;
    }

    pub fn reset(&mut self) {
        self.learned = false;
        self.offset_rad = None;
        self.rate_rad_s = 0.0;
        self.last_t_s = f64::NEG_INFINITY;
    }

    /// Heading at a time when the autopilot's yaw is `attitude_yaw_rad`, with its variance.
    pub fn heading(&self, t_s: f64, attitude_yaw_rad: f64) -> Option<(f64, f64)> {
        let o = self.offset_rad?;
        // The autopilot's yaw drifts without GPS: grow the variance with the
        // age of the newest magnetometer sample (0.5°/s, generous for a gyro).
        let age = (t_s - self.last_t_s).max(0.0);
        let drift = (0.5f64.to_radians() * age).powi(2);
        let stale = self.last_trained_t_s.map_or(0.0, |t| {
            let a = (t_s - t).max(0.0);
            (STALE_SIGMA_RAD_PER_S * a)
                .powi(2)
                .max(self.ageing.map_or(0.0, |c| c.variance_at(a)))
        });
        Some((
            angle::wrap_pi(attitude_yaw_rad + o + self.rate_rad_s * age),
            self.variance_rad2 * self.variance_ratio() + self.extra_variance_rad2 + drift + stale,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A vehicle turning at 10°/s; ATTITUDE drifts 0.05°/s off the truth;
    /// the compensated magnetometer heading is the truth plus ±0.5° noise,
    /// at 1 Hz. The output is asked for at 10 Hz.
    fn fused_run(tau_s: f64, seconds: f64) -> (f64, f64) {
        let mut f = HeadingFusion::new(tau_s);
        let mut rng = crate::estimator::rng::SplitMix64::new(3);
        let (mut max_step_err, mut last_err) = (0.0f64, 0.0);
        let mut prev: Option<(f64, f64)> = None;
        for k in 0..(seconds * 10.0) as usize {
            let t = k as f64 * 0.1;
            let truth = angle::wrap_pi((10.0 * t).to_radians());
            let att = angle::wrap_pi(truth + (0.05 * t).to_radians());
            if k % 10 == 0 {
                let est = Estimate {
                    heading_rad: angle::wrap_pi(truth + 0.5f64.to_radians() * rng.normal()),
                    variance_rad2: 0.5f64.to_radians().powi(2),
                };
                f.update(t, &est, att, false, Standing::Ready, 0.0);
            }
            let (yaw, var) = f.heading(t, att).unwrap();
            assert!(var > 0.0 && var.is_finite());
            if let Some((p_yaw, p_truth)) = prev {
                // Between two outputs the heading moves as the vehicle does.
                // Scored after the first 10 s: the first samples start a
                // running mean (a step of half the second sample's noise),
                // and no heading is sent before 150 have trained the model.
                let step = angle::diff(yaw, p_yaw) - angle::diff(truth, p_truth);
                if t > 10.0 {
                    max_step_err = max_step_err.max(step.abs());
                }
            }
            prev = Some((yaw, truth));
            last_err = angle::diff(yaw, truth);
        }
        (max_step_err.to_degrees(), last_err.abs().to_degrees())
    }

    #[test]
    fn fused_output_moves_with_the_vehicle_and_follows_the_autopilots_drift() {
        let (step, _) = fused_run(5.0, 40.0);
        // A staircase would jump by the 1 Hz sample's noise (0.5°) and the
        // drift; the fused output steps by what the motion did, within 0.25°.
        assert!(step < 0.25, "largest step error {step}°");
        // After two minutes the offset has learned the 0.05°/s drift: no lag.
        let (_, err) = fused_run(5.0, 120.0);
        assert!(err < 0.3, "error after 120 s {err}°");
        // Without fusion each sample is carried alone: jumps of the noise.
        let (step0, _) = fused_run(0.0, 40.0);
        assert!(step0 > step, "tau 0: {step0}° vs {step}°");
    }

    #[test]
    fn fused_variance_shrinks_by_what_training_showed_and_grows_when_stale() {
        let mut f = HeadingFusion::new(5.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(4);
        let var = 1f64.to_radians().powi(2);
        for k in 0..3000 {
            let t = k as f64 * 0.1;
            let est = Estimate {
                heading_rad: 1.0 + 1f64.to_radians() * rng.normal(),
                variance_rad2: var,
            };
            f.update(t, &est, 1.0, true, Standing::Ready, 0.0);
        }
        // White noise of 1° averaged over 5 s of 10 Hz samples: about a tenth.
        let (_, v) = f.heading(300.0, 1.0).unwrap();
        assert!(v < 0.2 * var && v > 0.01 * var, "ratio {}", v / var);
        let (_, later) = f.heading(300.0 + 600.0, 1.0).unwrap();
        let (_, fresh) = f.heading(300.0, 1.0).unwrap();
        assert!(
            later > fresh,
            "ten minutes without training: more uncertain"
        );
    }

    /// A model that claims 0.2° for its first minute while it is 8° off
    /// and learning (a fit that has seen little), then has learned: right
    /// within 0.3°, saying 3°. The fused heading 30 s after, degrees off.
    fn error_after_an_overconfident_start(learned_from_s: f64) -> f64 {
        let mut f = HeadingFusion::new(15.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(6);
        let mut last = 0.0;
        for k in 0..900 {
            let t = k as f64 * 0.1;
            let learned = t >= learned_from_s;
            let (err, sigma) = if t < 60.0 {
                // Converging: 8° off at first, less and less.
                ((8.0 * (1.0 - t / 60.0)).to_radians(), 0.2f64.to_radians())
            } else {
                (0.3f64.to_radians() * rng.normal(), 3f64.to_radians())
            };
            let est = Estimate {
                heading_rad: 1.0 + err,
                variance_rad2: sigma * sigma,
            };
            let standing = if learned {
                Standing::Ready
            } else {
                Standing::Learning
            };
            f.update(t, &est, 1.0, learned, standing, 0.0);
            last = angle::diff(f.heading(t, 1.0).unwrap().0, 1.0);
        }
        last.abs().to_degrees()
    }

    #[test]
    fn given_a_model_overconfident_before_it_has_learned_then_the_learned_models_heading_is_followed(
    ) {
        // Learned at 60 s: what came before is not carried past it.
        let err = error_after_an_overconfident_start(60.0);
        assert!(err < 0.3, "{err}°");
        // Carried, the first minute's small variances outweigh three
        // degrees' samples for minutes, and the drift learned from the
        // convergence runs on: 1.2° off.
        let carried = error_after_an_overconfident_start(0.0);
        assert!(carried > 1.0, "{carried}°");
    }
}
