//! The heading sent between magnetometer samples: the compensated heading
//! fused with the autopilot's short-term yaw change.

#[cfg(doc)]
use crate::estimator::ageing::Ageing;
use crate::estimator::ageing::{window_weight, AgeingCurve};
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
/// fusion lowers the error. While training, the fused output's error and
/// the per-sample one are scored, and their mean squares over the last
/// `VARIANCE_WINDOW_S` give the ratio (scored once the model is ready).
/// Which error: where a confident track yaw checks ATTITUDE (a rover's
/// course), the same average made from the heading less the reference
/// trained on, against that reference; the reference's own slow error,
/// which the model takes in over its memory and keeps through an outage,
/// is then counted apart: its gap from the track yaw averaged per heading
/// sector over `TRACK_GAP_TAU_S`, less the gap's white noise, as a mean
/// square (see `TrackGap`). The track has already taken its share of the
/// reference, so that gap is the part of ATTITUDE's error the track did not
/// correct. Without a track yaw, the offset itself, the error against the
/// carried ATTITUDE, whose slow error then stands for what the model may
/// have learned of its reference's. Since the last training sample the variance grows as
/// [`Ageing`] measured on frozen copies of the model.
///
/// Hard iron also drifts more slowly than a model that learns over minutes
/// can see (a compass warming up): the [`IronDrift`] prior adds what such a
/// drift does to a frozen model, the variance of a Gauss–Markov process's
/// change over the age, in the heading at the site's horizontal field. A
/// body-fixed error turns with the vehicle, so the fused heading keeps of
/// it the share its τ-average of the heading's direction keeps, `|⟨e^{iψ}⟩|²`:
/// all of it on a straight, little in steady turns. Without that prior (set
/// to none, or no horizontal field known) the variance grows at least by
/// `STALE_SIGMA_RAD_PER_S` per second instead: the iron drifts, the model
/// does not know it, and nothing else says how fast.
///
/// What the fusion cannot average away is added whole: a field anomaly's
/// variance, fading with τ, and the heading error of a tilt less certain
/// than training's (the autopilot's roll and pitch drift without GPS),
/// much the same from one sample to the next, as its τ-averaged σ.
///
/// A magnetometer whose delay is known only roughly (a compass read at
/// 10 Hz, its delay not yet learned) lags the yaw by the delay's error
/// times the turn rate: the same in every sample of a turn, none on a
/// straight. The offset holds the delay's error times the yaw rate averaged
/// as the offset is; that variance is counted at the moment's turn rate,
/// and its mean over training taken out of the fused error the model's
/// share is scaled by, which held it as an average over turns and straights.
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
    /// An anomaly's variance in the offset, fading with τ.
    extra_variance_rad2: f64,
    /// The tilt's heading error the offset holds, as a standard deviation:
    /// the τ-average of the samples', the same error in successive samples.
    #[serde(default)]
    tilt_sigma_rad: f64,
    /// Whether a sample has come from a model that had learned enough to be
    /// judged by its own variance, since the start or the last reset.
    #[serde(default)]
    learned: bool,
    #[serde(default)]
    iron: IronDrift,
    /// The horizontal field the heading is taken from, mG.
    #[serde(default)]
    horizontal_mg: f64,
    /// ⟨(cos ψ, sin ψ)⟩ of the fused headings, averaged as the offset is.
    #[serde(default)]
    heading_mean: [f64; 2],
    /// The offset as the same average makes it from the heading less the
    /// training reference, not less the carried yaw.
    #[serde(default)]
    judged_offset_rad: Option<f64>,
    #[serde(default)]
    track_gap: TrackGap,
    /// The earth-frame yaw rate averaged as the offset is, rad/s: a
    /// magnetometer `D` late puts `−D` times it into the offset.
    #[serde(default)]
    turn_mean_rad_s: f64,
    /// The mean square of the delay's error, s², as last told.
    #[serde(default)]
    delay_variance_s2: f64,
    /// Over training, the mean square of the fused error that the delay's
    /// error explains, rad²: a part of `fused_ms_rad2` counted apart, at
    /// the turn rate of the moment.
    #[serde(default)]
    timing_ms_rad2: f64,
}

/// A training sample the fusion is told of: the model trained on
/// `reference_rad` (ATTITUDE with the compass-free yaws, see
/// [`crate::estimator::reference`]); `track_gap_rad`, that reference less
/// a confident track yaw, where there was one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trained {
    pub reference_rad: f64,
    pub track_gap_rad: Option<f64>,
}

/// The reference's disagreement with the track yaw as the model learns it:
/// per heading sector, the gap's mean over the last `TRACK_GAP_TAU_S` (a
/// model maps heading to correction, so it takes in a reference's error
/// that depends on the heading as well as a slow one), less the share of
/// the gap's white noise (measured from successive differences) such a mean
/// keeps; the mean square over the sectors, each as often as it was met.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
#[serde(default)]
struct TrackGap {
    /// Per sector: Σw, Σw·gap and Σw², each sample's weight decaying over
    /// `TRACK_GAP_TAU_S`.
    sectors: [[f64; 3]; TRACK_GAP_SECTORS],
    last_rad: Option<f64>,
    white_rad2: f64,
}

impl TrackGap {
    fn add(&mut self, gap_rad: f64, heading_rad: f64, dt_s: f64) {
        if let Some(last) = self.last_rad {
            let d = angle::diff(gap_rad, last);
            let b = 1.0 - (-dt_s / TRACK_NOISE_MEMORY_S).exp();
            self.white_rad2 += b * (0.5 * d * d - self.white_rad2);
        }
        self.last_rad = Some(gap_rad);
        let keep = (-dt_s / TRACK_GAP_TAU_S).exp();
        for [w, wg, ww] in &mut self.sectors {
            *w *= keep;
            *wg *= keep;
            *ww *= keep * keep;
        }
        let [w, wg, ww] = &mut self.sectors[angle::sector(heading_rad, TRACK_GAP_SECTORS)];
        *w += 1.0;
        *wg += gap_rad;
        *ww += 1.0;
    }

    fn variance_rad2(&self) -> f64 {
        let (mut total, mut ms) = (0.0, 0.0);
        for &[w, wg, ww] in &self.sectors {
            if w > 0.0 {
                let mean = wg / w;
                // A weighted mean of white noise keeps Σw²/(Σw)² of its variance.
                ms += w * (mean * mean - self.white_rad2 * ww / (w * w));
                total += w;
            }
        }
        finite_variance(if total > 0.0 { ms / total } else { 0.0 })
    }
}

/// A variance as one to add: 0 for a negative, NaN or infinite one.
fn finite_variance(v: f64) -> f64 {
    if v.is_finite() {
        v.max(0.0)
    } else {
        0.0
    }
}

/// Memory of the reference's disagreement with the track yaw, seconds: what
/// a model learning over minutes takes in.
const TRACK_GAP_TAU_S: f64 = 100.0;
/// Heading sectors the track gap is learned in.
const TRACK_GAP_SECTORS: usize = 12;
/// Memory of the track gap's white noise, seconds.
const TRACK_NOISE_MEMORY_S: f64 = 30.0;

/// How stable the hard iron is assumed to be: each axis a Gauss–Markov
/// process of `sigma_mg` and time constant `tau_s`; a `sigma_mg` of 0
/// assumes none.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IronDrift {
    pub sigma_mg: f64,
    pub tau_s: f64,
}

impl IronDrift {
    /// The variance of one axis's change over `age_s`, mG².
    fn change_variance_mg2(&self, age_s: f64) -> f64 {
        if !(self.sigma_mg > 0.0 && self.tau_s > 0.0 && age_s > 0.0) {
            return 0.0;
        }
        2.0 * self.sigma_mg * self.sigma_mg * (1.0 - (-age_s / self.tau_s).exp())
    }
}

/// What a sample holds on top of the model's own variance: a field
/// anomaly's (see [`crate::estimator::anomaly`]) and the heading error of a
/// tilt less certain than training's, rad²; and what a magnetometer delay
/// known only to within `delay_variance_s2` (a mean square, s²) makes of
/// the yaw rate `yaw_rate_rad_s` then.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Systematic {
    pub anomaly_variance_rad2: f64,
    pub tilt_variance_rad2: f64,
    pub yaw_rate_rad_s: f64,
    pub delay_variance_s2: f64,
}

/// Memory of the fused/per-sample variance ratio, seconds.
const VARIANCE_WINDOW_S: f64 = 120.0;
/// Least growth of the heading's standard deviation with time since the
/// last training sample where no hard-iron stability prior is in use: 0.1°
/// a minute.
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
            tilt_sigma_rad: 0.0,
            learned: false,
            iron: IronDrift::default(),
            horizontal_mg: 0.0,
            heading_mean: [0.0; 2],
            judged_offset_rad: None,
            track_gap: TrackGap::default(),
            turn_mean_rad_s: 0.0,
            delay_variance_s2: 0.0,
            timing_ms_rad2: 0.0,
        }
    }

    /// The hard iron's assumed stability (a setting).
    pub fn set_iron_drift(&mut self, iron: IronDrift) {
        self.iron = iron;
    }

    /// The horizontal field at the site, mG, for the iron prior: the
    /// World Magnetic Model's, or the levelled measured field's without it.
    pub fn set_horizontal_field_mg(&mut self, horizontal_mg: f64) {
        if horizontal_mg.is_finite() && horizontal_mg > 0.0 {
            self.horizontal_mg = horizontal_mg;
        }
    }

    /// Whether the hard-iron stability prior says how the iron drifts: one
    /// is set, and the horizontal field it is turned into heading by is known.
    fn iron_prior_in_use(&self) -> bool {
        self.iron.sigma_mg > 0.0 && self.iron.tau_s > 0.0 && self.horizontal_mg > 0.0
    }

    /// What a hard-iron drift adds to the fused heading `age_s` after the
    /// last training sample, rad².
    fn iron_variance_rad2(&self, age_s: f64) -> f64 {
        if !self.iron_prior_in_use() {
            return 0.0;
        }
        let [c, s] = self.heading_mean;
        let share = (c * c + s * s).clamp(0.0, 1.0);
        self.iron.change_variance_mg2(age_s) / (self.horizontal_mg * self.horizontal_mg) * share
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

    /// The share of the per-sample variance left after fusion, in (0, 1],
    /// without what the delay's error explains (counted at the moment's
    /// turn rate instead).
    fn variance_ratio(&self) -> f64 {
        let fused = self.fused_ms_rad2 - self.timing_ms_rad2;
        if self.sample_ms_rad2 > 0.0 && fused.is_finite() {
            (fused / self.sample_ms_rad2).clamp(0.05, 1.0)
        } else {
            1.0
        }
    }

    /// `attitude_yaw_rad`: the yaw the heading is carried with (ATTITUDE's,
    /// or the gyro's). `trained`: the model just trained on this sample,
    /// against that reference. `standing`: errors are scored where the
    /// model is ready at this input, and the average starts again the first
    /// time it has learned.
    /// `systematic`: what the sample holds on top of the model's own
    /// variance that the fusion cannot average away.
    pub fn update(
        &mut self,
        t_s: f64,
        est: &Estimate,
        attitude_yaw_rad: f64,
        trained: Option<Trained>,
        standing: Standing,
        systematic: Systematic,
    ) {
        let learned = standing != Standing::Learning;
        let anomaly_variance_rad2 = finite_variance(systematic.anomaly_variance_rad2);
        let tilt_variance_rad2 = finite_variance(systematic.tilt_variance_rad2);
        let yaw_rate_rad_s = if systematic.yaw_rate_rad_s.is_finite() {
            systematic.yaw_rate_rad_s
        } else {
            0.0
        };
        self.delay_variance_s2 = finite_variance(systematic.delay_variance_s2);
        let extra_variance_rad2 = anomaly_variance_rad2 + tilt_variance_rad2;
        let zj = trained
            .map(|t| angle::diff(est.heading_rad, t.reference_rad))
            .filter(|z| z.is_finite());
        let trained = trained.filter(|_| zj.is_some());
        // Errors are scored once the model is ready: before, they are those
        // of a model still learning, and would hold the means up for minutes.
        let scored = trained.filter(|_| standing == Standing::Ready);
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
                let w = 1.0 / (est.variance_rad2 + extra_variance_rad2).max(1e-12);
                let alpha_tau = 1.0 - (-dt / self.tau_s).exp();
                self.weight_sum = self.weight_sum * (1.0 - alpha_tau) + w;
                let alpha = (w / self.weight_sum).clamp(0.0, 1.0);
                // The rate is learned at τ's pace at most.
                let a = alpha.min(alpha_tau);
                let beta = 0.1 * a * a / (2.0 - a);
                self.offset_rad = Some(angle::wrap_pi(predicted + alpha * nu));
                // The tilt's error is much the same from one sample to the
                // next: the offset keeps its τ-average, whatever the weights
                // (a sample's tilt variance may understate its error).
                self.tilt_sigma_rad +=
                    alpha_tau * (tilt_variance_rad2.sqrt() - self.tilt_sigma_rad);
                if let Some(zj) = zj {
                    self.judged_offset_rad = Some(match self.judged_offset_rad {
                        Some(j) => j + alpha * angle::diff(zj, j),
                        None => zj,
                    });
                }
                let (sin, cos) = est.heading_rad.sin_cos();
                self.heading_mean[0] += alpha * (cos - self.heading_mean[0]);
                self.heading_mean[1] += alpha * (sin - self.heading_mean[1]);
                self.turn_mean_rad_s += alpha * (yaw_rate_rad_s - self.turn_mean_rad_s);
                self.rate_rad_s =
                    (self.rate_rad_s + beta * nu / dt).clamp(-MAX_DRIFT_RAD_S, MAX_DRIFT_RAD_S);
            }
            Some(_) if self.tau_s > 0.0 => {}
            _ => {
                self.offset_rad = Some(z);
                self.rate_rad_s = 0.0;
                let (sin, cos) = est.heading_rad.sin_cos();
                self.heading_mean = [cos, sin];
                self.turn_mean_rad_s = yaw_rate_rad_s;
                self.judged_offset_rad = zj;
                self.tilt_sigma_rad = tilt_variance_rad2.sqrt();
                self.weight_sum = 1.0 / (est.variance_rad2 + extra_variance_rad2).max(1e-12);
            }
        }
        if let Some(t) = scored {
            let dt = self.last_trained_t_s.map_or(0.0, |p| (t_s - p).max(0.0));
            if let Some(gap) = t.track_gap_rad.filter(|g| g.is_finite()) {
                self.track_gap.add(gap, est.heading_rad, dt);
            }
            // With a track yaw to check ATTITUDE by, the fused error is the
            // output's against the reference trained on, and what the model
            // learned of that reference's error is counted apart (the track
            // gap); without one, against the carried yaw, whose slow error
            // then stands for what the model may have learned of its
            // reference's.
            let errors = match (t.track_gap_rad, self.judged_offset_rad, zj) {
                (Some(_), Some(j), Some(zj)) => Some((j, zj)),
                _ => self.offset_rad.map(|o| (o, z)),
            };
            if let Some((o, z)) = errors {
                // A mean over the first samples, then one over the window.
                self.scored = self.scored.saturating_add(1);
                let w = window_weight(self.scored, dt, VARIANCE_WINDOW_S);
                self.fused_ms_rad2 += w * (o * o - self.fused_ms_rad2);
                self.sample_ms_rad2 += w * (z * z - self.sample_ms_rad2);
                self.timing_ms_rad2 += w * (self.timing_variance_rad2() - self.timing_ms_rad2);
            }
        }
        if trained.is_some() {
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
        self.extra_variance_rad2 = anomaly_variance_rad2.max(kept);
        self.last_t_s = self.last_t_s.max(t_s);
        self.variance_rad2 = est.variance_rad2;
    }

    /// What the delay's error puts into the offset at the yaw rate it
    /// holds now, rad².
    fn timing_variance_rad2(&self) -> f64 {
        finite_variance(self.turn_mean_rad_s * self.turn_mean_rad_s * self.delay_variance_s2)
    }

    pub fn reset(&mut self) {
        self.learned = false;
        self.offset_rad = None;
        self.judged_offset_rad = None;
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
            let aged = self.ageing.map_or(0.0, |c| c.variance_at(a));
            if self.iron_prior_in_use() {
                aged + self.iron_variance_rad2(a)
            } else {
                aged.max((STALE_SIGMA_RAD_PER_S * a).powi(2))
            }
        });
        Some((
            angle::wrap_pi(attitude_yaw_rad + o + self.rate_rad_s * age),
            self.variance_rad2 * self.variance_ratio()
                + self.track_gap.variance_rad2()
                + self.extra_variance_rad2
                + self.tilt_sigma_rad * self.tilt_sigma_rad
                + self.timing_variance_rad2()
                + drift
                + stale,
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
                f.update(t, &est, att, None, Standing::Ready, Systematic::default());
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

    fn on(reference_rad: f64, track_gap_rad: Option<f64>) -> Option<Trained> {
        Some(Trained {
            reference_rad,
            track_gap_rad,
        })
    }

    /// Five minutes of training at 10 Hz on a model right within 0.5° of
    /// white noise, heading `yaw(t)`, with a 2 mG / 300 s iron prior at a
    /// horizontal field of 200 mG: what the prior adds to the variance a
    /// minute without training brings, rad². Without the prior, the least
    /// growth (0.1° a minute) stands in its place.
    fn iron_cost(yaw: impl Fn(f64) -> f64) -> f64 {
        let mut f = HeadingFusion::new(15.0);
        f.set_iron_drift(IronDrift {
            sigma_mg: 2.0,
            tau_s: 300.0,
        });
        f.set_horizontal_field_mg(200.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(8);
        for k in 0..3000 {
            let t = k as f64 * 0.1;
            let truth = angle::wrap_pi(yaw(t));
            let est = Estimate {
                heading_rad: angle::wrap_pi(truth + 0.5f64.to_radians() * rng.normal()),
                variance_rad2: 0.5f64.to_radians().powi(2),
            };
            f.update(
                t,
                &est,
                truth,
                on(truth, None),
                Standing::Ready,
                Systematic::default(),
            );
        }
        let (_, trained) = f.heading(300.0, 0.0).unwrap();
        let mut without = f.clone();
        without.set_iron_drift(IronDrift::default());
        let (_, v) = f.heading(360.0, 0.0).unwrap();
        let (_, v0) = without.heading(360.0, 0.0).unwrap();
        assert!(v0 > trained);
        v - v0 + (STALE_SIGMA_RAD_PER_S * 60.0).powi(2)
    }

    #[test]
    fn a_hard_iron_drift_costs_a_frozen_model_on_a_straight_and_little_in_steady_turns() {
        // 2 σ² (1 − e^(−60/300)) / H²: 0.41° on one heading.
        let full = 2.0 * 4.0 * (1.0 - (-0.2f64).exp()) / (200.0f64 * 200.0);
        let straight = iron_cost(|_| 0.7);
        assert!((straight / full - 1.0).abs() < 0.02, "{straight} vs {full}");
        // Turning at 10°/s, the 15 s average keeps 1/(1 + (ωτ)²) ≈ 13 % of a
        // body-fixed error's variance.
        let turning = iron_cost(|t| (10.0 * t).to_radians());
        assert!(turning < 0.15 * full, "{turning} vs {full}");
    }

    /// A reference (ATTITUDE, the carried yaw) off by `reference_err(t)`; a
    /// model that has learned it, within 0.5° of white noise; a track yaw
    /// that shows the reference's error with `track_noise` of white noise.
    /// The σ at the end of five minutes, degrees.
    fn sigma_with_a_track(reference_err: impl Fn(f64) -> f64, track_noise_deg: f64) -> f64 {
        let mut f = HeadingFusion::new(15.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(9);
        for k in 0..3000 {
            let t = k as f64 * 0.1;
            let e = reference_err(t);
            let est = Estimate {
                heading_rad: 1.0 + e + 0.5f64.to_radians() * rng.normal(),
                variance_rad2: 0.5f64.to_radians().powi(2),
            };
            let gap = e + track_noise_deg.to_radians() * rng.normal();
            f.update(
                t,
                &est,
                1.0 + e,
                on(1.0 + e, Some(gap)),
                Standing::Ready,
                Systematic::default(),
            );
        }
        f.heading(300.0, 1.0).unwrap().1.sqrt().to_degrees()
    }

    #[test]
    fn the_references_slow_error_shown_by_the_track_is_counted_and_its_noise_is_not() {
        // The reference 0.8° off for minutes, learned by the model, as the
        // track shows: invisible against the reference, counted by the gap.
        let slow = sigma_with_a_track(|_| 0.8f64.to_radians(), 0.0);
        assert!(slow > 0.75 && slow < 0.95, "{slow}°");
        // The reference right, the track noisy by 2°: nothing of that noise stays.
        let noisy = sigma_with_a_track(|_| 0.0, 2.0);
        assert!(noisy < 0.25, "{noisy}°");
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
            f.update(
                t,
                &est,
                1.0,
                on(1.0, None),
                Standing::Ready,
                Systematic::default(),
            );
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
            f.update(
                t,
                &est,
                1.0,
                on(1.0, None).filter(|_| learned),
                standing,
                Systematic::default(),
            );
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

    /// A learned model right within 0.5°, its samples' tilt error σ
    /// `tilt_deg(t)`; the σ sent at 60 s, degrees.
    fn sigma_with_a_tilt(tilt_deg: impl Fn(f64) -> f64) -> f64 {
        let mut f = HeadingFusion::new(15.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(3);
        for k in 0..600 {
            let t = k as f64 * 0.1;
            let est = Estimate {
                heading_rad: 1.0 + 0.5f64.to_radians() * rng.normal(),
                variance_rad2: 0.5f64.to_radians().powi(2),
            };
            let systematic = Systematic {
                anomaly_variance_rad2: 0.0,
                tilt_variance_rad2: tilt_deg(t).to_radians().powi(2),
                ..Systematic::default()
            };
            f.update(t, &est, 1.0, on(1.0, None), Standing::Ready, systematic);
        }
        f.heading(60.0, 1.0).unwrap().1.sqrt().to_degrees()
    }

    #[test]
    fn a_tilts_error_is_not_averaged_away_and_a_moments_doubt_soon_fades() {
        let none = sigma_with_a_tilt(|_| 0.0);
        // A tilt 1° uncertain in heading for the last minute: the fused
        // heading holds all of it, not a τ-average of white noise.
        let sustained = sigma_with_a_tilt(|_| 1.0);
        assert!(
            sustained > 0.95 && sustained < 1.1,
            "{sustained}° ({none}°)"
        );
        // 4.5° for one second, 30 s ago: about a tenth of a degree is left.
        let spike = sigma_with_a_tilt(|t| if (30.0..31.0).contains(&t) { 4.5 } else { 0.0 });
        assert!(spike < none + 0.2 && spike > none, "{spike}° ({none}°)");
    }

    /// A magnetometer 100 ms late, over 400 s of 20 s straights and 20 s
    /// turns at 15°/s; the delay known to within `delay_sigma_s`. The worst
    /// |error| / σ over the last 200 s, at the end of the turns and of the
    /// straights, and the largest σ there, degrees.
    fn timing_error_in_sigmas(delay_sigma_s: f64) -> ([f64; 2], [f64; 2]) {
        let delay_s = 0.1;
        let rate = |t: f64| {
            if (t / 20.0) as u64 % 2 == 1 {
                15f64.to_radians()
            } else {
                0.0
            }
        };
        let mut f = HeadingFusion::new(15.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(4);
        let (mut yaw, mut turn, mut straight) = (0.0, [0.0f64; 2], [0.0f64; 2]);
        for k in 0..4000 {
            let t = k as f64 * 0.1;
            yaw += rate(t) * 0.1;
            let est = Estimate {
                heading_rad: angle::wrap_pi(
                    yaw - rate(t) * delay_s + 0.3f64.to_radians() * rng.normal(),
                ),
                variance_rad2: 0.5f64.to_radians().powi(2),
            };
            let systematic = Systematic {
                yaw_rate_rad_s: rate(t),
                delay_variance_s2: delay_sigma_s * delay_sigma_s,
                ..Systematic::default()
            };
            f.update(t, &est, yaw, on(yaw, None), Standing::Ready, systematic);
            // The last second of each straight and each turn.
            if t >= 200.0 && t % 20.0 >= 19.0 {
                let (h, var) = f.heading(t, yaw).unwrap();
                let worst = if rate(t) > 0.0 {
                    &mut turn
                } else {
                    &mut straight
                };
                worst[0] = worst[0].max(angle::diff(h, yaw).abs() / var.sqrt());
                worst[1] = worst[1].max(var.sqrt().to_degrees());
            }
        }
        (turn, straight)
    }

    #[test]
    fn a_late_magnetometer_costs_sigma_in_the_turns_and_not_on_the_straights() {
        // The delay unknown to within its size: a turn's error is covered.
        let (turn, straight) = timing_error_in_sigmas(0.1);
        assert!(turn[0] < 1.5, "turn: {} σ", turn[0]);
        assert!(straight[0] < 1.5, "straight: {} σ", straight[0]);
        // σ is the larger in the turns, not an average over both.
        assert!(straight[1] < 0.8 * turn[1], "σ {straight:?} vs {turn:?}");
        // Counted only as the training's average, a turn's error is not.
        let (turn0, _) = timing_error_in_sigmas(0.0);
        assert!(
            turn0[0] > 2.0,
            "without the delay's variance: {} σ",
            turn0[0]
        );
    }
}
