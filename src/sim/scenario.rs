//! The four scenarios: where and when they run, what vehicle flies or drives
//! them, the message rates, and the error-model ranges.

use std::f64::consts::TAU;
use std::fmt;
use std::str::FromStr;

use mavlink::dialects::ardupilotmega::MavType;

use super::magnetometer::{ErrorTarget, MagRanges};
use super::vehicles::{
    Copter, CopterParams, GroundParams, GroundVehicle, Plane, PlaneParams, Track, Vehicle,
};
use crate::estimator::rng::Xoshiro256;

/// A simulated run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Scenario {
    /// A car on a closed 1.2 km track near Munich, 120 s a lap at
    /// 8.8–10.9 m/s, level; raw heading error peak ≈ 15°, RMS ≈ 7°.
    CarLoop,
    /// A rover driving figure-eights near Tromsø (inclination ≈ 78°, weak
    /// horizontal field): soft iron dominant, RMS ≈ 13°, ≈ 1° of heading noise.
    Figure8,
    /// A quadcopter at ArduPilot's SITL home: take-off, a crosshatch
    /// lawnmower survey at 8 m/s (banked U-turns, hover turns, sideways
    /// steps), landing; interference proportional to battery current.
    CopterSurvey,
    /// A fixed-wing at the SITL home: banked orbits (30–45°) and straight legs.
    PlaneOrbit,
    /// A rover at the SITL home (inclination −66°) driving S-curves and
    /// loops at about 3 m/s, turn rates up to 87°/s: hard manoeuvring, which
    /// is what lets EKF3 see most of its compass's error. Raw heading error
    /// ≈ 10° RMS.
    RoverCourse,
    /// The same rover and compass, driven gently: slow S-curves and steady
    /// turns, ≤ 20°/s. EKF3's yaw keeps most of the compass's error.
    RoverGentle,
}

impl Scenario {
    pub const ALL: [Scenario; 4] = [
        Scenario::CarLoop,
        Scenario::Figure8,
        Scenario::CopterSurvey,
        Scenario::PlaneOrbit,
    ];

    /// The courses made for the autopilot model (kept out of [`Self::ALL`],
    /// whose logs the bundled fixtures and their figures are made of).
    pub const COURSES: [Scenario; 2] = [Scenario::RoverCourse, Scenario::RoverGentle];

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::CarLoop => "car-loop",
            Scenario::Figure8 => "figure8",
            Scenario::CopterSurvey => "copter-survey",
            Scenario::PlaneOrbit => "plane-orbit",
            Scenario::RoverCourse => "rover-course",
            Scenario::RoverGentle => "rover-gentle",
        }
    }

    /// The EKF3 model's parameters for this vehicle.
    pub fn ekf3_params(self) -> super::autopilot::Ekf3Params {
        match self {
            Scenario::CopterSurvey => super::autopilot::Ekf3Params::copter(),
            _ => super::autopilot::Ekf3Params::rover(),
        }
    }

    /// Duration when [`super::SimOptions::seconds`] is `None`, s.
    pub fn default_seconds(self) -> f64 {
        600.0
    }
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A scenario name that is not one of [`Scenario::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown scenario `{name}`: expected one of car-loop, figure8, copter-survey, plane-orbit, rover-course, rover-gentle")]
pub struct ParseScenarioError {
    pub name: String,
}

impl FromStr for Scenario {
    type Err = ParseScenarioError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Scenario::ALL
            .into_iter()
            .chain(Scenario::COURSES)
            .find(|sc| sc.name() == s)
            .ok_or_else(|| ParseScenarioError {
                name: s.to_string(),
            })
    }
}

impl serde::Serialize for Scenario {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

/// Message rates, Hz. Each divides the internal tick rate.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rates {
    pub(crate) heartbeat: u32,
    pub(crate) sys_status: u32,
    pub(crate) gps_raw_int: u32,
    pub(crate) global_position_int: u32,
    /// ATTITUDE and SIMSTATE.
    pub(crate) attitude: u32,
    pub(crate) raw_imu: u32,
}

/// Inertial sensor quality.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ImuSpec {
    pub(crate) gyro_noise_mrad_s: f64,
    /// Residual bias after the boot calibration: |b| < this per axis.
    pub(crate) gyro_bias_mrad_s: f64,
    /// Includes vibration.
    pub(crate) accel_noise_mg: f64,
    pub(crate) accel_bias_mg: f64,
}

/// A battery whose current the autopilot measures.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BatterySpec {
    pub(crate) cells: f64,
    pub(crate) capacity_mah: f64,
    pub(crate) internal_ohm: f64,
}

/// Everything fixed about a scenario.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ScenarioSpec {
    pub(crate) lat_deg: f64,
    pub(crate) lon_deg: f64,
    /// Ground (home) altitude above mean sea level, m.
    pub(crate) alt_msl_m: f64,
    /// Height of the geoid above the ellipsoid, m (GPS_RAW_INT.alt_ellipsoid).
    pub(crate) geoid_m: f64,
    /// UTC date and time of the first record: (year, month 1–12, day, seconds of day).
    pub(crate) start: (i32, u8, u8, u32),
    /// Autopilot uptime at the first record, s.
    pub(crate) boot_offset_s: f64,
    pub(crate) mav_type: MavType,
    pub(crate) rates: Rates,
    pub(crate) mag: MagRanges,
    pub(crate) imu: ImuSpec,
    /// None: SYS_STATUS.current_battery = −1.
    pub(crate) battery: Option<BatterySpec>,
}

const fn deg(d: f64) -> f64 {
    d * (std::f64::consts::PI / 180.0)
}

impl Scenario {
    pub(crate) fn spec(self) -> ScenarioSpec {
        match self {
            Scenario::CarLoop => ScenarioSpec {
                lat_deg: 48.1,
                lon_deg: 11.6,
                alt_msl_m: 520.0,
                geoid_m: 47.0,
                start: (2025, 6, 1, 10 * 3600),
                boot_offset_s: 41.37,
                mav_type: MavType::MAV_TYPE_GROUND_ROVER,
                rates: Rates {
                    heartbeat: 1,
                    sys_status: 1,
                    gps_raw_int: 5,
                    global_position_int: 5,
                    attitude: 10,
                    raw_imu: 10,
                },
                mag: MagRanges {
                    hard_xy_mg: (15.0, 60.0),
                    hard_z_mg: (40.0, 150.0),
                    soft_diag: 0.06,
                    soft_xy: 0.03,
                    soft_z: (0.0, 0.015),
                    nonortho: 0.005,
                    mount_yaw_deg: (1.0, 3.0),
                    mount_tilt_deg: 0.3,
                    current_mg_per_a: (0.0, 0.0),
                    nominal_current_a: 0.0,
                    noise_heading_deg: 0.25,
                    drift_sigma_mg: 2.0,
                    drift_tau_s: 300.0,
                    target: ErrorTarget::PeakDeg(12.5, 14.5),
                    max_rms_to_peak: 0.52,
                },
                imu: ImuSpec {
                    gyro_noise_mrad_s: 1.0,
                    gyro_bias_mrad_s: 0.8,
                    accel_noise_mg: 15.0,
                    accel_bias_mg: 8.0,
                },
                battery: None,
            },
            Scenario::Figure8 => ScenarioSpec {
                lat_deg: 69.68,
                lon_deg: 18.94,
                alt_msl_m: 10.0,
                geoid_m: 30.0,
                start: (2025, 6, 1, 11 * 3600),
                boot_offset_s: 63.12,
                mav_type: MavType::MAV_TYPE_GROUND_ROVER,
                rates: Rates {
                    heartbeat: 1,
                    sys_status: 1,
                    gps_raw_int: 5,
                    global_position_int: 5,
                    attitude: 20,
                    raw_imu: 25,
                },
                mag: MagRanges {
                    hard_xy_mg: (3.0, 10.0),
                    hard_z_mg: (20.0, 80.0),
                    soft_diag: 0.06,
                    soft_xy: 0.04,
                    soft_z: (0.02, 0.05),
                    nonortho: 0.005,
                    mount_yaw_deg: (1.0, 3.0),
                    mount_tilt_deg: 0.3,
                    current_mg_per_a: (0.0, 0.0),
                    nominal_current_a: 0.0,
                    noise_heading_deg: 1.0,
                    drift_sigma_mg: 1.5,
                    drift_tau_s: 300.0,
                    target: ErrorTarget::RmsDeg(12.0, 14.0),
                    max_rms_to_peak: 1.0,
                },
                imu: ImuSpec {
                    gyro_noise_mrad_s: 1.2,
                    gyro_bias_mrad_s: 0.8,
                    accel_noise_mg: 12.0,
                    accel_bias_mg: 8.0,
                },
                battery: None,
            },
            Scenario::CopterSurvey => ScenarioSpec {
                lat_deg: -35.3632,
                lon_deg: 149.1652,
                alt_msl_m: 584.0,
                geoid_m: 20.0,
                start: (2025, 6, 1, 9 * 3600 + 1800),
                boot_offset_s: 28.64,
                mav_type: MavType::MAV_TYPE_QUADROTOR,
                rates: Rates {
                    heartbeat: 1,
                    sys_status: 2,
                    gps_raw_int: 5,
                    global_position_int: 5,
                    attitude: 10,
                    raw_imu: 50,
                },
                mag: MagRanges {
                    hard_xy_mg: (20.0, 80.0),
                    hard_z_mg: (30.0, 100.0),
                    soft_diag: 0.04,
                    soft_xy: 0.025,
                    soft_z: (0.0, 0.025),
                    nonortho: 0.005,
                    mount_yaw_deg: (1.0, 3.0),
                    mount_tilt_deg: 0.5,
                    current_mg_per_a: (0.4, 1.2),
                    nominal_current_a: 17.0,
                    noise_heading_deg: 0.35,
                    drift_sigma_mg: 2.0,
                    drift_tau_s: 300.0,
                    target: ErrorTarget::RmsDeg(9.5, 11.5),
                    max_rms_to_peak: 1.0,
                },
                imu: ImuSpec {
                    gyro_noise_mrad_s: 3.0,
                    gyro_bias_mrad_s: 1.0,
                    accel_noise_mg: 40.0,
                    accel_bias_mg: 10.0,
                },
                battery: Some(BatterySpec {
                    cells: 4.0,
                    capacity_mah: 5200.0,
                    internal_ohm: 0.012,
                }),
            },
            Scenario::RoverCourse | Scenario::RoverGentle => ScenarioSpec {
                lat_deg: -35.3632,
                lon_deg: 149.1652,
                alt_msl_m: 584.0,
                geoid_m: 20.0,
                start: (2025, 6, 1, 8 * 3600),
                boot_offset_s: 52.4,
                mav_type: MavType::MAV_TYPE_GROUND_ROVER,
                rates: Rates {
                    heartbeat: 1,
                    sys_status: 1,
                    gps_raw_int: 5,
                    global_position_int: 5,
                    attitude: 10,
                    raw_imu: 20,
                },
                // Hard and soft iron after boot, as in the SITL runs: ≈ 10°
                // RMS, 20–25° peak.
                mag: MagRanges {
                    hard_xy_mg: (20.0, 70.0),
                    hard_z_mg: (30.0, 100.0),
                    soft_diag: 0.06,
                    soft_xy: 0.03,
                    soft_z: (0.0, 0.02),
                    nonortho: 0.005,
                    mount_yaw_deg: (1.0, 3.0),
                    mount_tilt_deg: 0.3,
                    current_mg_per_a: (0.0, 0.0),
                    nominal_current_a: 0.0,
                    noise_heading_deg: 0.3,
                    drift_sigma_mg: 1.5,
                    drift_tau_s: 300.0,
                    target: ErrorTarget::RmsDeg(9.5, 11.5),
                    max_rms_to_peak: 1.0,
                },
                imu: ImuSpec {
                    gyro_noise_mrad_s: 1.2,
                    gyro_bias_mrad_s: 0.8,
                    accel_noise_mg: 15.0,
                    accel_bias_mg: 8.0,
                },
                battery: None,
            },
            Scenario::PlaneOrbit => ScenarioSpec {
                lat_deg: -35.3632,
                lon_deg: 149.1652,
                alt_msl_m: 584.0,
                geoid_m: 20.0,
                start: (2025, 6, 1, 14 * 3600),
                boot_offset_s: 35.9,
                mav_type: MavType::MAV_TYPE_FIXED_WING,
                rates: Rates {
                    heartbeat: 1,
                    sys_status: 1,
                    gps_raw_int: 5,
                    global_position_int: 5,
                    attitude: 20,
                    raw_imu: 25,
                },
                mag: MagRanges {
                    hard_xy_mg: (10.0, 50.0),
                    hard_z_mg: (20.0, 60.0),
                    soft_diag: 0.04,
                    soft_xy: 0.025,
                    soft_z: (0.0, 0.025),
                    nonortho: 0.005,
                    mount_yaw_deg: (1.0, 3.0),
                    mount_tilt_deg: 0.5,
                    current_mg_per_a: (0.05, 0.15),
                    nominal_current_a: 10.0,
                    noise_heading_deg: 0.3,
                    drift_sigma_mg: 2.0,
                    drift_tau_s: 300.0,
                    target: ErrorTarget::RmsDeg(6.0, 8.0),
                    max_rms_to_peak: 1.0,
                },
                imu: ImuSpec {
                    gyro_noise_mrad_s: 2.0,
                    gyro_bias_mrad_s: 1.0,
                    accel_noise_mg: 25.0,
                    accel_bias_mg: 10.0,
                },
                battery: Some(BatterySpec {
                    cells: 4.0,
                    capacity_mah: 4000.0,
                    internal_ohm: 0.015,
                }),
            },
        }
    }

    /// The vehicle, with its mission drawn from `rng`.
    pub(crate) fn vehicle(self, duration_s: f64, dt: f64, rng: &mut Xoshiro256) -> Vehicle {
        match self {
            Scenario::CarLoop => Vehicle::Ground(Box::new(GroundVehicle::new(GroundParams {
                track: Track::RoundedRect {
                    long_m: 200.0,
                    short_m: 100.0,
                    corner_m: 150.0,
                },
                course0_rad: rng.uniform(0.0, TAU),
                start_delay_s: 5.0,
                cruise_m_s: 10.9,
                turn_slowdown_m_s: 2.1,
                roll_per_lat_acc: deg(0.6),
                pitch_per_long_acc: deg(0.3),
                road_roll_rad: deg(0.3),
                road_pitch_rad: deg(0.2),
                road_hz: 1.6,
            }))),
            Scenario::Figure8 => Vehicle::Ground(Box::new(GroundVehicle::new(GroundParams {
                track: Track::FigureEight { lobe_m: 130.0 },
                course0_rad: rng.uniform(0.0, TAU),
                start_delay_s: 5.0,
                cruise_m_s: 4.5,
                turn_slowdown_m_s: 1.0,
                roll_per_lat_acc: deg(0.8),
                pitch_per_long_acc: deg(0.4),
                road_roll_rad: deg(0.25),
                road_pitch_rad: deg(0.2),
                road_hz: 2.0,
            }))),
            Scenario::CopterSurvey => {
                let wind_dir = rng.uniform(0.0, TAU);
                let wind_speed = rng.uniform(1.5, 3.0);
                Vehicle::Copter(Box::new(Copter::new(
                    CopterParams {
                        cycle_s: self.default_seconds(),
                        survey_heading_rad: rng.uniform(0.0, TAU),
                        initial_yaw_rad: rng.uniform(-std::f64::consts::PI, std::f64::consts::PI),
                        wind_ned_m_s: [wind_speed * wind_dir.cos(), wind_speed * wind_dir.sin()],
                        hover_current_a: rng.uniform(15.0, 18.0),
                    },
                    dt,
                    rng,
                )))
            }
            Scenario::RoverCourse => Vehicle::Ground(Box::new(GroundVehicle::new(GroundParams {
                // 87°/s at the S-curves' peaks (0.5 /m at 3.0 m/s), 46°/s in
                // the loops.
                track: Track::Course {
                    s_wave_m: 18.0,
                    s_curvature: 0.5,
                    s_waves: 3,
                    loop_m: 56.5,
                    loop_turn_rad: deg(405.0),
                },
                course0_rad: rng.uniform(0.0, TAU),
                start_delay_s: 5.0,
                cruise_m_s: 3.5,
                turn_slowdown_m_s: 0.5,
                roll_per_lat_acc: deg(0.8),
                pitch_per_long_acc: deg(0.4),
                road_roll_rad: deg(0.25),
                road_pitch_rad: deg(0.2),
                road_hz: 2.0,
            }))),
            Scenario::RoverGentle => Vehicle::Ground(Box::new(GroundVehicle::new(GroundParams {
                // 16°/s in the S-curves, 17°/s in the steady turns.
                track: Track::Course {
                    s_wave_m: 72.0,
                    s_curvature: 0.093,
                    s_waves: 2,
                    loop_m: 141.0,
                    loop_turn_rad: deg(405.0),
                },
                course0_rad: rng.uniform(0.0, TAU),
                start_delay_s: 5.0,
                cruise_m_s: 3.0,
                turn_slowdown_m_s: 0.1,
                roll_per_lat_acc: deg(0.8),
                pitch_per_long_acc: deg(0.4),
                road_roll_rad: deg(0.25),
                road_pitch_rad: deg(0.2),
                road_hz: 2.0,
            }))),
            Scenario::PlaneOrbit => Vehicle::Plane(Box::new(Plane::new(
                PlaneParams {
                    course0_rad: rng.uniform(0.0, TAU),
                    altitude_agl_m: 100.0,
                    duration_s,
                },
                dt,
                rng,
            ))),
        }
    }
}
