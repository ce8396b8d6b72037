//! A ground vehicle's yaw from its GPS track: course over ground, turns included.
//!
//! A wheeled vehicle moves where it points, except for what its geometry and
//! the receiver add while it turns. At the antenna, `L` metres ahead of the
//! point that does not slip sideways (the rear axle of a car, the centre of a
//! skid-steered rover), the track leads the heading by `atan(ω L / v)`; and
//! the receiver's velocity is `δ` seconds older than the gyro's, so its course
//! lags by `ω δ`. Both are learned here, with the gyro's yaw-rate bias, in a
//! four-state Kalman filter over GPS samples:
//!
//! ```text
//! x = [ψ, b, L, δ]          ψ: yaw at the last gyro sample, b: yaw-rate bias
//! ψ ← ψ + ∫ψ̇ dt − b Δt      (the gyro between two GPS samples)
//! course = ψ + atan(ω L / v) − ω δ + noise
//! ```
//!
//! The course noise is the receiver's speed accuracy over the speed plus a
//! tyre-crab allowance. With gentle driving the acceleration says little about
//! yaw (the EKF-GSF's weakness there) while the course says as much at
//! 16°/s as driving straight. The variance offered adds a fixed allowance for
//! what no track shows: the flight controller's mounting against the wheels.
//!
//! Not for aircraft or boats: wind and current make course and heading differ.
//!
//! Reversing is not detected from the motion: a course more than
//! `max_reference_disagreement_rad` from the caller's reference yaw (ATTITUDE
//! will do), or from our own yaw once it is known, is not used.

use std::collections::VecDeque;

use nalgebra::{SMatrix, SVector};

use crate::estimator::angle::{diff, wrap_pi};
use crate::estimator::gsf_yaw::YawEstimate;
use crate::estimator::heading;

type Vector4 = SVector<f64, 4>;
type Matrix4 = SMatrix<f64, 4, 4>;

const PSI: usize = 0;
const BIAS: usize = 1;
const LEVER: usize = 2;
const DELAY: usize = 3;

#[derive(Debug, Clone, PartialEq)]
pub struct CourseYawConfig {
    /// Below this ground speed the course is too noisy to use.
    pub min_speed_m_s: f64,
    /// GPS speed accuracy used when the receiver reports none.
    pub default_speed_accuracy_m_s: f64,
    /// Floor under a reported speed accuracy: receivers are optimistic.
    pub min_speed_accuracy_m_s: f64,
    /// σ of the angle between track and heading beyond the lever arm and the
    /// lag, per sample: tyre slip, the road's camber.
    pub crab_sigma_rad: f64,
    /// σ of the fixed angle between the flight controller and the wheels,
    /// added to the variance offered.
    pub mounting_sigma_rad: f64,
    /// Random walk of the yaw between GPS samples beyond the bias: gyro noise
    /// and scale, rad/√s.
    pub yaw_walk_rad_sqrt_s: f64,
    /// Prior σ of the gyro's yaw-rate bias, rad/s, and its random walk, rad/s/√s.
    pub bias_sigma_rad_s: f64,
    pub bias_walk_rad_s_sqrt_s: f64,
    /// Prior σ of the antenna's distance ahead of the point that does not slip.
    pub lever_sigma_m: f64,
    /// Prior of the GPS velocity's lag behind the gyro, and its σ.
    pub delay_prior_s: f64,
    pub delay_sigma_s: f64,
    /// Largest gap between yaw-rate samples the yaw is carried over.
    pub max_yaw_rate_gap_s: f64,
    /// The yaw rate at a GPS sample is the mean over this long before it.
    pub rate_window_s: f64,
    /// A course further than this from the reference (or our yaw) is never used.
    pub max_reference_disagreement_rad: f64,
    /// Innovations beyond this many σ are refused.
    pub gate_sigmas: f64,
    /// After this many refused courses in a row the yaw starts again from the course.
    pub max_consecutive_rejections: u32,
}

impl Default for CourseYawConfig {
    fn default() -> Self {
        Self {
            min_speed_m_s: 1.0,
            default_speed_accuracy_m_s: 0.3,
            min_speed_accuracy_m_s: 0.1,
            crab_sigma_rad: 0.5_f64.to_radians(),
            mounting_sigma_rad: 0.5_f64.to_radians(),
            yaw_walk_rad_sqrt_s: 2e-3,
            bias_sigma_rad_s: 0.01,
            bias_walk_rad_s_sqrt_s: 5e-4,
            lever_sigma_m: 1.0,
            delay_prior_s: 0.05,
            delay_sigma_s: 0.15,
            max_yaw_rate_gap_s: 0.25,
            rate_window_s: 0.2,
            max_reference_disagreement_rad: 90_f64.to_radians(),
            gate_sigmas: 4.0,
            max_consecutive_rejections: 10,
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

/// Why a course was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CourseRejection {
    /// A non-finite value, a negative speed, or time running backwards.
    InvalidInput,
    TooSlow,
    /// No yaw-rate samples just before the course, or a gap in them.
    NoYawRateHistory,
    /// More than `max_reference_disagreement_rad` from the reference or our
    /// yaw: reversing, or a bad reference. Either way the course is not the heading.
    DisagreesWithReference,
    /// Beyond the innovation gate.
    Gated,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CourseCounters {
    pub accepted: u64,
    pub invalid: u64,
    pub too_slow: u64,
    pub no_yaw_rate_history: u64,
    pub disagrees_with_reference: u64,
    pub gated: u64,
    /// Times the yaw started again from a course.
    pub restarts: u64,
}

/// What the lever arm and the lag were learned to be, with their σ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackGeometry {
    pub lever_m: f64,
    pub lever_sigma_m: f64,
    pub delay_s: f64,
    pub delay_sigma_s: f64,
    pub yaw_rate_bias_rad_s: f64,
}

#[derive(Debug, Clone)]
pub struct CourseYaw {
    config: CourseYawConfig,
    /// (time, ψ̇) over the last rate window and a gap.
    yaw_rates: VecDeque<(f64, f64)>,
    /// ∫ψ̇ dt and the time it covers since the last GPS sample.
    pending_turn_rad: f64,
    pending_s: f64,
    /// The gyro broke off since the last GPS sample: ψ cannot be carried.
    carry_broken: bool,
    x: Vector4,
    p: Matrix4,
    /// ψ means something (the other states always do, from their priors).
    yaw_known: bool,
    last_gps_s: Option<f64>,
    /// The time ψ is the yaw at: the last gyro sample before the last GPS sample.
    yaw_time_s: Option<f64>,
    rejections_in_a_row: u32,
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
        let mut c = Self {
            x: Vector4::zeros(),
            p: Matrix4::zeros(),
            config,
            yaw_rates: VecDeque::new(),
            pending_turn_rad: 0.0,
            pending_s: 0.0,
            carry_broken: false,
            yaw_known: false,
            last_gps_s: None,
            yaw_time_s: None,
            rejections_in_a_row: 0,
            counters: CourseCounters::default(),
        };
        c.reset();
        c
    }

    pub fn counters(&self) -> CourseCounters {
        self.counters
    }

    /// Forgets everything learned, the lever arm and the lag included.
    pub fn reset(&mut self) {
        let c = &self.config;
        self.x = Vector4::new(0.0, 0.0, 0.0, c.delay_prior_s);
        self.p = Matrix4::from_diagonal(&Vector4::new(
            0.0,
            c.bias_sigma_rad_s.powi(2),
            c.lever_sigma_m.powi(2),
            c.delay_sigma_s.powi(2),
        ));
        self.yaw_known = false;
        self.yaw_rates.clear();
        self.pending_turn_rad = 0.0;
        self.pending_s = 0.0;
        self.carry_broken = false;
        self.last_gps_s = None;
        self.yaw_time_s = None;
        self.rejections_in_a_row = 0;
    }

    /// The yaw at the last gyro sample before the last GPS sample used, with
    /// the mounting allowance in its variance.
    pub fn yaw(&self) -> Option<YawEstimate> {
        self.yaw_known.then(|| YawEstimate {
            yaw_rad: wrap_pi(self.x[PSI]),
            variance_rad2: self.p[(PSI, PSI)] + self.config.mounting_sigma_rad.powi(2),
        })
    }

    /// The time [`CourseYaw::yaw`] is the yaw at.
    pub fn yaw_time_s(&self) -> Option<f64> {
        self.yaw_time_s.filter(|_| self.yaw_known)
    }

    pub fn geometry(&self) -> TrackGeometry {
        TrackGeometry {
            lever_m: self.x[LEVER],
            lever_sigma_m: self.p[(LEVER, LEVER)].max(0.0).sqrt(),
            delay_s: self.x[DELAY],
            delay_sigma_s: self.p[(DELAY, DELAY)].max(0.0).sqrt(),
            yaw_rate_bias_rad_s: self.x[BIAS],
        }
    }

    /// Records the earth-frame yaw rate at `time_s` (same clock as the GPS
    /// samples). A non-finite sample, time running backwards or a gap breaks
    /// the carry of the yaw.
    pub fn push_yaw_rate(&mut self, time_s: f64, yaw_rate_rad_s: f64) {
        let last = self.yaw_rates.back().copied();
        let usable = time_s.is_finite()
            && yaw_rate_rad_s.is_finite()
            && last.is_none_or(|(t, _)| time_s > t);
        if !usable {
            self.yaw_rates.clear();
            self.carry_broken = true;
            return;
        }
        match last {
            Some((t0, r0)) if time_s - t0 <= self.config.max_yaw_rate_gap_s => {
                let dt = time_s - t0;
                self.pending_turn_rad += 0.5 * (r0 + yaw_rate_rad_s) * dt;
                self.pending_s += dt;
            }
            Some(_) => self.carry_broken = true,
            None => {}
        }
        self.yaw_rates.push_back((time_s, yaw_rate_rad_s));
        let keep_from = time_s - self.config.rate_window_s - self.config.max_yaw_rate_gap_s;
        while self.yaw_rates.len() > 2
            && self.yaw_rates.front().is_some_and(|(t, _)| *t < keep_from)
        {
            self.yaw_rates.pop_front();
        }
    }

    /// Uses one GPS velocity. `reference_yaw_rad` is a yaw right to within
    /// `max_reference_disagreement_rad`, against which reversing is told.
    ///
    /// # Errors
    /// Why the course was not used (the yaw is still carried by the gyro).
    pub fn update(
        &mut self,
        time_s: f64,
        sample: CourseSample,
        reference_yaw_rad: f64,
    ) -> Result<(), CourseRejection> {
        let verdict = self.judge(time_s, sample, reference_yaw_rad);
        let c = &mut self.counters;
        match verdict {
            Ok(()) => c.accepted += 1,
            Err(CourseRejection::InvalidInput) => c.invalid += 1,
            Err(CourseRejection::TooSlow) => c.too_slow += 1,
            Err(CourseRejection::NoYawRateHistory) => c.no_yaw_rate_history += 1,
            Err(CourseRejection::DisagreesWithReference) => c.disagrees_with_reference += 1,
            Err(CourseRejection::Gated) => c.gated += 1,
        }
        verdict
    }

    fn judge(
        &mut self,
        time_s: f64,
        sample: CourseSample,
        reference_yaw_rad: f64,
    ) -> Result<(), CourseRejection> {
        let backwards = self.last_gps_s.is_some_and(|t| time_s <= t);
        let finite = time_s.is_finite()
            && sample.speed_m_s.is_finite()
            && sample.speed_m_s >= 0.0
            && sample.course_rad.is_finite()
            && reference_yaw_rad.is_finite();
        if !finite || backwards {
            return Err(CourseRejection::InvalidInput);
        }
        self.last_gps_s = Some(time_s);
        self.predict();
        self.yaw_time_s = self.yaw_rates.back().map(|r| r.0);

        let cfg = &self.config;
        if sample.speed_m_s < cfg.min_speed_m_s {
            return Err(CourseRejection::TooSlow);
        }
        let rate = self
            .mean_yaw_rate(time_s)
            .ok_or(CourseRejection::NoYawRateHistory)?;
        let against = if self.yaw_known {
            self.x[PSI]
        } else {
            reference_yaw_rad
        };
        if diff(sample.course_rad, reference_yaw_rad).abs() > cfg.max_reference_disagreement_rad
            || diff(sample.course_rad, against).abs() > cfg.max_reference_disagreement_rad
        {
            return Err(CourseRejection::DisagreesWithReference);
        }

        let accuracy = match sample.speed_accuracy_m_s {
            Some(a) if a.is_finite() && a > 0.0 => a.max(cfg.min_speed_accuracy_m_s),
            _ => cfg.default_speed_accuracy_m_s,
        };
        let r = (accuracy / sample.speed_m_s).powi(2) + cfg.crab_sigma_rad.powi(2);
        let v = sample.speed_m_s;
        let ratio = rate * self.x[LEVER] / v;
        let lead = ratio.atan() - rate * self.x[DELAY];
        // ∂course/∂x
        let h = Vector4::new(1.0, 0.0, (rate / v) / (1.0 + ratio * ratio), -rate);

        if !self.yaw_known {
            self.start_from(sample.course_rad - lead, &h, r);
            return Ok(());
        }
        let innovation = diff(sample.course_rad, self.x[PSI] + lead);
        let ph = self.p * h;
        let s = h.dot(&ph) + r;
        if !(s.is_finite() && s > 0.0) {
            return Err(CourseRejection::InvalidInput);
        }
        if innovation * innovation > cfg.gate_sigmas.powi(2) * s {
            self.rejections_in_a_row += 1;
            if self.rejections_in_a_row >= cfg.max_consecutive_rejections {
                self.start_from(sample.course_rad - lead, &h, r);
                self.counters.restarts += 1;
            }
            return Err(CourseRejection::Gated);
        }
        self.rejections_in_a_row = 0;
        let k = ph / s;
        self.x += k * innovation;
        self.x[PSI] = wrap_pi(self.x[PSI]);
        // Joseph form: P = (I − K H) P (I − K H)ᵀ + K R Kᵀ.
        let i_kh = Matrix4::identity() - k * h.transpose();
        self.p = i_kh * self.p * i_kh.transpose() + k * k.transpose() * r;
        self.p = 0.5 * (self.p + self.p.transpose());
        for i in 0..4 {
            self.p[(i, i)] = self.p[(i, i)].max(1e-12);
        }
        Ok(())
    }

    /// Carries ψ over the gyro's turn since the last GPS sample.
    fn predict(&mut self) {
        let (turn, dt) = (self.pending_turn_rad, self.pending_s);
        self.pending_turn_rad = 0.0;
        self.pending_s = 0.0;
        if std::mem::take(&mut self.carry_broken) {
            self.forget_yaw();
            return;
        }
        if !self.yaw_known {
            return;
        }
        let cfg = &self.config;
        // ψ ← ψ + turn − b dt
        let mut f = Matrix4::identity();
        f[(PSI, BIAS)] = -dt;
        self.x[PSI] = wrap_pi(self.x[PSI] + turn - self.x[BIAS] * dt);
        let q = Matrix4::from_diagonal(&Vector4::new(
            cfg.yaw_walk_rad_sqrt_s.powi(2) * dt,
            cfg.bias_walk_rad_s_sqrt_s.powi(2) * dt,
            0.0,
            0.0,
        ));
        self.p = f * self.p * f.transpose() + q;
    }

    /// ψ from a course alone: `ψ = course − lead(x)`, so its variance is the
    /// course's plus what the other states' uncertainty puts in the lead,
    /// and it is correlated with them.
    fn start_from(&mut self, yaw_rad: f64, h: &Vector4, r: f64) {
        self.forget_yaw();
        self.x[PSI] = wrap_pi(yaw_rad);
        let mut g = -*h;
        g[PSI] = 0.0;
        let pg = self.p * g;
        self.p[(PSI, PSI)] = g.dot(&pg) + r;
        for i in 1..4 {
            self.p[(PSI, i)] = pg[i];
            self.p[(i, PSI)] = pg[i];
        }
        self.yaw_known = true;
        self.rejections_in_a_row = 0;
    }

    fn forget_yaw(&mut self) {
        self.yaw_known = false;
        for i in 0..4 {
            self.p[(PSI, i)] = 0.0;
            self.p[(i, PSI)] = 0.0;
        }
    }

    /// Mean yaw rate over the window before `time_s`, or `None` when the
    /// samples do not reach it.
    fn mean_yaw_rate(&self, time_s: f64) -> Option<f64> {
        let cfg = &self.config;
        let &(last_s, _) = self.yaw_rates.back()?;
        if (time_s - last_s).abs() > cfg.max_yaw_rate_gap_s {
            return None;
        }
        let from = last_s - cfg.rate_window_s;
        let (sum, n) = self
            .yaw_rates
            .iter()
            .filter(|(t, _)| *t >= from)
            .fold((0.0, 0usize), |(s, n), (_, r)| (s + r, n + 1));
        (n > 0).then(|| sum / n as f64)
    }
}

#[cfg(test)]
mod tests;
