//! How fast a model's error grows once training stops, measured.
//!
//! During an outage the model is frozen while the world it learned goes on
//! changing: hard iron drifts with temperature, a payload is switched on,
//! and a model that was still converging is worse than it would have become.
//! None of that shows in the innovations of a model that keeps training.
//! So while it trains, a copy of the model is frozen every `PERIOD_S`, and
//! the copies one to two and two to three periods old are scored on the
//! same samples against the same reference. The growth rate of the error's
//! variance with age is the mean over `WINDOW_S` of
//! `(e_older² − e_younger²) / (age_older − age_younger)`. The sample's
//! noise, the reference's own error, and what the live model has learned
//! from the last seconds are the same for both copies and cancel; what is
//! left is what one more period without training costs (a random walk's
//! variance grows linearly with time, and so does this estimate's use).
//!
//! A model still converging makes its older copy worse than the younger one
//! without anything having drifted. Training starts where readiness has
//! settled, when the model is still learning fast; so the first copy is
//! frozen a period after the first sample, not at it.

use std::collections::VecDeque;

use crate::estimator::angle;
use crate::estimator::compensator::{CompInput, Compensator};

/// Seconds between frozen copies.
const PERIOD_S: f64 = 60.0;
/// Memory of the growth rate, seconds of training.
const WINDOW_S: f64 = 600.0;
/// Copies kept: the youngest (not scored yet) and the two scored.
const COPIES: usize = 3;

#[derive(Default)]
pub struct Ageing {
    /// The first sample's time: copies are frozen from a period after it.
    started_s: Option<f64>,
    /// Frozen copies and when they were frozen, youngest first.
    copies: VecDeque<(Box<dyn Compensator>, f64)>,
    last_t_s: Option<f64>,
    samples: u32,
    /// Growth of the error variance with age, rad²/s (may be negative until clamped).
    rate_rad2_s: f64,
}

impl std::fmt::Debug for Ageing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ageing")
            .field(
                "frozen_at_s",
                &self.copies.iter().map(|c| c.1).collect::<Vec<_>>(),
            )
            .field("samples", &self.samples)
            .field("rate_rad2_s", &self.rate_rad2_s)
            .finish()
    }
}

impl Ageing {
    /// A training sample `x` at `t_s` with its `reference`, the live `model`
    /// before this sample's update.
    pub fn on_trained(
        &mut self,
        t_s: f64,
        x: &CompInput,
        reference_rad: f64,
        model: &dyn Compensator,
    ) {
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
            Some(&(_, youngest)) if t_s < youngest => *self = Ageing::default(),
            Some(&(_, youngest)) if t_s - youngest < PERIOD_S => {}
            _ => {
                self.copies.push_front((model.frozen(), t_s));
                self.copies.truncate(COPIES);
            }
        }
        if self.copies.len() < COPIES {
            return;
        }
        let (older, t_older) = &self.copies[2];
        let (younger, t_younger) = &self.copies[1];
        let error = |m: &dyn Compensator| angle::diff(m.predict(x).heading_rad, reference_rad);
        let (e_older, e_younger) = (error(older.as_ref()), error(younger.as_ref()));
        let g = (e_older * e_older - e_younger * e_younger) / (t_younger - t_older);
        if !g.is_finite() {
            return;
        }
        let dt = self.last_t_s.map_or(0.0, |p| (t_s - p).max(0.0));
        self.last_t_s = Some(t_s);
        self.samples = self.samples.saturating_add(1);
        let w = (1.0 / f64::from(self.samples)).max(1.0 - (-dt / WINDOW_S).exp());
        self.rate_rad2_s += w * (g - self.rate_rad2_s);
    }

    /// The measured growth of the error variance, rad² per second of age;
    /// `None` before anything was measured.
    pub fn rate_rad2_s(&self) -> Option<f64> {
        (self.samples > 0).then_some(self.rate_rad2_s.max(0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::compensator::{Estimate, ModelState, TrainOutcome};

    /// A model that has learned one offset: heading = raw + offset, trained
    /// to the last reference at once.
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
            self.0 = angle::diff(reference_rad, x.raw_heading_rad);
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
            a.on_trained(t, &x, reference, &model);
            model.train(&x, reference);
        }
        a.rate_rad2_s().unwrap()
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
            a.on_trained(t, &x, reference, &model);
            model.0 += 0.01 * (truth - model.0);
        }
        (a.rate_rad2_s().unwrap() * 120.0).sqrt().to_degrees()
    }

    #[test]
    fn a_model_converging_is_not_taken_for_one_that_ages() {
        // A copy frozen at the first sample is 10° off, the next one
        // 10° · e^(−6) = 0.02°: from them the outage σ grew by 8°.
        // Frozen a period later, the copies are all nearly right.
        let sigma = outage_sigma_after_converging();
        assert!(sigma < 0.1, "{sigma}°");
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
