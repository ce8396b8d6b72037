//! How fast a model's error grows once training stops, measured.
//!
//! During an outage the model is frozen while the world it learned goes on
//! changing: hard iron drifts with temperature, a payload is switched on,
//! and a model that was still converging is worse than it would have become.
//! A model that trains also takes in what its reference gets wrong for a
//! while: the autopilot's yaw has slow errors of its own, and where the
//! vehicle holds one heading for a time (a survey leg) the model learns them
//! as that heading's correction and loses them again on the next leg. None
//! of that shows in the innovations of a model that keeps training.
//!
//! So while it trains, a copy of the model is frozen every `PERIOD_S`, and
//! on each training sample each copy's heading is compared with the live
//! model's: their difference, averaged over the heading fusion's time
//! constant as the heading sent is, is what training since the copy was
//! frozen has changed. Its mean square over `WINDOW_S`, per period of age
//! (the copies are up to three periods old), is the error variance a model
//! frozen that long has added: an [`AgeingCurve`]. The reference does not
//! enter: both headings come from the same sample, so its error and the
//! magnetometer's noise cancel. A model that absorbs and loses its
//! reference's slow errors leg by leg differs from its copies soon and then
//! not much more; one whose hard iron drifts, more and more.
//!
//! The growth between the two oldest copies' points, per second of age, is
//! a walk's rate: the least the curve adds at any age. It is measured
//! between copies, not against the reference: the reference's own slow
//! error decorrelates from the copies as they age too, and would read as a
//! walk that an outage, with no reference in it, does not have.
//!
//! The live model smooths over its memory, so a drift slow against that
//! memory (hard iron warming over minutes) moves it, and so the curve,
//! little: what the curve cannot see, the heading fusion's hard-iron
//! stability prior covers ([`crate::estimator::fusion`]).
//!
//! A model still converging makes its copies differ from the live model
//! without anything having drifted. Training starts where readiness has
//! settled, when the model is still learning fast; so the first copy is
//! frozen a period after the first sample, not at it.

use std::collections::VecDeque;

use crate::estimator::angle;
use crate::estimator::compensator::{CompInput, Compensator};

/// Seconds between frozen copies.
const PERIOD_S: f64 = 60.0;
/// Memory of the curve, seconds of training.
const WINDOW_S: f64 = 600.0;
/// Copies kept: ages up to three periods, about as long as an outage the
/// curve is used for.
const COPIES: usize = 3;

/// The error variance a frozen model adds by an age, as measured at the
/// ages its copies have had: linear from none at age 0 through the
/// measured points (each at least the one before), and past the oldest at
/// the slope from the origin to it.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgeingCurve {
    /// (mean age s, variance rad²) per period of age, youngest first;
    /// `len` of them measured.
    points: [(f64, f64); COPIES],
    len: usize,
    /// The growth between the two oldest points, rad²/s: a walk's, at
    /// least, at every age.
    walk_rad2_s: f64,
}

impl AgeingCurve {
    /// The variance added by `age_s` seconds without training, rad².
    pub fn variance_at(&self, age_s: f64) -> f64 {
        if age_s.is_nan() || age_s <= 0.0 {
            return 0.0;
        }
        let walk = self.walk_rad2_s.max(0.0) * age_s;
        if self.len == 0 {
            return walk;
        }
        let (mut a0, mut v0) = (0.0, 0.0);
        for &(a1, v) in &self.points[..self.len] {
            let v1 = v.max(v0);
            if age_s <= a1 {
                return walk.max(v0 + (v1 - v0) * (age_s - a0) / (a1 - a0));
            }
            (a0, v0) = (a1, v1);
        }
        walk.max(v0 * age_s / a0)
    }
}

/// A frozen copy, when it was frozen, its heading on the newest sample and
/// its difference from the live model averaged over the fusion's time
/// constant, rad.
struct Copy {
    model: Box<dyn Compensator>,
    frozen_s: f64,
    heading_rad: f64,
    mean_diff_rad: f64,
}

/// The weight of a new sample in a running mean: the plain mean over the
/// first samples, then one over the last `WINDOW_S` of training.
#[derive(Debug, Clone, Copy, Default)]
struct WindowWeight {
    samples: u32,
    last_t_s: Option<f64>,
}

impl WindowWeight {
    fn next(&mut self, t_s: f64) -> f64 {
        let dt = self.last_t_s.map_or(0.0, |p| (t_s - p).max(0.0));
        self.last_t_s = Some(t_s);
        self.samples = self.samples.saturating_add(1);
        window_weight(self.samples, dt, WINDOW_S)
    }
}

/// The weight of the `samples`-th sample, `dt_s` after the one before, in
/// a running mean: the plain mean over the first samples, then an
/// exponential one over `window_s`.
pub(crate) fn window_weight(samples: u32, dt_s: f64, window_s: f64) -> f64 {
    (1.0 / f64::from(samples.max(1))).max(1.0 - (-dt_s / window_s).exp())
}

/// Running means of a period's age and squared difference.
#[derive(Debug, Clone, Copy, Default)]
struct AgeBin {
    weight: WindowWeight,
    age_s: f64,
    square_rad2: f64,
}

#[derive(Default)]
pub struct Ageing {
    /// The first sample's time: copies are frozen from a period after it.
    started_s: Option<f64>,
    /// Frozen copies, youngest first.
    copies: VecDeque<Copy>,
    last_t_s: Option<f64>,
    bins: [AgeBin; COPIES],
}

impl std::fmt::Debug for Ageing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ageing")
            .field(
                "frozen_at_s",
                &self.copies.iter().map(|c| c.frozen_s).collect::<Vec<_>>(),
            )
            .field("bins", &self.bins)
            .finish()
    }
}

impl Ageing {
    /// A training sample `x` at `t_s`, the live `model` before this
    /// sample's update; `average_s`: the heading fusion's time constant.
    pub fn on_trained(&mut self, t_s: f64, x: &CompInput, model: &dyn Compensator, average_s: f64) {
        if !t_s.is_finite() {
            return;
        }
        match self.started_s {
            Some(t0) if t_s >= t0 => {
                if t_s - t0 < PERIOD_S {
                    return;
                }
            }
            // The first sample, or time went back (a new log): start again.
            _ => {
                *self = Ageing::default();
                self.started_s = Some(t_s);
                return;
            }
        }
        match self.copies.front() {
            // Time went back (a new log): start again.
            Some(c) if t_s < c.frozen_s => *self = Ageing::default(),
            Some(c) if t_s - c.frozen_s < PERIOD_S => {}
            _ => {
                self.copies.push_front(Copy {
                    model: model.frozen(),
                    frozen_s: t_s,
                    heading_rad: f64::NAN,
                    mean_diff_rad: 0.0,
                });
                self.copies.truncate(COPIES);
            }
        }
        let dt = self.last_t_s.map_or(0.0, |p| (t_s - p).max(0.0));
        self.last_t_s = Some(t_s);
        let live = model.predict(x).heading_rad;
        let alpha = if average_s > 0.0 {
            1.0 - (-dt / average_s).exp()
        } else {
            1.0
        };
        for c in &mut self.copies {
            c.heading_rad = c.model.predict(x).heading_rad;
            let d = angle::diff(c.heading_rad, live);
            if !d.is_finite() {
                continue;
            }
            c.mean_diff_rad += alpha * (d - c.mean_diff_rad);
            let age = t_s - c.frozen_s;
            let Some(bin) = self.bins.get_mut((age / PERIOD_S) as usize) else {
                continue;
            };
            let w = bin.weight.next(t_s);
            bin.age_s += w * (age - bin.age_s);
            bin.square_rad2 += w * (c.mean_diff_rad * c.mean_diff_rad - bin.square_rad2);
        }
    }

    /// What the measurement says so far; `None` before anything was measured.
    pub fn curve(&self) -> Option<AgeingCurve> {
        let mut curve = AgeingCurve::default();
        for bin in self
            .bins
            .iter()
            .take_while(|b| b.weight.samples > 0 && b.age_s > 0.0)
        {
            curve.points[curve.len] = (bin.age_s, bin.square_rad2.max(0.0));
            curve.len += 1;
        }
        if curve.len >= 2 {
            let (a0, v0) = curve.points[curve.len - 2];
            let (a1, v1) = curve.points[curve.len - 1];
            let slope = (v1 - v0) / (a1 - a0);
            curve.walk_rad2_s = if slope.is_finite() {
                slope.max(0.0)
            } else {
                0.0
            };
        }
        (curve.len > 0).then_some(curve)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::compensator::{Estimate, ModelState, TrainOutcome};

    /// A model that has learned one offset: heading = raw + offset, trained
    /// towards each reference with a gain of 0.01 (a time constant of 10 s
    /// at 10 Hz).
    #[derive(Clone)]
    struct Offset(f64);

    impl Compensator for Offset {
        fn name(&self) -> &'static str {
            "offset"
        }
        fn predict(&self, x: &CompInput) -> Estimate {
            Estimate {
                heading_rad: angle::wrap_pi(x.raw_heading_rad + self.0),
                variance_rad2: 0.0,
            }
        }
        fn train(&mut self, x: &CompInput, reference_rad: f64) -> TrainOutcome {
            let innovation_rad = angle::diff(reference_rad, self.predict(x).heading_rad);
            self.0 += 0.01 * (angle::diff(reference_rad, x.raw_heading_rad) - self.0);
            TrainOutcome {
                innovation_rad,
                accepted: true,
            }
        }
        fn save(&self) -> ModelState {
            unreachable!("not saved in these tests")
        }
        fn frozen(&self) -> Box<dyn Compensator> {
            Box::new(self.clone())
        }
    }

    fn input(t_s: f64, heading: f64) -> CompInput {
        CompInput {
            t_s,
            raw_heading_rad: heading,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            field_body_mgauss: [200.0, 0.0, 400.0],
            current_a: None,
            declination_rad: 0.0,
            earth_field_ned_mgauss: None,
        }
    }

    /// A reference whose offset from the raw heading walks at `walk`
    /// rad/√s, white noise of 0.5° on each sample: the growth measured.
    fn measured(walk: f64) -> f64 {
        let mut model = Offset(0.0);
        let mut a = Ageing::default();
        let mut rng = crate::estimator::rng::SplitMix64::new(3);
        let mut offset = 0.0;
        for k in 0..60_000 {
            let t = k as f64 * 0.1;
            offset += walk * 0.1f64.sqrt() * rng.normal();
            let x = input(t, angle::wrap_pi(k as f64 * 0.01));
            let reference =
                angle::wrap_pi(x.raw_heading_rad + offset + 0.5f64.to_radians() * rng.normal());
            a.on_trained(t, &x, &model, 15.0);
            model.train(&x, reference);
        }
        a.curve().unwrap().variance_at(120.0) / 120.0
    }

    /// A model that learns a constant 10° offset with a time constant of
    /// 10 s (at 10 Hz), nothing drifting, the ageing measured over the first
    /// five minutes of training: what a two-minute outage would add to the
    /// error, degrees.
    fn outage_sigma_after_converging() -> f64 {
        let mut model = Offset(0.0);
        let mut a = Ageing::default();
        let truth = 10f64.to_radians();
        for k in 0..3000 {
            let t = k as f64 * 0.1;
            let x = input(t, angle::wrap_pi(k as f64 * 0.01));
            let reference = angle::wrap_pi(x.raw_heading_rad + truth);
            a.on_trained(t, &x, &model, 15.0);
            model.train(&x, reference);
        }
        a.curve().unwrap().variance_at(120.0).sqrt().to_degrees()
    }

    #[test]
    fn a_model_converging_is_not_taken_for_one_that_ages() {
        // A copy frozen at the first sample is 10° off, the next one
        // 10° · e^(−6) = 0.02°: from them the outage σ grew by 8°.
        // Frozen a period later, the copies are all nearly right.
        let sigma = outage_sigma_after_converging();
        assert!(sigma < 0.1, "{sigma}°");
    }

    /// The curve of a model that takes in its reference's slow error, a
    /// Gauss–Markov process of `sigma` rad and 20 s, nothing else drifting:
    /// variances at 30 s and at 150 s of age.
    fn absorbing(sigma: f64) -> (f64, f64) {
        let mut model = Offset(0.0);
        let mut a = Ageing::default();
        let mut rng = crate::estimator::rng::SplitMix64::new(5);
        let (mut r, phi) = (0.0, (-0.1f64 / 20.0).exp());
        for k in 0..60_000 {
            let t = k as f64 * 0.1;
            r = phi * r + sigma * (1.0 - phi * phi).sqrt() * rng.normal();
            let x = input(t, angle::wrap_pi(k as f64 * 0.01));
            let reference = angle::wrap_pi(x.raw_heading_rad + r);
            a.on_trained(t, &x, &model, 15.0);
            model.train(&x, reference);
        }
        let c = a.curve().unwrap();
        (c.variance_at(30.0), c.variance_at(150.0))
    }

    #[test]
    fn a_reference_error_taken_in_and_lost_again_is_counted_soon_and_not_without_end() {
        let sigma = 0.4f64.to_radians();
        let (soon, late) = absorbing(sigma);
        // The model's copy of the reference's error (smoothed over its 10 s
        // and the fusion's 15 s) decorrelates over about 20 s: a good part
        // of it is counted by 30 s (0.31 σ² measured), and not much more
        // later (1.25 σ² at 150 s).
        assert!(soon > 0.2 * sigma * sigma, "{soon} vs {}", sigma * sigma);
        assert!(late < 3.0 * sigma * sigma, "{late} vs {}", sigma * sigma);
        assert!(late >= soon);
    }

    #[test]
    fn the_curve_runs_from_none_through_the_points_on_at_the_oldest_slope_and_at_least_the_walk() {
        let c = AgeingCurve {
            points: [(30.0, 3.0), (90.0, 2.0), (150.0, 6.0)],
            len: 3,
            walk_rad2_s: 0.0,
        };
        assert_eq!(c.variance_at(0.0), 0.0);
        assert!((c.variance_at(15.0) - 1.5).abs() < 1e-12);
        // A point below the one before counts as that one.
        assert!((c.variance_at(60.0) - 3.0).abs() < 1e-12);
        assert!((c.variance_at(120.0) - 4.5).abs() < 1e-12);
        assert!((c.variance_at(300.0) - 12.0).abs() < 1e-12);
        assert_eq!(AgeingCurve::default().variance_at(100.0), 0.0);
        // The oldest points' growth is the least at every age.
        let walked = AgeingCurve {
            walk_rad2_s: 0.1,
            ..c
        };
        assert!((walked.variance_at(15.0) - 1.5).abs() < 1e-12);
        assert!((walked.variance_at(300.0) - 30.0).abs() < 1e-12);
    }

    #[test]
    fn the_growth_of_a_walk_is_measured_and_white_noise_cancels() {
        let walk = 0.05f64.to_radians(); // rad/√s: 0.55° after two minutes
        let g = measured(walk);
        assert!(
            (g / (walk * walk) - 1.0).abs() < 0.5,
            "{} against {}",
            g,
            walk * walk
        );
        assert!(measured(0.0) < 0.2 * walk * walk, "{}", measured(0.0));
    }
}
