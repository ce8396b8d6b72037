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

use std::collections::VecDeque;
use std::f64::consts::PI;

use crate::estimator::angle::{diff, lerp, wrap_pi};
use crate::estimator::rng::SplitMix64;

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

/// What an `EK3_SRCn_YAW` value selects. Only Compass and ExternalNav are
/// modelled; any other source leaves the yaw to the gyro.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YawSource {
    None,
    Compass,
    ExternalNav,
    /// A source this model does not reproduce (GPS yaw, GSF, …): the raw
    /// parameter value.
    Unmodelled(u8),
}

impl YawSource {
    /// From the parameter value.
    pub fn from_param(value: u8) -> YawSource {
        match value {
            0 => YawSource::None,
            1 => YawSource::Compass,
            6 => YawSource::ExternalNav,
            v => YawSource::Unmodelled(v),
        }
    }
}

/// One EKF3 source set: the yaw source and whether horizontal velocity comes
/// from GPS (`EK3_SRCn_VELXY = 3`), which is what makes yaw observable and
/// keeps roll and pitch tight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SourceSet {
    pub yaw: YawSource,
    pub velxy_gps: bool,
}

/// ArduPilot's parameters that decide how a heading is consumed, with their
/// names and defaults (source sets as in PROTOCOL.md's working setup).
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf3Params {
    /// `VISO_TYPE`: 0 none, 1 MAVLink. Non-zero makes arming need VisOdom.
    pub viso_type: u8,
    /// `VISO_YAW_M_NSE`, rad: the floor AP_VisualOdom puts on the yaw error.
    pub viso_yaw_m_nse: f64,
    /// `VISO_DELAY_MS`: how old EKF3 takes each VPE to be.
    pub viso_delay_ms: u16,
    /// `VISO_QUAL_MIN`: ODOMETRY below this quality keeps VisOdom healthy
    /// but is not consumed (VPE always carries quality 0).
    pub viso_qual_min: i8,
    /// `EK3_YAW_I_GATE`, in hundredths of a standard deviation (300 = 3σ).
    pub ek3_yaw_i_gate: u16,
    /// `EK3_SRC1_*`, `EK3_SRC2_*`, `EK3_SRC3_*`.
    pub sources: [SourceSet; 3],
    /// `ARMING_CHECK ≠ 0`.
    pub arming_check: bool,
    pub tuning: Ekf3Tuning,
}

impl Ekf3Params {
    /// ArduPilot Rover with the setup PROTOCOL.md found to work.
    pub fn rover() -> Ekf3Params {
        Ekf3Params {
            viso_type: 1,
            viso_yaw_m_nse: 0.2,
            viso_delay_ms: 10,
            viso_qual_min: 0,
            ek3_yaw_i_gate: 300,
            sources: [
                SourceSet {
                    yaw: YawSource::Compass,
                    velxy_gps: true,
                },
                SourceSet {
                    yaw: YawSource::ExternalNav,
                    velxy_gps: false,
                },
                SourceSet {
                    yaw: YawSource::None,
                    velxy_gps: false,
                },
            ],
            arming_check: true,
            tuning: Ekf3Tuning::rover(),
        }
    }

    /// ArduCopter, the same setup.
    pub fn copter() -> Ekf3Params {
        Ekf3Params {
            tuning: Ekf3Tuning::copter(),
            ..Ekf3Params::rover()
        }
    }
}

impl Default for Ekf3Params {
    fn default() -> Self {
        Ekf3Params::rover()
    }
}

/// The model's own calibration (not ArduPilot parameters). Rates are per
/// second; angles in radians.
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf3Tuning {
    /// EKF3's filter step; half of it is added to the VPE delay.
    pub filter_step_s: f64,
    /// Samples closer together than this are dropped (`extNavIntervalMin_ms`).
    pub ext_nav_min_interval_s: f64,
    /// VisOdom is healthy this long after a VPE (`AP_VISUALODOM_TIMEOUT_MS`).
    pub visodom_timeout_s: f64,
    /// An armed vehicle counts as flying (and the yaw gate applies) after this.
    pub in_flight_after_arm_s: f64,
    /// Yaw variance growth, rad²/s, the filter assumes from gyro noise.
    pub yaw_process_var_rate: f64,
    /// Yaw-axis gyro bias variance growth, (rad/s)²/s, the filter assumes.
    pub bias_process_var_rate: f64,
    /// Initial gyro bias standard deviation, rad/s.
    pub bias_sigma_init_rad_s: f64,
    /// Noise the filter gives the compass yaw, rad.
    pub compass_yaw_noise_rad: f64,
    /// Horizontal acceleration that makes yaw as observable from GPS
    /// velocity as the compass makes it, m/s².
    pub manoeuvre_accel_ref_m_s2: f64,
    /// Memory of the manoeuvring information, s.
    pub observability_tau_s: f64,
    /// Rate, 1/s at unit manoeuvring information, at which the compass's
    /// constant and first-harmonic error is learned.
    pub mag_learn_rate_per_s: f64,
    /// The second harmonic's learning rate as a share of that (0: never).
    pub mag_second_harmonic_share: f64,
    /// Gauss–Markov yaw error while GPS aids, σ rad and τ s.
    pub aided_yaw_sigma_rad: f64,
    pub aided_yaw_tau_s: f64,
    /// Gauss–Markov roll/pitch error while GPS aids the velocity.
    pub aided_tilt_sigma_rad: f64,
    pub aided_tilt_tau_s: f64,
    /// The same without any velocity source.
    pub unaided_tilt_sigma_rad: f64,
    pub unaided_tilt_tau_s: f64,
}

impl Ekf3Tuning {
    pub fn rover() -> Ekf3Tuning {
        Ekf3Tuning {
            filter_step_s: 0.012,
            ext_nav_min_interval_s: 0.020,
            visodom_timeout_s: 0.3,
            in_flight_after_arm_s: 5.0,
            yaw_process_var_rate: 2.0e-5,
            bias_process_var_rate: 2.0e-8,
            bias_sigma_init_rad_s: 0.5 * DEG,
            compass_yaw_noise_rad: 0.005,
            manoeuvre_accel_ref_m_s2: 1.5,
            observability_tau_s: 10.0,
            mag_learn_rate_per_s: 1.0 / 120.0,
            mag_second_harmonic_share: 0.0,
            aided_yaw_sigma_rad: 0.7 * DEG,
            aided_yaw_tau_s: 10.0,
            aided_tilt_sigma_rad: 0.06 * DEG,
            aided_tilt_tau_s: 3.0,
            unaided_tilt_sigma_rad: 2.0 * DEG,
            unaided_tilt_tau_s: 30.0,
        }
    }

    /// A copter kept its compass yaw 1.21° off in SITL where the rover
    /// kept 3.05° with the same distortion: flying, it learns part of the
    /// second harmonic too (its tilting shows the field states more of the
    /// soft iron). Its tilt wanders less without GPS.
    pub fn copter() -> Ekf3Tuning {
        Ekf3Tuning {
            mag_second_harmonic_share: 0.2,
            unaided_tilt_sigma_rad: 1.4 * DEG,
            ..Ekf3Tuning::rover()
        }
    }
}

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

/// A gyro bias for the simulator: an initial offset per axis and a random
/// walk, seeded. Add [`GyroBias::rad_s`] to the true body rates.
#[derive(Debug, Clone)]
pub struct GyroBias {
    bias_rad_s: [f64; 3],
    walk_rad_s_sqrt_s: f64,
    rng: SplitMix64,
}

impl GyroBias {
    /// ArduPilot SITL's gyro as EKF3 experienced it: with only the gyro for
    /// 120 s its yaw drifted 12.5° RMS.
    pub const SITL_WALK_RAD_S_SQRT_S: f64 = 4.5e-4;

    pub fn new(initial_sigma_rad_s: f64, walk_rad_s_sqrt_s: f64, seed: u64) -> GyroBias {
        let mut rng = SplitMix64::new(seed);
        let s = finite_or(initial_sigma_rad_s, 0.0).abs();
        let bias_rad_s = [s * rng.normal(), s * rng.normal(), s * rng.normal()];
        GyroBias {
            bias_rad_s,
            walk_rad_s_sqrt_s: finite_or(walk_rad_s_sqrt_s, 0.0).abs(),
            rng,
        }
    }

    /// Advances the walk by `dt_s` (ignored unless finite and positive).
    pub fn step(&mut self, dt_s: f64) -> [f64; 3] {
        if dt_s.is_finite() && dt_s > 0.0 {
            let k = self.walk_rad_s_sqrt_s * dt_s.min(MAX_STEP_S).sqrt();
            for b in &mut self.bias_rad_s {
                *b += k * self.rng.normal();
            }
        }
        self.bias_rad_s
    }

    pub fn rad_s(&self) -> [f64; 3] {
        self.bias_rad_s
    }
}

/// First-order Gauss–Markov process stepped exactly for any dt.
#[derive(Debug, Clone, Copy)]
struct GaussMarkov {
    value: f64,
}

impl GaussMarkov {
    fn step(&mut self, sigma: f64, tau_s: f64, dt_s: f64, rng: &mut SplitMix64) {
        let a = (-dt_s / tau_s.max(1e-3)).exp();
        self.value = self.value * a + sigma * (1.0 - a * a).max(0.0).sqrt() * rng.normal();
    }
}

/// The compass error EKF3 absorbs into its field states while GPS aids it,
/// as coefficients of `1, cos ψ, sin ψ, cos 2ψ, sin 2ψ`.
///
/// A least-mean-squares relaxation rather than a Kalman filter, because
/// what limits EKF3's learning is not measurement noise that averages away:
/// the field states only move as far as GPS velocity pulls the yaw off the
/// compass, so learning goes at a rate set by the manoeuvring and, in gentle
/// driving, is still far from done after ten minutes.
#[derive(Debug, Clone)]
struct CompassBiasLearner {
    theta: [f64; MAX_COEFFS],
    /// Learning-rate share of each coefficient.
    share: [f64; MAX_COEFFS],
}

impl CompassBiasLearner {
    fn new(second_harmonic_share: f64) -> Self {
        let s2 = finite_or(second_harmonic_share, 0.0).clamp(0.0, 1.0);
        CompassBiasLearner {
            theta: [0.0; MAX_COEFFS],
            share: [1.0, 1.0, 1.0, s2, s2],
        }
    }

    fn basis(yaw_rad: f64) -> [f64; MAX_COEFFS] {
        let (s1, c1) = yaw_rad.sin_cos();
        let (s2, c2) = (2.0 * yaw_rad).sin_cos();
        [1.0, c1, s1, c2, s2]
    }

    /// The learned compass error at a heading.
    fn correction(&self, yaw_rad: f64) -> f64 {
        let h = Self::basis(yaw_rad);
        (0..MAX_COEFFS)
            .filter(|&i| self.share[i] > 0.0)
            .map(|i| h[i] * self.theta[i])
            .sum()
    }

    /// One step towards explaining `error_rad` at this heading; `gain` is
    /// the learning rate times the time the sample stands for, below 1.
    fn learn(&mut self, yaw_rad: f64, error_rad: f64, gain: f64) {
        let h = Self::basis(yaw_rad);
        let residual = wrap_pi(error_rad - self.correction(yaw_rad));
        let g = finite_or(gain, 0.0).clamp(0.0, 0.5);
        for i in 0..MAX_COEFFS {
            self.theta[i] = (self.theta[i] + g * self.share[i] * h[i] * residual).clamp(-1.0, 1.0);
        }
    }
}

/// Where the source-change reset will take the yaw from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PendingReset {
    None,
    ToExternalNav,
    ToCompass,
}

/// The EKF3 model. See the module documentation.
#[derive(Debug, Clone)]
pub struct Ekf3Yaw {
    params: Ekf3Params,
    rng: SplitMix64,
    /// Time of the last step, s; `None` before the first.
    t_s: Option<f64>,
    last_true_yaw_rad: f64,
    /// Yaw estimate and yaw-axis gyro bias estimate, and their covariance.
    yaw_rad: f64,
    bias_rad_s: f64,
    p: [[f64; 2]; 2],
    /// (time, yaw estimate) for placing delayed measurements.
    history: VecDeque<(f64, f64)>,
    /// Roll and pitch gyro bias as the EKF has them.
    bias_xy_rad_s: [f64; 2],
    tilt_err: [GaussMarkov; 2],
    aided_yaw_err: GaussMarkov,
    learner: CompassBiasLearner,
    last_compass_s: Option<f64>,
    information: f64,
    observability: f64,
    gps_aided: bool,
    source_set: u8,
    pending_reset: PendingReset,
    yaw_resets: u32,
    last_vpe_handled_s: Option<f64>,
    last_ext_nav_s: Option<f64>,
    last_vpe: Option<VpeOutcome>,
    counts: VpeCounts,
    last_innovation_rad: f64,
    last_test_ratio: f64,
    armed_at_s: Option<f64>,
    attitude: Attitude,
    bad_steps: u64,
    long_gaps: u64,
    bad_compass: u64,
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

/// Replaces every unusable number by the default's, so the model never
/// computes with a NaN or a negative time constant.
fn sanitise(mut p: Ekf3Params) -> Ekf3Params {
    let d = Ekf3Params::rover();
    let (t, dt) = (&mut p.tuning, &d.tuning);
    p.viso_yaw_m_nse = positive_or(p.viso_yaw_m_nse, d.viso_yaw_m_nse);
    t.filter_step_s = positive_or(t.filter_step_s, dt.filter_step_s);
    t.ext_nav_min_interval_s = finite_or(t.ext_nav_min_interval_s, dt.ext_nav_min_interval_s);
    t.visodom_timeout_s = positive_or(t.visodom_timeout_s, dt.visodom_timeout_s);
    t.in_flight_after_arm_s = finite_or(t.in_flight_after_arm_s, dt.in_flight_after_arm_s);
    t.yaw_process_var_rate = positive_or(t.yaw_process_var_rate, dt.yaw_process_var_rate);
    t.bias_process_var_rate = positive_or(t.bias_process_var_rate, dt.bias_process_var_rate);
    t.bias_sigma_init_rad_s = positive_or(t.bias_sigma_init_rad_s, dt.bias_sigma_init_rad_s);
    t.compass_yaw_noise_rad = positive_or(t.compass_yaw_noise_rad, dt.compass_yaw_noise_rad);
    t.manoeuvre_accel_ref_m_s2 =
        positive_or(t.manoeuvre_accel_ref_m_s2, dt.manoeuvre_accel_ref_m_s2);
    t.observability_tau_s = positive_or(t.observability_tau_s, dt.observability_tau_s);
    t.mag_learn_rate_per_s = finite_or(t.mag_learn_rate_per_s, 0.0).abs();
    t.mag_second_harmonic_share = finite_or(t.mag_second_harmonic_share, 0.0).clamp(0.0, 1.0);
    t.aided_yaw_sigma_rad = finite_or(t.aided_yaw_sigma_rad, 0.0).abs();
    t.aided_yaw_tau_s = positive_or(t.aided_yaw_tau_s, dt.aided_yaw_tau_s);
    t.aided_tilt_sigma_rad = finite_or(t.aided_tilt_sigma_rad, 0.0).abs();
    t.aided_tilt_tau_s = positive_or(t.aided_tilt_tau_s, dt.aided_tilt_tau_s);
    t.unaided_tilt_sigma_rad = finite_or(t.unaided_tilt_sigma_rad, 0.0).abs();
    t.unaided_tilt_tau_s = positive_or(t.unaided_tilt_tau_s, dt.unaided_tilt_tau_s);
    p
}

impl Ekf3Yaw {
    /// A model on source set 1, disarmed, aligned at its first step.
    pub fn new(params: Ekf3Params, seed: u64) -> Ekf3Yaw {
        let params = sanitise(params);
        let b0 = params.tuning.bias_sigma_init_rad_s;
        let learner = CompassBiasLearner::new(params.tuning.mag_second_harmonic_share);
        Ekf3Yaw {
            params,
            rng: SplitMix64::new(seed),
            t_s: None,
            last_true_yaw_rad: 0.0,
            yaw_rad: 0.0,
            bias_rad_s: 0.0,
            p: [[(10.0 * DEG).powi(2), 0.0], [0.0, b0 * b0]],
            history: VecDeque::new(),
            bias_xy_rad_s: [0.0; 2],
            tilt_err: [GaussMarkov { value: 0.0 }; 2],
            aided_yaw_err: GaussMarkov { value: 0.0 },
            learner,
            last_compass_s: None,
            information: 0.0,
            observability: 0.0,
            gps_aided: false,
            source_set: 1,
            pending_reset: PendingReset::None,
            yaw_resets: 0,
            last_vpe_handled_s: None,
            last_ext_nav_s: None,
            last_vpe: None,
            counts: VpeCounts::default(),
            last_innovation_rad: 0.0,
            last_test_ratio: 0.0,
            armed_at_s: None,
            attitude: Attitude {
                roll_rad: 0.0,
                pitch_rad: 0.0,
                yaw_rad: 0.0,
                rollspeed_rad_s: 0.0,
                pitchspeed_rad_s: 0.0,
                yawspeed_rad_s: 0.0,
            },
            bad_steps: 0,
            long_gaps: 0,
            bad_compass: 0,
        }
    }

    pub fn params(&self) -> &Ekf3Params {
        &self.params
    }

    fn active(&self) -> SourceSet {
        self.params.sources[usize::from(self.source_set.clamp(1, 3) - 1)]
    }

    fn now_s(&self) -> f64 {
        self.t_s.unwrap_or(0.0)
    }

    /// Advances the model to `input.t_s` and returns the ATTITUDE it would
    /// send. A time that does not advance (or is not a number) changes
    /// nothing and returns the previous attitude.
    pub fn step(&mut self, input: &StepInput) -> Attitude {
        let t = input.t_s;
        let true_yaw = input.true_yaw_rad;
        if !t.is_finite() || !true_yaw.is_finite() {
            self.bad_steps += 1;
            return self.attitude;
        }
        let compass = match input.compass_yaw_rad {
            Some(c) if c.is_finite() => Some(wrap_pi(c)),
            Some(_) => {
                self.bad_compass += 1;
                None
            }
            None => None,
        };
        let Some(t_prev) = self.t_s else {
            self.initialise(input, compass);
            return self.attitude;
        };
        let raw_dt = t - t_prev;
        if raw_dt <= 0.0 {
            self.bad_steps += 1;
            return self.attitude;
        }
        if raw_dt > MAX_STEP_S {
            self.long_gaps += 1;
        }
        let dt = raw_dt.min(MAX_STEP_S);
        self.t_s = Some(t);

        let true_rates = input.true_body_rates_rad_s.map(|r| finite_or(r, 0.0));
        let gyro = [0, 1, 2].map(|i| finite_or(input.gyro_rad_s[i], true_rates[i]));
        let gyro_err = [0, 1, 2].map(|i| gyro[i] - true_rates[i]);

        self.predict(diff(true_yaw, self.last_true_yaw_rad), gyro_err[2], dt);
        self.last_true_yaw_rad = true_yaw;
        self.learn_xy_bias(gyro_err, dt);

        let set = self.active();
        self.gps_aided = set.velxy_gps && input.gps_healthy;
        self.update_observability(input.horizontal_accel_m_s2, dt);
        self.step_errors(dt);

        if let Some(c) = compass {
            let interval = self
                .last_compass_s
                .map_or(dt, |tc| (t - tc).clamp(MIN_COMPASS_INTERVAL_S, MAX_STEP_S));
            self.last_compass_s = Some(t);
            self.on_compass(c, true_yaw, set.yaw, interval);
        }

        self.push_history(t);
        self.attitude = self.make_attitude(input, gyro);
        self.attitude
    }

    fn initialise(&mut self, input: &StepInput, compass: Option<f64>) {
        self.t_s = Some(input.t_s);
        self.last_true_yaw_rad = input.true_yaw_rad;
        self.yaw_rad = wrap_pi(compass.unwrap_or(input.true_yaw_rad));
        self.history.clear();
        self.push_history(input.t_s);
        let rates = input.true_body_rates_rad_s.map(|r| finite_or(r, 0.0));
        self.attitude = self.make_attitude(input, rates);
    }

    /// Gyro propagation: the estimate moves with the truth plus what the
    /// gyro's bias and the bias estimate get wrong.
    fn predict(&mut self, true_yaw_change: f64, gyro_z_err: f64, dt: f64) {
        self.yaw_rad =
            wrap_pi(self.yaw_rad + true_yaw_change + (gyro_z_err - self.bias_rad_s) * dt);
        let tu = &self.params.tuning;
        let [[p00, p01], [_, p11]] = self.p;
        // P = F P Fᵀ + Q with F = [[1, −dt], [0, 1]].
        let n00 = p00 - 2.0 * dt * p01 + dt * dt * p11 + tu.yaw_process_var_rate * dt;
        let n01 = p01 - dt * p11;
        let n11 = p11 + tu.bias_process_var_rate * dt;
        self.set_covariance(n00, n01, n11);
    }

    fn set_covariance(&mut self, p00: f64, p01: f64, p11: f64) {
        let p00 = finite_or(p00, YAW_VAR_MAX).clamp(YAW_VAR_MIN, YAW_VAR_MAX);
        let p11 = finite_or(p11, BIAS_VAR_MAX).clamp(BIAS_VAR_MIN, BIAS_VAR_MAX);
        let lim = (p00 * p11).sqrt() * 0.999;
        let p01 = finite_or(p01, 0.0).clamp(-lim, lim);
        self.p = [[p00, p01], [p01, p11]];
    }

    fn learn_xy_bias(&mut self, gyro_err: [f64; 3], dt: f64) {
        let a = (dt / 60.0).min(1.0);
        for i in 0..2 {
            self.bias_xy_rad_s[i] += a * (gyro_err[i] - self.bias_xy_rad_s[i]);
        }
    }

    fn update_observability(&mut self, accel_m_s2: f64, dt: f64) {
        let tu = &self.params.tuning;
        let a = finite_or(accel_m_s2, 0.0).abs().min(100.0);
        let info = if self.gps_aided {
            (a / tu.manoeuvre_accel_ref_m_s2).powi(2)
        } else {
            0.0
        };
        let k = (dt / tu.observability_tau_s).min(1.0);
        self.information += k * (info - self.information);
        self.observability = if self.gps_aided {
            self.information / (1.0 + self.information)
        } else {
            0.0
        };
    }

    fn step_errors(&mut self, dt: f64) {
        let tu = &self.params.tuning;
        let (s, tau) = if self.gps_aided {
            (tu.aided_tilt_sigma_rad, tu.aided_tilt_tau_s)
        } else {
            (tu.unaided_tilt_sigma_rad, tu.unaided_tilt_tau_s)
        };
        let (ys, ytau) = (tu.aided_yaw_sigma_rad, tu.aided_yaw_tau_s);
        for e in &mut self.tilt_err {
            e.step(s, tau, dt, &mut self.rng);
        }
        self.aided_yaw_err.step(ys, ytau, dt, &mut self.rng);
    }

    /// One compass sample: bias learning while GPS aids, the yaw reset of a
    /// change to the compass, and compass yaw fusion.
    fn on_compass(&mut self, compass: f64, true_yaw: f64, source: YawSource, interval_s: f64) {
        let tu = &self.params.tuning;
        let compass_error = diff(compass, true_yaw);
        if self.gps_aided {
            // The smoothed information, not this sample's: one hard sample
            // is not a full observation.
            let gain = tu.mag_learn_rate_per_s * self.information * interval_s;
            self.learner.learn(self.yaw_rad, compass_error, gain);
        }
        if source != YawSource::Compass {
            return;
        }
        let residual = wrap_pi(compass_error - self.learner.correction(self.yaw_rad));
        let solution = wrap_pi(true_yaw + residual);
        if self.pending_reset == PendingReset::ToCompass {
            self.reset_yaw_to(solution, tu.compass_yaw_noise_rad.max(ALIGN_ERR_MIN_RAD));
            return;
        }
        let aided_part = if self.gps_aided {
            self.aided_yaw_err.value
        } else {
            0.0
        };
        let target = wrap_pi(true_yaw + (1.0 - self.observability) * residual + aided_part);
        let r = tu.compass_yaw_noise_rad.powi(2);
        let t = self.now_s();
        // The compass is not gated here: EKF3's magnetometer gate is not what
        // this model is calibrated on.
        self.fuse(target, r, t, false);
    }

    fn reset_yaw_to(&mut self, yaw_rad: f64, err_rad: f64) {
        let jump = diff(yaw_rad, self.yaw_rad);
        self.yaw_rad = wrap_pi(yaw_rad);
        for h in &mut self.history {
            h.1 = wrap_pi(h.1 + jump);
        }
        let p11 = self.p[1][1];
        self.set_covariance(err_rad * err_rad, 0.0, p11);
        self.pending_reset = PendingReset::None;
        self.yaw_resets += 1;
    }

    fn yaw_at(&self, t_s: f64) -> f64 {
        let mut prev: Option<(f64, f64)> = None;
        for &(th, yh) in self.history.iter().rev() {
            if th <= t_s {
                return match prev {
                    Some((tn, yn)) if tn > th => lerp(yh, yn, (t_s - th) / (tn - th)),
                    _ => yh,
                };
            }
            prev = Some((th, yh));
        }
        // Older than the buffer: EKF3 holds it at its oldest IMU sample.
        self.history.front().map(|h| h.1).unwrap_or(self.yaw_rad)
    }

    fn push_history(&mut self, t_s: f64) {
        self.history.push_back((t_s, self.yaw_rad));
        while self
            .history
            .front()
            .is_some_and(|&(th, _)| th < t_s - HISTORY_S)
            && self.history.len() > 1
        {
            self.history.pop_front();
        }
    }

    /// Kalman update of yaw and bias with a yaw measurement valid at `t_s`;
    /// returns false when the gate rejects it.
    fn fuse(&mut self, z_rad: f64, r: f64, t_s: f64, gated: bool) -> bool {
        let predicted = self.yaw_at(t_s);
        let nu = diff(z_rad, predicted);
        let [[p00, p01], [_, p11]] = self.p;
        let s = p00 + r;
        let gate = (f64::from(self.params.ek3_yaw_i_gate) / 100.0).max(1.0);
        let ratio = nu * nu / (gate * gate * s);
        if gated {
            self.last_innovation_rad = nu;
            self.last_test_ratio = ratio;
            if ratio > 1.0 && self.in_flight() {
                return false;
            }
        }
        let (k0, k1) = (p00 / s, p01 / s);
        let nu_c = nu.clamp(-INNOVATION_CLAMP_RAD, INNOVATION_CLAMP_RAD);
        let dyaw = k0 * nu_c;
        self.yaw_rad = wrap_pi(self.yaw_rad + dyaw);
        self.bias_rad_s += k1 * nu_c;
        for h in &mut self.history {
            h.1 = wrap_pi(h.1 + dyaw);
        }
        // P − K H P, H = [1, 0].
        self.set_covariance(p00 - k0 * p00, p01 - k0 * p01, p11 - k1 * p01);
        true
    }

    fn in_flight(&self) -> bool {
        match (self.armed_at_s, self.t_s) {
            (Some(a), Some(t)) => t - a >= self.params.tuning.in_flight_after_arm_s,
            _ => false,
        }
    }

    fn make_attitude(&self, input: &StepInput, gyro: [f64; 3]) -> Attitude {
        let roll = finite_or(input.true_roll_rad, 0.0) + self.tilt_err[0].value;
        let pitch = finite_or(input.true_pitch_rad, 0.0) + self.tilt_err[1].value;
        Attitude {
            roll_rad: wrap_pi(roll),
            pitch_rad: pitch.clamp(-PI / 2.0, PI / 2.0),
            yaw_rad: wrap_pi(self.yaw_rad),
            rollspeed_rad_s: gyro[0] - self.bias_xy_rad_s[0],
            pitchspeed_rad_s: gyro[1] - self.bias_xy_rad_s[1],
            yawspeed_rad_s: gyro[2] - self.bias_rad_s,
        }
    }

    /// The yaw error EKF3 ends up with for a VPE, rad: GCS_Common's
    /// `cbrt(c15² + c18² + c20²)` (the parameter when `covariance[0]` is NaN
    /// or the field is absent), AP_VisualOdom's clamp to
    /// `VISO_YAW_M_NSE..1.5` (a NaN becomes the middle of that range, as
    /// ArduPilot's `constrain_float` does), then EKF3's 5° floor.
    pub fn vpe_yaw_error_rad(&self, covariance: Option<&[f64; 21]>) -> f64 {
        let floor = self.params.viso_yaw_m_nse;
        let raw = match covariance {
            Some(c) if !c[0].is_nan() => (c[15] * c[15] + c[18] * c[18] + c[20] * c[20]).cbrt(),
            _ => f64::NAN,
        };
        let clamped = if raw.is_nan() {
            if covariance.is_some_and(|c| !c[0].is_nan()) {
                (floor + VISO_YAW_ERR_MAX_RAD) / 2.0
            } else {
                floor
            }
        } else {
            raw.clamp(floor.min(VISO_YAW_ERR_MAX_RAD), VISO_YAW_ERR_MAX_RAD)
        };
        clamped.max(EXT_NAV_YAW_FLOOR_RAD)
    }

    /// Handles a VISION_POSITION_ESTIMATE.
    pub fn on_vpe(&mut self, vpe: &Vpe) -> VpeOutcome {
        let outcome = self.handle_vpe(vpe);
        self.count(outcome)
    }

    /// Handles an ODOMETRY: GCS_Common's frame check, the health it
    /// refreshes, `VISO_QUAL_MIN`, then the pose as a VPE's.
    pub fn on_odometry(&mut self, odo: &Odometry) -> VpeOutcome {
        let outcome = self.handle_odometry(odo);
        self.count(outcome)
    }

    fn handle_odometry(&mut self, odo: &Odometry) -> VpeOutcome {
        if self.params.viso_type == 0 {
            return VpeOutcome::VisOdomDisabled;
        }
        if odo.frame_id != ODOMETRY_FRAME_ID || odo.child_frame_id != ODOMETRY_CHILD_FRAME_ID {
            return VpeOutcome::WrongFrame;
        }
        let t = if odo.t_s.is_finite() {
            odo.t_s
        } else {
            self.now_s()
        };
        self.last_vpe_handled_s = Some(t);
        if odo.quality < self.params.viso_qual_min {
            return VpeOutcome::BelowQualityMin;
        }
        let [w, x, y, z] = odo.q;
        let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
        let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        let pose = Vpe {
            t_s: t,
            x_m: odo.x_m,
            y_m: odo.y_m,
            z_m: odo.z_m,
            roll_rad: roll,
            pitch_rad: pitch,
            yaw_rad: yaw,
            covariance: Some(odo.pose_covariance),
        };
        self.consume_pose(t, &pose)
    }

    fn count(&mut self, outcome: VpeOutcome) -> VpeOutcome {
        let c = &mut self.counts;
        match outcome {
            VpeOutcome::VisOdomDisabled => c.disabled += 1,
            VpeOutcome::WrongFrame => c.wrong_frame += 1,
            VpeOutcome::BelowQualityMin => c.below_quality_min += 1,
            VpeOutcome::DroppedNan => c.dropped_nan += 1,
            VpeOutcome::TooSoon => c.too_soon += 1,
            VpeOutcome::NoYaw => c.no_yaw += 1,
            VpeOutcome::Ignored => c.ignored += 1,
            VpeOutcome::Aligned => c.aligned += 1,
            VpeOutcome::Fused => c.fused += 1,
            VpeOutcome::Rejected => c.rejected += 1,
        }
        self.last_vpe = Some(outcome);
        outcome
    }

    fn handle_vpe(&mut self, vpe: &Vpe) -> VpeOutcome {
        if self.params.viso_type == 0 {
            return VpeOutcome::VisOdomDisabled;
        }
        // The message's own time can be garbage; the autopilot handles it now.
        let t = if vpe.t_s.is_finite() {
            vpe.t_s
        } else {
            self.now_s()
        };
        // AP_VisualOdom counts every message it hands on, whatever EKF3 does.
        self.last_vpe_handled_s = Some(t);
        self.consume_pose(t, vpe)
    }

    /// A pose AP_VisualOdom passes on to EKF3, handled at `t`.
    fn consume_pose(&mut self, t: f64, vpe: &Vpe) -> VpeOutcome {
        if vpe.x_m.is_nan() || vpe.y_m.is_nan() || vpe.z_m.is_nan() {
            return VpeOutcome::DroppedNan;
        }
        if let Some(last) = self.last_ext_nav_s {
            if t - last < self.params.tuning.ext_nav_min_interval_s {
                return VpeOutcome::TooSoon;
            }
        }
        self.last_ext_nav_s = Some(t);
        if !(vpe.roll_rad.is_finite() && vpe.pitch_rad.is_finite() && vpe.yaw_rad.is_finite()) {
            return VpeOutcome::NoYaw;
        }
        if self.active().yaw != YawSource::ExternalNav {
            return VpeOutcome::Ignored;
        }
        let err = self.vpe_yaw_error_rad(vpe.covariance.as_ref());
        let tu = &self.params.tuning;
        let placed = t - f64::from(self.params.viso_delay_ms) * 1e-3 - tu.filter_step_s / 2.0;
        let z = wrap_pi(vpe.yaw_rad);
        if self.pending_reset == PendingReset::ToExternalNav {
            let jump = diff(z, self.yaw_at(placed));
            self.reset_yaw_to(wrap_pi(self.yaw_rad + jump), err.max(ALIGN_ERR_MIN_RAD));
            return VpeOutcome::Aligned;
        }
        if self.fuse(z, err * err, placed, true) {
            VpeOutcome::Fused
        } else {
            VpeOutcome::Rejected
        }
    }

    /// MAV_CMD_SET_EKF_SOURCE_SET with its `param1`.
    pub fn on_set_source_set(&mut self, param1: f32) -> CommandResult {
        if !(param1.is_finite() && (1.0..4.0).contains(&param1)) {
            return CommandResult::Failed;
        }
        let new = param1 as u8;
        let before = self.active().yaw;
        self.source_set = new;
        let after = self.active().yaw;
        if after != before {
            self.pending_reset = match after {
                YawSource::ExternalNav => PendingReset::ToExternalNav,
                YawSource::Compass => PendingReset::ToCompass,
                _ => PendingReset::None,
            };
        }
        CommandResult::Accepted
    }

    pub fn visodom_healthy(&self) -> bool {
        if self.params.viso_type == 0 {
            return false;
        }
        match self.last_vpe_handled_s {
            Some(last) => self.now_s() - last < self.params.tuning.visodom_timeout_s,
            None => false,
        }
    }

    fn arm_check(&self) -> Result<(), ArmRefusal> {
        if self.params.arming_check && self.params.viso_type != 0 && !self.visodom_healthy() {
            return Err(ArmRefusal::VisOdomNotHealthy);
        }
        Ok(())
    }

    /// An arm request at the current time.
    ///
    /// # Errors
    /// [`ArmRefusal::VisOdomNotHealthy`] with `VISO_TYPE ≠ 0` and no VPE in
    /// the last 300 ms (unless `ARMING_CHECK` is off).
    pub fn on_arm_request(&mut self) -> Result<(), ArmRefusal> {
        self.arm_check()?;
        if self.armed_at_s.is_none() {
            self.armed_at_s = Some(self.now_s());
        }
        Ok(())
    }

    pub fn disarm(&mut self) {
        self.armed_at_s = None;
    }

    pub fn attitude(&self) -> Attitude {
        self.attitude
    }

    pub fn status(&self) -> Ekf3Status {
        Ekf3Status {
            source_set: self.source_set,
            yaw_source: self.active().yaw,
            last_vpe: self.last_vpe,
            vpe_counts: self.counts,
            yaw_resets: self.yaw_resets,
            yaw_reset_pending: self.pending_reset != PendingReset::None,
            visodom_healthy: self.visodom_healthy(),
            armable: self.arm_check().is_ok(),
            armed: self.armed_at_s.is_some(),
            in_flight: self.in_flight(),
            gps_aided: self.gps_aided,
            observability: self.observability,
            yaw_variance_rad2: self.p[0][0],
            gyro_bias_estimate_rad_s: self.bias_rad_s,
            last_innovation_rad: self.last_innovation_rad,
            last_test_ratio: self.last_test_ratio,
            bad_steps: self.bad_steps,
            long_gaps: self.long_gaps,
            bad_compass: self.bad_compass,
        }
    }
}

#[cfg(test)]
#[path = "autopilot_tests.rs"]
mod tests;
