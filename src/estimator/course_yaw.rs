//! GPS course over ground as a yaw reference for ground vehicles.
//!
//! A wheeled vehicle driving straight, fast enough for the receiver's course to be sharp,
//! points where it goes, to within a small crab angle. That owes nothing to the compass.
//! It is offered only when the vehicle has been going straight for a while (small yaw rate
//! from the gyro, a course that holds), and its variance is the course noise σ_v/v plus a
//! crab allowance plus what the GPS latency can hide at the remaining yaw rate.
//!
//! Not for aircraft or boats: wind and current make course and heading differ.
//!
//! Reversing is not detected from the motion; instead every course is checked against a
//! reference yaw the caller already has (ATTITUDE, or the GSF yaw). A course that points
//! more than `max_reference_disagreement_rad` away from it, such as one while reversing, is
//! refused, so the reference only has to be right to within that, not accurate.

use std::collections::VecDeque;

use crate::estimator::angle::diff;
use crate::estimator::gsf_yaw::YawEstimate;
use crate::estimator::heading;

#[derive(Debug, Clone, PartialEq)]
pub struct CourseYawConfig {
    /// Below this ground speed the course is too noisy and the crab too uncertain.
    pub min_speed_m_s: f64,
    /// |ψ̇| must stay below this over the whole window.
    pub max_yaw_rate_rad_s: f64,
    /// How long the vehicle must have gone straight.
    pub window_s: f64,
    /// σ of the angle between heading and track while driving straight: tyre slip,
    /// alignment, GPS antenna lever arm on slopes.
    pub crab_sigma_rad: f64,
    /// GPS speed accuracy used when the receiver reports none.
    pub default_speed_accuracy_m_s: f64,
    /// Floor under a reported speed accuracy: receivers are optimistic.
    pub min_speed_accuracy_m_s: f64,
    /// GPS velocity latency against the IMU clock; the yaw turned in that time is allowed for.
    pub gps_latency_s: f64,
    /// Largest gap between yaw-rate samples that still counts as watching the vehicle.
    pub max_yaw_rate_gap_s: f64,
    /// A course further than this from the caller's reference yaw is never used.
    pub max_reference_disagreement_rad: f64,
    /// A course step larger than this many σ (beyond what the yaw-rate limit allows) is not
    /// straight driving.
    pub course_step_sigmas: f64,
}

impl Default for CourseYawConfig {
    fn default() -> Self {
        Self {
            min_speed_m_s: 3.0,
            max_yaw_rate_rad_s: 3_f64.to_radians(),
            window_s: 1.0,
            crab_sigma_rad: 1_f64.to_radians(),
            default_speed_accuracy_m_s: 0.3,
            min_speed_accuracy_m_s: 0.1,
            gps_latency_s: 0.2,
            max_yaw_rate_gap_s: 0.25,
            max_reference_disagreement_rad: 90_f64.to_radians(),
            course_step_sigmas: 3.0,
        }
    }
}

/// One GPS velocity as GPS_RAW_INT carries it, in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CourseSample {
    pub speed_m_s: f64,
    /// Course over ground, clockwise from north.
    pub course_rad: f64,
    /// 1σ speed accuracy (GPS_RAW_INT `vel_acc`) when the receiver reports it.
    pub speed_accuracy_m_s: Option<f64>,
}

/// Why a course was not offered as yaw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CourseRejection {
    /// A non-finite value, a negative speed, or time running backwards.
    InvalidInput,
    TooSlow,
    /// Not enough yaw-rate samples over the window to know the vehicle went straight.
    NoYawRateHistory,
    Turning,
    /// Not yet a window's worth of fast courses, or one of them stepped away.
    CourseUnsteady,
    /// More than `max_reference_disagreement_rad` from the reference: reversing, or a bad
    /// reference. Either way the course is not the heading.
    DisagreesWithReference,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CourseCounters {
    pub accepted: u64,
    pub invalid: u64,
    pub too_slow: u64,
    pub no_yaw_rate_history: u64,
    pub turning: u64,
    pub unsteady: u64,
    pub disagrees_with_reference: u64,
}

#[derive(Debug, Clone, Copy)]
struct CourseEntry {
    time_s: f64,
    course_rad: f64,
    variance_rad2: f64,
}

#[derive(Debug, Clone)]
pub struct CourseYaw {
    config: CourseYawConfig,
    /// (time, |ψ̇|), the last two windows' worth.
    yaw_rates: VecDeque<(f64, f64)>,
    /// Fast, valid courses since the vehicle last went slow, the last two windows' worth.
    courses: VecDeque<CourseEntry>,
    counters: CourseCounters,
}

impl Default for CourseYaw {
    fn default() -> Self {
        Self::new(CourseYawConfig::default())
    }
}

/// Earth-frame yaw rate from body FRD rates (see
/// [`heading::euler_yaw_rate_rad_s`]); `None` beyond about ±80° pitch.
pub fn earth_yaw_rate_rad_s(gyro_rad_s: [f64; 3], roll_rad: f64, pitch_rad: f64) -> Option<f64> {
    heading::euler_yaw_rate_rad_s(gyro_rad_s[1], gyro_rad_s[2], roll_rad, pitch_rad, 0.17)
}

impl CourseYaw {
    pub fn new(config: CourseYawConfig) -> Self {
        Self {
            config,
            yaw_rates: VecDeque::new(),
            courses: VecDeque::new(),
            counters: CourseCounters::default(),
        }
    }

    pub fn counters(&self) -> CourseCounters {
        self.counters
    }

    pub fn reset(&mut self) {
        self.yaw_rates.clear();
        self.courses.clear();
    }

    /// Records the earth-frame yaw rate at `time_s` (same clock as the GPS samples).
    /// Non-finite samples and time running backwards break the history.
    pub fn push_yaw_rate(&mut self, time_s: f64, yaw_rate_rad_s: f64) {
        let backwards = self.yaw_rates.back().is_some_and(|(t, _)| time_s < *t);
        if !(time_s.is_finite() && yaw_rate_rad_s.is_finite()) || backwards {
            self.yaw_rates.clear();
            return;
        }
        self.yaw_rates.push_back((time_s, yaw_rate_rad_s.abs()));
        let keep_from = time_s - 2.0 * self.config.window_s;
        while self.yaw_rates.front().is_some_and(|(t, _)| *t < keep_from) {
            self.yaw_rates.pop_front();
        }
    }

    /// Judges one GPS velocity. `reference_yaw_rad` is the caller's current yaw, needed only
    /// to within `max_reference_disagreement_rad`.
    ///
    /// # Errors
    /// The reason the course cannot stand for the yaw at this instant.
    pub fn update(
        &mut self,
        time_s: f64,
        sample: CourseSample,
        reference_yaw_rad: f64,
    ) -> Result<YawEstimate, CourseRejection> {
        let verdict = self.judge(time_s, sample, reference_yaw_rad);
        let c = &mut self.counters;
        match verdict {
            Ok(_) => c.accepted += 1,
            Err(CourseRejection::InvalidInput) => c.invalid += 1,
            Err(CourseRejection::TooSlow) => c.too_slow += 1,
            Err(CourseRejection::NoYawRateHistory) => c.no_yaw_rate_history += 1,
            Err(CourseRejection::Turning) => c.turning += 1,
            Err(CourseRejection::CourseUnsteady) => c.unsteady += 1,
            Err(CourseRejection::DisagreesWithReference) => c.disagrees_with_reference += 1,
        }
        verdict
    }

    fn judge(
        &mut self,
        time_s: f64,
        sample: CourseSample,
        reference_yaw_rad: f64,
    ) -> Result<YawEstimate, CourseRejection> {
        let cfg = &self.config;
        let backwards = self.courses.back().is_some_and(|e| time_s < e.time_s);
        let finite = time_s.is_finite()
            && sample.speed_m_s.is_finite()
            && sample.speed_m_s >= 0.0
            && sample.course_rad.is_finite()
            && reference_yaw_rad.is_finite();
        if !finite || backwards {
            self.courses.clear();
            return Err(CourseRejection::InvalidInput);
        }
        if sample.speed_m_s < cfg.min_speed_m_s {
            self.courses.clear();
            return Err(CourseRejection::TooSlow);
        }

        let speed_accuracy_m_s = match sample.speed_accuracy_m_s {
            Some(a) if a.is_finite() && a > 0.0 => a.max(cfg.min_speed_accuracy_m_s),
            _ => cfg.default_speed_accuracy_m_s,
        };
        let noise_var = (speed_accuracy_m_s / sample.speed_m_s).powi(2);
        let entry = CourseEntry {
            time_s,
            course_rad: sample.course_rad,
            variance_rad2: noise_var,
        };
        self.courses.push_back(entry);
        let keep_from = time_s - 2.0 * cfg.window_s;
        while self.courses.front().is_some_and(|e| e.time_s < keep_from) {
            self.courses.pop_front();
        }

        let window_start = time_s - cfg.window_s;
        let max_rate = self
            .max_yaw_rate_over(window_start, time_s)
            .ok_or(CourseRejection::NoYawRateHistory)?;
        if max_rate > cfg.max_yaw_rate_rad_s {
            return Err(CourseRejection::Turning);
        }

        // A window's worth of fast courses, none of them further from this one than the
        // noise and the allowed turn rate explain. The 0.9 allows for GPS timing jitter.
        let covered = self
            .courses
            .front()
            .is_some_and(|e| e.time_s <= time_s - 0.9 * cfg.window_s);
        let steady = self
            .courses
            .iter()
            .filter(|e| e.time_s >= window_start - 0.1 * cfg.window_s)
            .all(|e| {
                let allowed = cfg.course_step_sigmas * (e.variance_rad2 + noise_var).sqrt()
                    + cfg.max_yaw_rate_rad_s * (time_s - e.time_s);
                diff(e.course_rad, sample.course_rad).abs() <= allowed
            });
        if !(covered && steady) {
            return Err(CourseRejection::CourseUnsteady);
        }

        if diff(sample.course_rad, reference_yaw_rad).abs() > cfg.max_reference_disagreement_rad {
            return Err(CourseRejection::DisagreesWithReference);
        }

        let latency_var = (max_rate * cfg.gps_latency_s).powi(2);
        Ok(YawEstimate {
            yaw_rad: crate::estimator::angle::wrap_pi(sample.course_rad),
            variance_rad2: noise_var + cfg.crab_sigma_rad.powi(2) + latency_var,
        })
    }

    /// Largest |ψ̇| over [from, to], or `None` when the samples do not cover it without a
    /// gap. Samples are in time order: `push_yaw_rate` clears the history otherwise.
    fn max_yaw_rate_over(&self, from_s: f64, to_s: f64) -> Option<f64> {
        let gap = self.config.max_yaw_rate_gap_s;
        let mut in_window = self
            .yaw_rates
            .iter()
            .filter(|(t, _)| *t >= from_s - gap && *t <= to_s + gap);
        let &(first_s, first_rate) = in_window.next()?;
        let (mut last_s, mut max_rate) = (first_s, first_rate);
        for &(t, rate) in in_window {
            if t - last_s > gap {
                return None;
            }
            last_s = t;
            max_rate = max_rate.max(rate);
        }
        (first_s <= from_s + gap && last_s >= to_s - gap).then_some(max_rate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GPS_DT: f64 = 0.2;
    const IMU_DT: f64 = 0.04;

    fn drive(
        course: &mut CourseYaw,
        from_s: f64,
        to_s: f64,
        yaw_rate: f64,
        speed: f64,
        course_rad: impl Fn(f64) -> f64,
        reference: f64,
    ) -> Vec<Result<YawEstimate, CourseRejection>> {
        let mut out = Vec::new();
        let mut t = from_s;
        let mut next_gps = from_s;
        while t <= to_s + 1e-9 {
            course.push_yaw_rate(t, yaw_rate);
            if t + 1e-9 >= next_gps {
                let sample = CourseSample {
                    speed_m_s: speed,
                    course_rad: course_rad(t),
                    speed_accuracy_m_s: Some(0.2),
                };
                out.push(course.update(t, sample, reference));
                next_gps += GPS_DT;
            }
            t += IMU_DT;
        }
        out
    }

    #[test]
    fn given_straight_fast_driving_when_a_window_has_passed_then_course_is_the_yaw() {
        let mut c = CourseYaw::default();
        let heading = 179.5_f64.to_radians();
        let out = drive(
            &mut c,
            0.0,
            3.0,
            0.0,
            10.0,
            |_| heading,
            170_f64.to_radians(),
        );
        assert!(out[0].is_err());
        let last = out.last().unwrap().expect("accepted");
        assert!(diff(last.yaw_rad, heading).abs() < 1e-12);
        // (0.2/10)² + (1°)²: σ ≈ 1.53°
        assert!(
            (last.sigma_rad().to_degrees() - 1.526).abs() < 0.01,
            "{}",
            last.sigma_rad().to_degrees()
        );
        assert!(c.counters().accepted >= 9);
    }

    #[test]
    fn given_a_turn_when_judged_then_the_course_is_refused() {
        let mut c = CourseYaw::default();
        let out = drive(
            &mut c,
            0.0,
            3.0,
            10_f64.to_radians(),
            10.0,
            |t| t * 10_f64.to_radians(),
            0.0,
        );
        assert!(out.iter().all(|r| matches!(
            r,
            Err(CourseRejection::Turning) | Err(CourseRejection::NoYawRateHistory)
        )));
        assert!(c.counters().turning > 10);
    }

    #[test]
    fn given_slow_driving_when_judged_then_the_course_is_refused() {
        let mut c = CourseYaw::default();
        let out = drive(&mut c, 0.0, 3.0, 0.0, 2.0, |_| 1.0, 1.0);
        assert!(out.iter().all(|r| *r == Err(CourseRejection::TooSlow)));
    }

    #[test]
    fn given_reversing_when_the_course_is_opposite_the_reference_then_it_is_never_yaw() {
        let mut c = CourseYaw::default();
        let heading = 30_f64.to_radians();
        let out = drive(
            &mut c,
            0.0,
            5.0,
            0.0,
            4.0,
            |_| heading + std::f64::consts::PI,
            heading + 0.2,
        );
        assert!(out.iter().all(|r| r.is_err()));
        assert!(c.counters().disagrees_with_reference > 15);
    }

    #[test]
    fn given_a_course_step_when_judged_then_it_is_unsteady() {
        let mut c = CourseYaw::default();
        let out = drive(
            &mut c,
            0.0,
            3.0,
            0.0,
            10.0,
            |t| if t > 2.5 { 0.3 } else { 0.0 },
            0.0,
        );
        assert!(out[8].is_ok());
        assert_eq!(*out.last().unwrap(), Err(CourseRejection::CourseUnsteady));
    }

    #[test]
    fn given_missing_or_bad_yaw_rates_when_judged_then_there_is_no_history() {
        let mut c = CourseYaw::default();
        let sample = CourseSample {
            speed_m_s: 10.0,
            course_rad: 0.0,
            speed_accuracy_m_s: None,
        };
        for i in 0..20 {
            let t = f64::from(i) * GPS_DT;
            assert_eq!(
                c.update(t, sample, 0.0),
                Err(CourseRejection::NoYawRateHistory)
            );
        }
        c.push_yaw_rate(5.0, 0.0);
        c.push_yaw_rate(5.04, f64::NAN);
        c.push_yaw_rate(5.08, 0.0);
        assert_eq!(
            c.update(5.08, sample, 0.0),
            Err(CourseRejection::NoYawRateHistory)
        );
        assert_eq!(
            c.update(5.0, sample, 0.0),
            Err(CourseRejection::InvalidInput)
        );
        let nan = CourseSample {
            speed_m_s: f64::NAN,
            ..sample
        };
        assert_eq!(c.update(6.0, nan, 0.0), Err(CourseRejection::InvalidInput));
        assert_eq!(
            c.update(6.2, sample, f64::NAN),
            Err(CourseRejection::InvalidInput)
        );
    }

    #[test]
    fn given_body_rates_when_banked_then_earth_yaw_rate_combines_q_and_r() {
        let roll = 30_f64.to_radians();
        let rate =
            earth_yaw_rate_rad_s([0.0, 0.5 * roll.sin(), 0.5 * roll.cos()], roll, 0.0).unwrap();
        assert!((rate - 0.5).abs() < 1e-12);
        assert!(earth_yaw_rate_rad_s([0.0, 0.0, 1.0], 0.0, 89_f64.to_radians()).is_none());
        assert!(earth_yaw_rate_rad_s([0.0, f64::NAN, 1.0], 0.0, 0.0).is_none());
    }
}
