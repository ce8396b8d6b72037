//! Yaw without a compass: a Gaussian-sum bank of small EKFs, each started at a different yaw
//! hypothesis, driven by the gyro and accelerometer and corrected by GPS velocity.
//!
//! The idea is the one behind PX4's `EKFGSF_yaw` and ArduPilot's `EKFGSF_yaw`: the horizontal
//! specific force, rotated to north/east with a guessed yaw and integrated, predicts the GPS
//! velocity change; only the right yaw predicts it well while the vehicle accelerates. Each
//! model's weight is the running product of the likelihoods of its innovations, and the
//! composite yaw is their weighted circular mean.
//!
//! Where this differs from those, and why:
//! - Roll and pitch are inputs (the caller has them from ATTITUDE or a tilt estimate), so no
//!   per-model attitude filter is run.
//! - Each model also carries a yaw-rate bias and a horizontal specific-force bias (level frame,
//!   forward/right). A tilt error of δ in the roll/pitch input shows up as a force bias of
//!   g·δ, and while the acceleration keeps one direction relative to the vehicle (a steady
//!   orbit, a long gentle curve) that bias cannot be told from a yaw error of g·δ/|a|.
//!   Carrying it as a state keeps that ambiguity in the yaw variance instead of hiding it.
//! - IMU samples are instantaneous values (RAW_IMU, sample-and-hold at 10–50 Hz), not
//!   integrated deltas: consecutive samples are averaged (trapezoid) and their noise is
//!   per-sample white noise, so the velocity noise per step is (σ_a·dt)².
//! - Below a minimum speed (and 3σ of the velocity accuracy, twice in a row) the GPS
//!   velocity still anchors the velocity states but does not touch yaw, biases or weights:
//!   a stationary vehicle tells nothing about yaw, and a linearised update driven by noise
//!   swings every hypothesis's yaw about for no reason.
//! - GPS velocity arrives late against the IMU (receiver latency, transport): each model
//!   compares it with its own velocity wound back by `gps_delay_s`. Without that, a 0.2 s
//!   lag at 80°/s turns the measured velocity 16° behind the heading, a consistent bias the
//!   variance would not show.

use std::collections::VecDeque;

use nalgebra::{Matrix2, SMatrix, SVector, Vector2};

use crate::estimator::angle::{diff, wrap_pi};

/// Number of yaw hypotheses. Five, as PX4 and ArduPilot use: 72° apart, each within reach of
/// its EKF's linearisation.
pub const MODEL_COUNT: usize = 5;

/// Longest GPS delay that is wound back; more is taken as the configuration's mistake.
pub const MAX_GPS_DELAY_S: f64 = 0.5;

const STATE_COUNT: usize = 6;
const VN: usize = 0;
const VE: usize = 1;
const YAW: usize = 2;
const YAW_RATE_BIAS: usize = 3;
const FORCE_BIAS_FWD: usize = 4;
const FORCE_BIAS_RIGHT: usize = 5;

type State = SVector<f64, STATE_COUNT>;
type Covariance = SMatrix<f64, STATE_COUNT, STATE_COUNT>;
type Gain = SMatrix<f64, STATE_COUNT, 2>;

/// Tuning of the estimator. The defaults suit RAW_IMU at 10–50 Hz and GPS_RAW_INT at 5 Hz
/// on a rover, a multicopter or a fixed-wing.
#[derive(Debug, Clone, PartialEq)]
pub struct GsfConfig {
    /// Per-sample white noise on each horizontal specific-force component: vibration seen
    /// through sample-and-hold, plus the IMU's own noise.
    pub accel_noise_m_s2: f64,
    /// Per-sample white noise on the yaw rate.
    pub gyro_noise_rad_s: f64,
    /// Yaw error per radian turned, as a standard deviation: gyro scale-factor error and
    /// the sample-and-hold error of fast turns. Its variance grows with the angle turned.
    pub yaw_scale_noise: f64,
    /// Prior σ of the yaw-rate bias left in RAW_IMU after the autopilot's own calibration.
    pub yaw_rate_bias_sigma_rad_s: f64,
    /// Random walk of the yaw-rate bias, per √s.
    pub yaw_rate_bias_walk_rad_s_sqrt_s: f64,
    /// Prior σ of the horizontal specific-force bias: g times the σ of the roll/pitch input's
    /// error, plus the accelerometer's residual bias.
    pub force_bias_sigma_m_s2: f64,
    /// Random walk of the specific-force bias, per √s: the tilt input's error wanders.
    pub force_bias_walk_m_s2_sqrt_s: f64,
    /// GPS velocity accuracy used when the receiver reports none (GPS_RAW_INT without
    /// `vel_acc`) or an unusable one.
    pub default_vel_accuracy_m_s: f64,
    /// Floor under the reported velocity accuracy: receivers are optimistic.
    pub min_vel_accuracy_m_s: f64,
    /// How old a GPS velocity is when it reaches `fuse_velocity`, against the latest IMU
    /// sample: receiver latency plus transport. Each model compares the GPS with its own
    /// velocity wound back by what it integrated in that time. Capped at
    /// `MAX_GPS_DELAY_S`.
    pub gps_delay_s: f64,
    /// What is not known of that delay: the velocity variance grows by
    /// (this × horizontal acceleration)².
    pub vel_timing_uncertainty_s: f64,
    /// Below this GPS speed yaw and weights are not updated.
    pub min_speed_m_s: f64,
    /// Nor below this many σ of the velocity accuracy: a stationary receiver's speed noise
    /// is Rayleigh-distributed and often exceeds a fixed minimum.
    pub min_speed_sigmas: f64,
    /// Consecutive GPS samples that must pass both speed tests before yaw is updated. A
    /// single noisy sample at standstill then cannot act on yaw.
    pub moving_samples: u32,
    /// GPS speeds above this are treated as corrupt.
    pub max_speed_m_s: f64,
    /// Chi-square gate on the normalised innovation squared (2 degrees of freedom). A sample
    /// that fails it in every model is rejected; a model that alone fails it has its
    /// innovation clipped to the gate so one bad step cannot throw its state far.
    pub innovation_gate: f64,
    /// Consecutive velocity rejections after which the bank is restarted.
    pub max_consecutive_rejections: u32,
    /// Longest IMU step that is integrated as sample-and-hold. Longer steps are gaps.
    pub max_imu_step_s: f64,
    /// A gap at least this long restarts the bank: the motion during it is unknown.
    pub reset_gap_s: f64,
    /// Yaw rate and horizontal acceleration assumed unknown during a gap, for the variance
    /// added in place of the missing integration.
    pub gap_yaw_rate_rad_s: f64,
    /// Horizontal acceleration assumed unknown during a gap.
    pub gap_accel_m_s2: f64,
    /// Once every model's yaw σ exceeds this, the bank has forgotten what it learned and its
    /// linearisation no longer holds: it restarts from the next GPS velocity.
    pub restart_yaw_sigma_rad: f64,
    /// Composite σ under which the yaw is reported (15° is what PX4 and ArduPilot require
    /// of their GSF before resetting to it). The variance itself says how good it is.
    pub converged_sigma_rad: f64,
    /// Smallest weight kept per model, so a hypothesis can recover if the motion changes.
    pub min_weight: f64,
    /// |pitch| beyond which the yaw rate (divided by cos θ) is not computed.
    pub max_abs_pitch_rad: f64,
}

impl Default for GsfConfig {
    fn default() -> Self {
        Self {
            accel_noise_m_s2: 1.0,
            gyro_noise_rad_s: 0.02,
            yaw_scale_noise: 0.01,
            yaw_rate_bias_sigma_rad_s: 0.5_f64.to_radians(),
            yaw_rate_bias_walk_rad_s_sqrt_s: 0.005_f64.to_radians(),
            force_bias_sigma_m_s2: 0.15,
            force_bias_walk_m_s2_sqrt_s: 0.003,
            default_vel_accuracy_m_s: 0.5,
            min_vel_accuracy_m_s: 0.15,
            gps_delay_s: 0.1,
            vel_timing_uncertainty_s: 0.05,
            min_speed_m_s: 0.5,
            min_speed_sigmas: 3.0,
            moving_samples: 2,
            max_speed_m_s: 150.0,
            innovation_gate: 25.0,
            max_consecutive_rejections: 10,
            max_imu_step_s: 0.25,
            reset_gap_s: 2.0,
            gap_yaw_rate_rad_s: 0.5,
            gap_accel_m_s2: 3.0,
            restart_yaw_sigma_rad: 90_f64.to_radians(),
            converged_sigma_rad: 15_f64.to_radians(),
            min_weight: 1e-5,
            max_abs_pitch_rad: 80_f64.to_radians(),
        }
    }
}

/// A yaw with its variance. Yaw in (−π, π], NED, clockwise from north.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawEstimate {
    pub yaw_rad: f64,
    pub variance_rad2: f64,
}

impl YawEstimate {
    pub fn sigma_rad(&self) -> f64 {
        self.variance_rad2.sqrt()
    }
}

/// What happened to the inputs, so that skipped and rejected data is visible.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GsfCounters {
    pub imu_integrated: u64,
    /// Samples with a non-finite or impossible value or an unusable attitude; their time
    /// is a gap.
    pub imu_invalid: u64,
    /// dt ≤ 0 or not finite: no time to account for, so nothing is done.
    pub imu_bad_dt: u64,
    /// Steps longer than `max_imu_step_s` (and shorter than `reset_gap_s`).
    pub imu_gaps: u64,
    pub velocity_fused: u64,
    /// Fused into the velocity states only: too slow to tell yaw (see `min_speed_m_s`).
    pub velocity_low_speed: u64,
    pub velocity_rejected: u64,
    pub velocity_invalid: u64,
    /// Restarts of the bank, whether asked for (`reset`) or forced by lost data.
    pub resets: u64,
}

#[derive(Debug, Clone, Copy)]
struct ImuSample {
    gyro_rad_s: [f64; 3],
    specific_force_m_s2: [f64; 3],
    roll_rad: f64,
    pitch_rad: f64,
}

impl ImuSample {
    /// Finite, and within what an IMU can measure (±2000°/s, ±16 g with margin): beyond
    /// that the value is corrupt, not motion.
    fn is_plausible(&self) -> bool {
        const MAX_RATE_RAD_S: f64 = 40.0;
        const MAX_FORCE_M_S2: f64 = 200.0;
        self.gyro_rad_s.iter().all(|v| v.abs() <= MAX_RATE_RAD_S)
            && self
                .specific_force_m_s2
                .iter()
                .all(|v| v.abs() <= MAX_FORCE_M_S2)
            && self.roll_rad.is_finite()
            && self.pitch_rad.is_finite()
    }

    /// Midpoint of two samples: with sample-and-hold values the trapezoid halves the error
    /// of a rate that changes within the step.
    fn midpoint(&self, later: &ImuSample) -> ImuSample {
        let avg = |a: [f64; 3], b: [f64; 3]| {
            [
                0.5 * (a[0] + b[0]),
                0.5 * (a[1] + b[1]),
                0.5 * (a[2] + b[2]),
            ]
        };
        ImuSample {
            gyro_rad_s: avg(self.gyro_rad_s, later.gyro_rad_s),
            specific_force_m_s2: avg(self.specific_force_m_s2, later.specific_force_m_s2),
            roll_rad: self.roll_rad + 0.5 * diff(later.roll_rad, self.roll_rad),
            pitch_rad: 0.5 * (self.pitch_rad + later.pitch_rad),
        }
    }
}

/// What the IMU sample says, shared by all models.
#[derive(Debug, Clone, Copy)]
struct Motion {
    /// ψ̇ = (q sin φ + r cos φ) / cos θ, before the bias.
    yaw_rate_rad_s: f64,
    /// Specific force rotated into the level frame that turns with the vehicle's yaw.
    force_fwd_m_s2: f64,
    force_right_m_s2: f64,
}

impl Motion {
    fn from_sample(s: &ImuSample, max_abs_pitch_rad: f64) -> Option<Motion> {
        if s.pitch_rad.abs() > max_abs_pitch_rad {
            return None;
        }
        let (sin_roll, cos_roll) = s.roll_rad.sin_cos();
        let (sin_pitch, cos_pitch) = s.pitch_rad.sin_cos();
        let [_, q, r] = s.gyro_rad_s;
        let [fx, fy, fz] = s.specific_force_m_s2;
        // Level frame = R_y(θ) R_x(φ) · body, the body-to-NED rotation without its yaw.
        let down_in_roll_frame = sin_roll * fy + cos_roll * fz;
        Some(Motion {
            yaw_rate_rad_s: (q * sin_roll + r * cos_roll) / cos_pitch,
            force_fwd_m_s2: cos_pitch * fx + sin_pitch * down_in_roll_frame,
            force_right_m_s2: cos_roll * fy - sin_roll * fz,
        })
    }
}

#[derive(Debug, Clone)]
struct Model {
    x: State,
    p: Covariance,
    weight: f64,
}

/// The estimator. Feed it every IMU sample with `predict` and every GPS velocity with
/// `fuse_velocity`; read `yaw()`.
#[derive(Debug, Clone)]
pub struct GsfYaw {
    config: GsfConfig,
    /// `None` until the first usable GPS velocity: the models start from it.
    models: Option<[Model; MODEL_COUNT]>,
    previous_imu: Option<ImuSample>,
    /// Recent IMU steps, newest last: (dt, each model's integrated NE velocity change), as
    /// long as `gps_delay_s` reaches back.
    recent_steps: VecDeque<(f64, [Vector2<f64>; MODEL_COUNT])>,
    /// Magnitude of the last horizontal specific force, for the GPS timing allowance.
    last_horizontal_force_m_s2: f64,
    consecutive_rejections: u32,
    /// GPS samples in a row fast enough to tell yaw.
    fast_samples: u32,
    counters: GsfCounters,
}

impl Default for GsfYaw {
    fn default() -> Self {
        Self::new(GsfConfig::default())
    }
}

impl GsfYaw {
    pub fn new(config: GsfConfig) -> Self {
        Self {
            config,
            models: None,
            previous_imu: None,
            recent_steps: VecDeque::new(),
            last_horizontal_force_m_s2: 0.0,
            consecutive_rejections: 0,
            fast_samples: 0,
            counters: GsfCounters::default(),
        }
    }

    pub fn config(&self) -> &GsfConfig {
        &self.config
    }

    pub fn counters(&self) -> GsfCounters {
        self.counters
    }

    /// Forgets every hypothesis; the next GPS velocity starts the bank again.
    pub fn reset(&mut self) {
        self.models = None;
        self.previous_imu = None;
        self.recent_steps.clear();
        self.consecutive_rejections = 0;
        self.fast_samples = 0;
        self.counters.resets += 1;
    }

    /// True once the bank has started from a GPS velocity.
    pub fn is_active(&self) -> bool {
        self.models.is_some()
    }

    /// Integrates one IMU sample over `dt_s`, the time since the previous one. Body FRD:
    /// gyro in rad/s, specific force (what an accelerometer measures, −g on z at rest) in
    /// m/s², roll and pitch of the same instant in rad.
    pub fn predict(
        &mut self,
        dt_s: f64,
        gyro_rad_s: [f64; 3],
        specific_force_m_s2: [f64; 3],
        roll_rad: f64,
        pitch_rad: f64,
    ) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            self.counters.imu_bad_dt += 1;
            return;
        }
        if dt_s >= self.config.reset_gap_s {
            self.counters.imu_gaps += 1;
            self.reset();
            return;
        }
        let sample = ImuSample {
            gyro_rad_s,
            specific_force_m_s2,
            roll_rad,
            pitch_rad,
        };
        let motion = if sample.is_plausible() {
            let averaged = match &self.previous_imu {
                Some(previous) => previous.midpoint(&sample),
                None => sample,
            };
            Motion::from_sample(&averaged, self.config.max_abs_pitch_rad)
        } else {
            None
        };
        let Some(motion) = motion else {
            self.counters.imu_invalid += 1;
            self.previous_imu = None;
            self.cover_gap(dt_s);
            return;
        };
        self.previous_imu = Some(sample);
        self.last_horizontal_force_m_s2 = motion.force_fwd_m_s2.hypot(motion.force_right_m_s2);
        if dt_s > self.config.max_imu_step_s {
            // A held sample says nothing about most of a long step.
            self.counters.imu_gaps += 1;
            self.cover_gap(dt_s);
            return;
        }
        let Some(models) = self.models.as_mut() else {
            return;
        };
        let velocity_steps: [Vector2<f64>; MODEL_COUNT] =
            std::array::from_fn(|i| predict_model(&mut models[i], &motion, dt_s, &self.config));
        self.recent_steps.push_back((dt_s, velocity_steps));
        let delay_s = self.gps_delay_s();
        let mut kept_s: f64 = self.recent_steps.iter().map(|(dt, _)| dt).sum();
        while let Some((oldest_dt, _)) = self.recent_steps.front() {
            if kept_s - oldest_dt < delay_s {
                break;
            }
            kept_s -= oldest_dt;
            self.recent_steps.pop_front();
        }
        self.counters.imu_integrated += 1;
        self.restart_if_lost();
    }

    /// Fuses a GPS horizontal velocity (north, east, m/s) with its 1σ accuracy (m/s; NaN or
    /// ≤ 0 when the receiver does not say), taken as of the latest `predict`.
    pub fn fuse_velocity(&mut self, vel_ne_m_s: [f64; 2], vel_accuracy_m_s: f64) {
        let z = Vector2::new(vel_ne_m_s[0], vel_ne_m_s[1]);
        let speed_m_s = z.norm();
        if !(speed_m_s.is_finite() && speed_m_s <= self.config.max_speed_m_s) {
            self.counters.velocity_invalid += 1;
            return;
        }
        let accuracy_m_s = if vel_accuracy_m_s.is_finite() && vel_accuracy_m_s > 0.0 {
            vel_accuracy_m_s.max(self.config.min_vel_accuracy_m_s)
        } else {
            self.config.default_vel_accuracy_m_s
        };
        let fast = speed_m_s
            >= self
                .config
                .min_speed_m_s
                .max(self.config.min_speed_sigmas * accuracy_m_s);
        self.fast_samples = if fast {
            self.fast_samples.saturating_add(1)
        } else {
            0
        };
        let low_speed = self.fast_samples < self.config.moving_samples;
        let timing_m_s = self.config.vel_timing_uncertainty_s * self.last_horizontal_force_m_s2;
        // At low speed the receiver's course, hence the direction of this vector, is
        // unreliable: allow its whole length in any direction.
        let direction_m_s = if fast { 0.0 } else { speed_m_s };
        let r = accuracy_m_s.powi(2) + timing_m_s.powi(2) + direction_m_s.powi(2);
        let wound_back = wind_back(&self.recent_steps, self.gps_delay_s());

        let Some(models) = self.models.as_mut() else {
            self.models = Some(initial_models(z, r, &self.config));
            self.counters.velocity_fused += 1;
            return;
        };

        let innovations: Option<Vec<Innovation>> = models
            .iter()
            .zip(&wound_back)
            .map(|(m, back)| Innovation::of(m, *back, z, r))
            .collect();
        let Some(innovations) = innovations else {
            self.counters.velocity_invalid += 1;
            return;
        };
        let best_nis = innovations
            .iter()
            .map(|i| i.nis)
            .fold(f64::INFINITY, f64::min);
        if best_nis.is_nan() || best_nis > self.config.innovation_gate {
            self.counters.velocity_rejected += 1;
            self.consecutive_rejections += 1;
            if self.consecutive_rejections >= self.config.max_consecutive_rejections {
                self.reset();
            }
            return;
        }
        self.consecutive_rejections = 0;

        let gate = self.config.innovation_gate;
        let mut log_weights = [0.0; MODEL_COUNT];
        for ((model, innovation), log_weight) in
            models.iter_mut().zip(&innovations).zip(&mut log_weights)
        {
            let clipped = innovation.clipped(gate);
            update_model(model, &clipped, r, low_speed);
            // ln N(y; 0, S) = −ln 2π − ½ ln det S − ½ yᵀS⁻¹y
            *log_weight = model.weight.ln()
                - std::f64::consts::TAU.ln()
                - 0.5 * clipped.s_det.ln()
                - 0.5 * clipped.nis;
        }
        if low_speed {
            self.counters.velocity_low_speed += 1;
        } else {
            reweight(models, &log_weights, self.config.min_weight);
            self.counters.velocity_fused += 1;
        }
        self.restart_if_lost();
    }

    /// The composite yaw and its variance once the bank has started, however uncertain.
    pub fn estimate(&self) -> Option<YawEstimate> {
        let models = self.models.as_ref()?;
        let (sin_sum, cos_sum) = models.iter().fold((0.0, 0.0), |(s, c), m| {
            (s + m.weight * m.x[YAW].sin(), c + m.weight * m.x[YAW].cos())
        });
        // With the hypotheses still spread round the circle the mean is arbitrary, and the
        // spread term below then makes the variance large, as it should be.
        let yaw_rad = wrap_pi(sin_sum.atan2(cos_sum));
        let variance_rad2: f64 = models
            .iter()
            .map(|m| m.weight * (m.p[(YAW, YAW)] + diff(m.x[YAW], yaw_rad).powi(2)))
            .sum();
        if !(yaw_rad.is_finite() && variance_rad2.is_finite() && variance_rad2 > 0.0) {
            return None;
        }
        Some(YawEstimate {
            yaw_rad,
            variance_rad2,
        })
    }

    /// The composite yaw when its σ is below `converged_sigma_rad`, otherwise `None`.
    pub fn yaw(&self) -> Option<YawEstimate> {
        self.estimate()
            .filter(|e| e.variance_rad2 < self.config.converged_sigma_rad.powi(2))
    }

    pub fn converged(&self) -> bool {
        self.yaw().is_some()
    }

    /// Per-model yaw, yaw variance and weight, for logs and plots.
    pub fn hypotheses(&self) -> Option<[(f64, f64, f64); MODEL_COUNT]> {
        let models = self.models.as_ref()?;
        Some(std::array::from_fn(|i| {
            (models[i].x[YAW], models[i].p[(YAW, YAW)], models[i].weight)
        }))
    }

    fn gps_delay_s(&self) -> f64 {
        let d = self.config.gps_delay_s;
        if d.is_finite() {
            d.clamp(0.0, MAX_GPS_DELAY_S)
        } else {
            0.0
        }
    }

    /// Adds the variance of motion that was not integrated. Bounded by the restart below.
    fn cover_gap(&mut self, dt_s: f64) {
        // What was integrated before the gap no longer tells how the velocity got here.
        self.recent_steps.clear();
        let Some(models) = self.models.as_mut() else {
            return;
        };
        let yaw_var = (self.config.gap_yaw_rate_rad_s * dt_s).powi(2);
        let vel_var = (self.config.gap_accel_m_s2 * dt_s).powi(2);
        for model in models.iter_mut() {
            model.p[(YAW, YAW)] += yaw_var;
            model.p[(VN, VN)] += vel_var;
            model.p[(VE, VE)] += vel_var;
        }
        self.restart_if_lost();
    }

    /// Restarts the bank once every model has lost its yaw (a long GPS outage, long gaps) or
    /// a number is no longer finite.
    fn restart_if_lost(&mut self) {
        let Some(models) = self.models.as_ref() else {
            return;
        };
        let lost_var = self.config.restart_yaw_sigma_rad.powi(2);
        let lost = models.iter().all(|m| m.p[(YAW, YAW)] > lost_var)
            || models
                .iter()
                .any(|m| !m.x.iter().chain(m.p.iter()).all(|v| v.is_finite()));
        if lost {
            self.reset();
        }
    }
}

/// Half the spacing of the hypotheses, as a σ: together they cover the circle.
fn initial_yaw_variance() -> f64 {
    (0.5 * std::f64::consts::TAU / MODEL_COUNT as f64).powi(2)
}

fn initial_models(z: Vector2<f64>, r: f64, config: &GsfConfig) -> [Model; MODEL_COUNT] {
    let spacing = std::f64::consts::TAU / MODEL_COUNT as f64;
    std::array::from_fn(|i| {
        let mut x = State::zeros();
        x[VN] = z[0];
        x[VE] = z[1];
        x[YAW] = wrap_pi(-std::f64::consts::PI + (i as f64 + 0.5) * spacing);
        let mut p = Covariance::zeros();
        p[(VN, VN)] = r;
        p[(VE, VE)] = r;
        p[(YAW, YAW)] = initial_yaw_variance();
        p[(YAW_RATE_BIAS, YAW_RATE_BIAS)] = config.yaw_rate_bias_sigma_rad_s.powi(2);
        p[(FORCE_BIAS_FWD, FORCE_BIAS_FWD)] = config.force_bias_sigma_m_s2.powi(2);
        p[(FORCE_BIAS_RIGHT, FORCE_BIAS_RIGHT)] = config.force_bias_sigma_m_s2.powi(2);
        Model {
            x,
            p,
            weight: 1.0 / MODEL_COUNT as f64,
        }
    })
}

/// Each model's velocity change over the last `delay_s`, the newest steps first and the
/// oldest one counted in proportion to the part of it inside the delay.
fn wind_back(
    steps: &VecDeque<(f64, [Vector2<f64>; MODEL_COUNT])>,
    delay_s: f64,
) -> [Vector2<f64>; MODEL_COUNT] {
    let mut total = [Vector2::zeros(); MODEL_COUNT];
    let mut left_s = delay_s;
    for (dt, dvs) in steps.iter().rev() {
        if left_s <= 0.0 {
            break;
        }
        let share = (left_s / dt).min(1.0);
        for (t, dv) in total.iter_mut().zip(dvs) {
            *t += dv * share;
        }
        left_s -= dt;
    }
    total
}

/// Integrates one step; returns the NE velocity change it applied.
fn predict_model(
    model: &mut Model,
    motion: &Motion,
    dt_s: f64,
    config: &GsfConfig,
) -> Vector2<f64> {
    let x = &mut model.x;
    let yaw_step = (motion.yaw_rate_rad_s - x[YAW_RATE_BIAS]) * dt_s;
    let (sin_yaw, cos_yaw) = (x[YAW] + 0.5 * yaw_step).sin_cos();
    let fwd = motion.force_fwd_m_s2 - x[FORCE_BIAS_FWD];
    let right = motion.force_right_m_s2 - x[FORCE_BIAS_RIGHT];
    let accel_n = cos_yaw * fwd - sin_yaw * right;
    let accel_e = sin_yaw * fwd + cos_yaw * right;

    x[VN] += accel_n * dt_s;
    x[VE] += accel_e * dt_s;
    x[YAW] = wrap_pi(x[YAW] + yaw_step);

    // F = ∂x⁺/∂x at the midpoint yaw.
    let mut f = Covariance::identity();
    f[(VN, YAW)] = -accel_e * dt_s;
    f[(VE, YAW)] = accel_n * dt_s;
    f[(VN, FORCE_BIAS_FWD)] = -cos_yaw * dt_s;
    f[(VN, FORCE_BIAS_RIGHT)] = sin_yaw * dt_s;
    f[(VE, FORCE_BIAS_FWD)] = -sin_yaw * dt_s;
    f[(VE, FORCE_BIAS_RIGHT)] = -cos_yaw * dt_s;
    f[(YAW, YAW_RATE_BIAS)] = -dt_s;

    // Q: per-sample white noise on force and rate (isotropic in the horizontal, so the
    // frame does not matter), scale error growing with the angle turned, bias random walks.
    let mut q = Covariance::zeros();
    let vel_var = (config.accel_noise_m_s2 * dt_s).powi(2);
    q[(VN, VN)] = vel_var;
    q[(VE, VE)] = vel_var;
    q[(YAW, YAW)] =
        (config.gyro_noise_rad_s * dt_s).powi(2) + config.yaw_scale_noise.powi(2) * yaw_step.abs();
    q[(YAW_RATE_BIAS, YAW_RATE_BIAS)] = config.yaw_rate_bias_walk_rad_s_sqrt_s.powi(2) * dt_s;
    let force_walk = config.force_bias_walk_m_s2_sqrt_s.powi(2) * dt_s;
    q[(FORCE_BIAS_FWD, FORCE_BIAS_FWD)] = force_walk;
    q[(FORCE_BIAS_RIGHT, FORCE_BIAS_RIGHT)] = force_walk;

    model.p = f * model.p * f.transpose() + q;
    condition(&mut model.p);
    Vector2::new(accel_n, accel_e) * dt_s
}

/// One model's velocity innovation y = z − Hx with S = HPHᵀ + R, H selecting [vn, ve].
#[derive(Debug, Clone, Copy)]
struct Innovation {
    y: Vector2<f64>,
    s_inv: Matrix2<f64>,
    s_det: f64,
    /// yᵀ S⁻¹ y
    nis: f64,
}

impl Innovation {
    /// `wound_back` is the model's velocity change since the instant the GPS measured; the
    /// correction is applied to the current state, with the current covariance.
    fn of(model: &Model, wound_back: Vector2<f64>, z: Vector2<f64>, r: f64) -> Option<Innovation> {
        let y = z - (Vector2::new(model.x[VN], model.x[VE]) - wound_back);
        let s = model.p.fixed_view::<2, 2>(VN, VN).into_owned() + Matrix2::identity() * r;
        let s_det = s.determinant();
        if !(s_det.is_finite() && s_det > 0.0) {
            return None;
        }
        let s_inv = s.try_inverse()?;
        let nis = (y.transpose() * s_inv * y)[(0, 0)];
        nis.is_finite().then_some(Innovation {
            y,
            s_inv,
            s_det,
            nis,
        })
    }

    /// Scales the innovation back to the gate: one bad step cannot throw the state far, and
    /// the weight penalty of a step is bounded.
    fn clipped(&self, gate: f64) -> Innovation {
        if self.nis <= gate {
            return *self;
        }
        Innovation {
            y: self.y * (gate / self.nis).sqrt(),
            nis: gate,
            ..*self
        }
    }
}

fn update_model(model: &mut Model, innovation: &Innovation, r: f64, velocity_only: bool) {
    // K = P Hᵀ S⁻¹
    let mut k: Gain = model.p.fixed_view::<STATE_COUNT, 2>(0, VN).into_owned() * innovation.s_inv;
    if velocity_only {
        // A suboptimal gain is still a valid one under the Joseph form below.
        for row in YAW..STATE_COUNT {
            k.set_row(row, &SMatrix::<f64, 1, 2>::zeros());
        }
    }
    let dx = k * innovation.y;
    model.x += dx;
    model.x[YAW] = wrap_pi(model.x[YAW]);

    // Joseph form: P = (I − KH) P (I − KH)ᵀ + K R Kᵀ, positive for any K.
    let mut h = SMatrix::<f64, 2, STATE_COUNT>::zeros();
    h[(0, VN)] = 1.0;
    h[(1, VE)] = 1.0;
    let i_kh = Covariance::identity() - k * h;
    model.p = i_kh * model.p * i_kh.transpose() + k * k.transpose() * r;
    condition(&mut model.p);
}

/// Keeps P symmetric and its variances above a floor (rounding must not make them ≤ 0).
fn condition(p: &mut Covariance) {
    const FLOORS: [f64; STATE_COUNT] = [1e-6, 1e-6, 1e-7, 1e-14, 1e-8, 1e-8];
    let symmetric = (*p + p.transpose()) * 0.5;
    *p = symmetric;
    for (i, floor) in FLOORS.iter().enumerate() {
        if p[(i, i)].is_nan() || p[(i, i)] < *floor {
            p[(i, i)] = *floor;
        }
    }
}

/// New weights from log-weights: subtracting the largest before exponentiating keeps them
/// from underflowing together; the floor keeps every hypothesis able to come back.
fn reweight(models: &mut [Model; MODEL_COUNT], log_weights: &[f64; MODEL_COUNT], min_weight: f64) {
    let top = log_weights
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    if !top.is_finite() {
        return;
    }
    let raw: [f64; MODEL_COUNT] = std::array::from_fn(|i| (log_weights[i] - top).exp());
    let total: f64 = raw.iter().sum();
    let floored: [f64; MODEL_COUNT] = std::array::from_fn(|i| (raw[i] / total).max(min_weight));
    let total: f64 = floored.iter().sum();
    for (model, w) in models.iter_mut().zip(floored) {
        model.weight = w / total;
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod props;
