//! ArduPilot's parameters the model reads ([`Ekf3Params`]) and the numbers
//! calibrated against SITL that shape it ([`Ekf3Tuning`]).

use super::{finite_or, positive_or, DEG};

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

/// Replaces every unusable number by the default's, so the model never
/// computes with a NaN or a negative time constant.
pub(super) fn sanitise(mut p: Ekf3Params) -> Ekf3Params {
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
