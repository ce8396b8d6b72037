//! How ArduPilot's EKF3 makes ATTITUDE and consumes an external heading: a
//! model for the simulator and the stand-in autopilot, so that tests score
//! the yaw an autopilot would report, not the truth.
//!
//! The vehicle's yaw is carried by a two-state Kalman filter, yaw and the
//! yaw-axis gyro bias, propagated with the gyro (the truth plus the sensor's
//! bias error) and corrected by whichever yaw source the active EKF source
//! set names:
//!
//! - **Compass** (`EK3_SRCn_YAW = 1`): the compass heading with the biases the
//!   EKF has learned. While GPS aids the filter, velocity makes yaw
//!   observable in proportion to how hard the vehicle manoeuvres, and the
//!   reported yaw keeps only `(1 − observability)` of the compass's residual
//!   error. The learned biases are a constant plus the first (for a copter
//!   also the second) heading harmonic of the compass error, learned only
//!   while GPS aids, at a rate set by the manoeuvring, and forgotten slowly.
//! - **ExternalNav** (`EK3_SRCn_YAW = 6`): VISION_POSITION_ESTIMATE yaw,
//!   through AP_VisualOdom's clamp and EKF3's 5° floor, placed
//!   `VISO_DELAY_MS` plus half a filter step in the past, fused with
//!   `R = σ²` behind a gate on the innovation variance (`EK3_YAW_I_GATE`)
//!   that only applies in flight. A rejected sample leaves the covariance
//!   growing, which is how a large step is accepted in the end.
//!
//! A change of yaw source resets the yaw hard: to the next VPE yaw on
//! ExternalNav, to the compass solution on Compass. Roll and pitch carry a
//! small error while GPS aids the velocity and a slowly wandering one of
//! degrees when nothing does. VisOdom is healthy for 300 ms after any VPE
//! and, with `VISO_TYPE ≠ 0`, arming needs it. ODOMETRY in the frames
//! ArduPilot accepts counts for that health too, and is consumed as a pose
//! only when its quality reaches `VISO_QUAL_MIN`.
//!
//! The numbers that shape the model are calibrated against ArduPilot SITL
//! (Rover and Copter 4.7.0-dev); they sit in [`Ekf3Tuning`], apart from
//! ArduPilot's own parameters in [`Ekf3Params`].

mod ekf3;
mod learner;
mod noise;
mod params;

use std::f64::consts::PI;

pub use ekf3::Ekf3Yaw;
pub use noise::{GyroBias, SitlDrift};
pub use params::{Ekf3Params, Ekf3Tuning, SourceSet, YawSource};

const DEG: f64 = PI / 180.0;

/// Longest step the noise processes and covariances are advanced over; a
/// longer gap is counted and treated as this long (the truth's own yaw
/// change is still taken whole).
const MAX_STEP_S: f64 = 1.0;
/// How far back the yaw history reaches for delayed measurements.
const HISTORY_S: f64 = 1.0;
/// EKF3 clamps a yaw innovation to this before correcting the states.
const INNOVATION_CLAMP_RAD: f64 = 0.5;
/// EKF3 never trusts an external yaw better than this (`writeExtNavData`).
const EXT_NAV_YAW_FLOOR_RAD: f64 = 5.0 * DEG;
/// AP_VisualOdom's ceiling on the yaw error.
const VISO_YAW_ERR_MAX_RAD: f64 = 1.5;
/// The yaw variance after an alignment is at least this squared.
const ALIGN_ERR_MIN_RAD: f64 = 0.01;
const YAW_VAR_MAX: f64 = PI * PI;
const YAW_VAR_MIN: f64 = 1e-9;
const BIAS_VAR_MAX: f64 = 0.01;
const BIAS_VAR_MIN: f64 = 1e-14;
/// Heading harmonics the compass-bias learner can hold at most.
const MAX_COEFFS: usize = 5;
/// The compass sample interval assumed when samples come closer than this.
const MIN_COMPASS_INTERVAL_S: f64 = 0.005;

/// What the simulator knows at one step. Angles rad, rates rad/s, body FRD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInput {
    pub t_s: f64,
    pub true_roll_rad: f64,
    pub true_pitch_rad: f64,
    pub true_yaw_rad: f64,
    pub true_body_rates_rad_s: [f64; 3],
    /// What the gyro reads: the true rates plus the sensor's bias.
    pub gyro_rad_s: [f64; 3],
    /// The heading the autopilot computes from its compass (true yaw plus
    /// the distortion error), when a new compass sample arrived this step.
    pub compass_yaw_rad: Option<f64>,
    /// EKF3's GPS checks pass.
    pub gps_healthy: bool,
    /// Horizontal acceleration magnitude (centripetal included), m/s²: how
    /// much the manoeuvring shows yaw in the GPS velocity.
    pub horizontal_accel_m_s2: f64,
}

/// A VISION_POSITION_ESTIMATE as it reaches the autopilot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vpe {
    /// Autopilot time the message is handled at, s.
    pub t_s: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
    /// The message's covariance extension; `None` when it was not sent.
    pub covariance: Option<[f64; 21]>,
}

/// An ODOMETRY message as it reaches the autopilot (the pose part; the
/// velocities are not modelled).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    /// Autopilot time the message is handled at, s.
    pub t_s: f64,
    /// MAV_FRAME values; ArduPilot takes only LOCAL_FRD (20) / BODY_FRD (12).
    pub frame_id: u8,
    pub child_frame_id: u8,
    /// −1 failed, 0 unknown, 1..100.
    pub quality: i8,
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    /// Attitude quaternion w, x, y, z.
    pub q: [f64; 4],
    pub pose_covariance: [f64; 21],
}

/// MAV_FRAME_LOCAL_FRD and MAV_FRAME_BODY_FRD.
pub const ODOMETRY_FRAME_ID: u8 = 20;
pub const ODOMETRY_CHILD_FRAME_ID: u8 = 12;

/// What became of one VPE.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VpeOutcome {
    /// `VISO_TYPE = 0`: not handled at all.
    VisOdomDisabled,
    /// ODOMETRY in frames other than LOCAL_FRD / BODY_FRD: dropped
    /// silently, not even counted for health.
    WrongFrame,
    /// ODOMETRY with a quality below `VISO_QUAL_MIN`: counted for health,
    /// never consumed.
    BelowQualityMin,
    /// A position component is not a number: the whole message is dropped.
    DroppedNan,
    /// Closer than `extNavIntervalMin_ms` to the previous one.
    TooSoon,
    /// The attitude is not finite: the position was stored, no yaw.
    NoYaw,
    /// The active yaw source is not ExternalNav.
    Ignored,
    /// Hard yaw reset to this sample (first sample after the source change).
    Aligned,
    Fused,
    /// Failed the innovation gate in flight.
    Rejected,
}

/// Counts of [`VpeOutcome`]s.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VpeCounts {
    pub disabled: u64,
    pub wrong_frame: u64,
    pub below_quality_min: u64,
    pub dropped_nan: u64,
    pub too_soon: u64,
    pub no_yaw: u64,
    pub ignored: u64,
    pub aligned: u64,
    pub fused: u64,
    pub rejected: u64,
}

/// The reply to MAV_CMD_SET_EKF_SOURCE_SET.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandResult {
    /// MAV_RESULT_ACCEPTED (0).
    Accepted,
    /// MAV_RESULT_FAILED (4): param1 not 1, 2 or 3.
    Failed,
}

/// Why arming was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmRefusal {
    VisOdomNotHealthy,
}

impl ArmRefusal {
    /// The STATUSTEXT ArduPilot sends.
    pub fn text(&self) -> &'static str {
        match self {
            ArmRefusal::VisOdomNotHealthy => "PreArm: VisOdom: not healthy",
        }
    }
}

/// The ATTITUDE message's content, rad and rad/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// In (−π, π].
    pub yaw_rad: f64,
    pub rollspeed_rad_s: f64,
    pub pitchspeed_rad_s: f64,
    pub yawspeed_rad_s: f64,
}

/// The model's state as a test or a status line wants it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ekf3Status {
    /// 1, 2 or 3.
    pub source_set: u8,
    pub yaw_source: YawSource,
    pub last_vpe: Option<VpeOutcome>,
    pub vpe_counts: VpeCounts,
    /// Hard yaw resets from source changes.
    pub yaw_resets: u32,
    /// Pending: the next sample of the new yaw source resets the yaw.
    pub yaw_reset_pending: bool,
    pub visodom_healthy: bool,
    /// Arming would be accepted now.
    pub armable: bool,
    pub armed: bool,
    pub in_flight: bool,
    /// GPS velocity is being fused.
    pub gps_aided: bool,
    /// 0..1: the share of the compass's residual error GPS velocity removes.
    pub observability: f64,
    pub yaw_variance_rad2: f64,
    pub gyro_bias_estimate_rad_s: f64,
    /// Last external-yaw innovation (measured − predicted) and its test
    /// ratio (> 1 fails the gate).
    pub last_innovation_rad: f64,
    pub last_test_ratio: f64,
    /// Steps whose time did not advance or was not a number.
    pub bad_steps: u64,
    /// Steps longer than the model advances its noise over in one go.
    pub long_gaps: u64,
    /// Compass samples that were not finite.
    pub bad_compass: u64,
}

fn finite_or(x: f64, fallback: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        fallback
    }
}

fn positive_or(x: f64, fallback: f64) -> f64 {
    if x.is_finite() && x > 0.0 {
        x
    } else {
        fallback
    }
}

#[cfg(test)]
mod tests;
