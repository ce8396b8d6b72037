//! The typed samples the estimator reads: SI units or units in the name,
//! times in seconds of the autopilot's boot. The core makes them from
//! MAVLink at its boundary; nothing here knows a MAVLink type.

/// Which compass a magnetometer sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CompassId {
    RawImu,
    ScaledImu2,
    ScaledImu3,
    HighresImu,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagSample {
    /// Autopilot boot time of the sample, when the message carries one.
    pub boot_s: Option<f64>,
    pub compass: CompassId,
    pub field_body_mgauss: [f64; 3],
    /// Body rates from the same IMU message, when it has them.
    pub gyro_rad_s: Option<[f64; 3]>,
}

/// The inertial part of an IMU message (RAW_IMU): body FRD rates and
/// specific force (what an accelerometer measures: `(0, 0, −g)` at rest, level).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Autopilot boot time of the sample, when the message carries one.
    pub boot_s: Option<f64>,
    pub gyro_rad_s: [f64; 3],
    pub specific_force_m_s2: [f64; 3],
}

/// What kind of vehicle the autopilot flies or drives, as far as the
/// estimators care: whether it goes where it points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VehicleKind {
    /// Wheels on the ground: the course over ground is the heading when it drives straight.
    Ground,
    /// Moves along its nose, but a current makes course and heading differ.
    Boat,
    /// Moves along its nose in coordinated flight (but wind makes course and heading differ).
    FixedWing,
    /// A multicopter, a submarine, or not known yet: no assumption.
    #[default]
    Other,
}

impl VehicleKind {
    /// Whether its velocity is along its nose (the centripetal aid to the tilt holds).
    pub fn moves_where_it_points(self) -> bool {
        !matches!(self, VehicleKind::Other)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSample {
    pub boot_s: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
    /// Body z rate (ATTITUDE.yawspeed).
    pub yaw_rate_rad_s: f64,
    /// Rate of change of the yaw angle itself, from the body rates:
    /// ψ̇ = (q sin φ + r cos φ) / cos θ. NaN within 6° of ±90° pitch, where
    /// yaw is not defined.
    pub euler_yaw_rate_rad_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsReport {
    pub boot_s: Option<f64>,
    /// 0 no GPS, 1 no fix, 2 2D, 3 3D, 4 DGPS, 5 RTK float, 6 RTK fixed, 7 static, 8 PPP.
    pub fix_type: u8,
    pub satellites: Option<u8>,
    pub hdop: Option<f64>,
    pub h_acc_m: Option<f64>,
    pub vel_acc_m_s: Option<f64>,
    /// Ground speed, when the receiver reports it.
    pub speed_m_s: Option<f64>,
    /// Course over ground, clockwise from north, when the receiver reports it.
    pub course_rad: Option<f64>,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSample {
    pub boot_s: f64,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
}

/// The simulator's true attitude (SIMSTATE): for evaluation only, never an input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
}
