//! The boundary: MAVLink messages in, typed domain samples out, converted once.
//! Nothing past this module sees a MAVLink type on the input side.
//!
//! Units are SI or written in the name. Times here are the autopilot's own
//! (seconds since its boot, from `time_usec` / `time_boot_ms`); [`BootClock`]
//! maps them onto the core's one clock.

use mavlink::dialects::ardupilotmega::{
    GpsFixType, MavAutopilot, MavMessage, MavParamType, MavType,
};
use mavlink::MavHeader;

use crate::config::CompassSource;
use crate::estimator::heading;
pub use crate::estimator::samples::{
    AttitudeSample, CompassId, GpsReport, ImuSample, MagSample, PositionSample, TruthSample,
    VehicleKind,
};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeartbeatInfo {
    pub system_id: u8,
    pub component_id: u8,
    /// True when the sender says it is an autopilot (not a GCS or companion).
    pub is_autopilot: bool,
    pub is_px4: bool,
    pub is_ardupilot: bool,
    pub vehicle: VehicleKind,
}

/// One domain sample.
#[derive(Debug, Clone, PartialEq)]
pub enum Telemetry {
    Heartbeat(HeartbeatInfo),
    Mag(MagSample),
    Attitude(AttitudeSample),
    Gps(GpsReport),
    Position(PositionSample),
    /// Battery current, amperes (SYS_STATUS).
    Battery {
        current_a: f64,
    },
    Truth(TruthSample),
    /// A PARAM_VALUE: its name and the value field as sent (decode with the
    /// firmware: [`crate::core::check::decode`]).
    Param {
        name: String,
        param_type: MavParamType,
        value: f32,
    },
}

/// Boot times above this are UNIX epoch times, not uptime (about 3 years).
const MAX_PLAUSIBLE_BOOT_S: f64 = 1.0e8;

fn boot_from_us(us: u64) -> Option<f64> {
    let s = us as f64 * 1e-6;
    (s > 0.0 && s < MAX_PLAUSIBLE_BOOT_S).then_some(s)
}

fn boot_from_ms(ms: u32) -> f64 {
    ms as f64 * 1e-3
}

fn mag_vector(x: f64, y: f64, z: f64) -> Option<[f64; 3]> {
    // An all-zero vector is how ArduPilot says "no such compass".
    if x == 0.0 && y == 0.0 && z == 0.0 {
        None
    } else {
        Some([x, y, z])
    }
}

/// A magnetometer sample from an integer IMU message (mG, mrad/s).
fn scaled_mag(
    boot_s: Option<f64>,
    compass: CompassId,
    mag_mgauss: [i16; 3],
    gyro_mrad_s: [i16; 3],
) -> Option<Telemetry> {
    let [x, y, z] = mag_mgauss.map(f64::from);
    Some(Telemetry::Mag(MagSample {
        boot_s,
        compass,
        field_body_mgauss: mag_vector(x, y, z)?,
        gyro_rad_s: Some(gyro_mrad_s.map(|g| f64::from(g) * 1e-3)),
    }))
}

/// Converts one message into a domain sample, or `None` for messages the
/// bridge does not read. Compass selection happens later, in the core.
pub fn from_mavlink(header: &MavHeader, msg: &MavMessage) -> Option<Telemetry> {
    let t = match msg {
        MavMessage::HEARTBEAT(h) => Telemetry::Heartbeat(HeartbeatInfo {
            system_id: header.system_id as u8,
            component_id: header.component_id,
            is_autopilot: h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
                && !matches!(
                    h.mavtype,
                    MavType::MAV_TYPE_GCS
                        | MavType::MAV_TYPE_ONBOARD_CONTROLLER
                        | MavType::MAV_TYPE_GIMBAL
                        | MavType::MAV_TYPE_CAMERA
                        | MavType::MAV_TYPE_ADSB
                ),
            is_px4: h.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4,
            is_ardupilot: h.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            vehicle: vehicle_kind(h.mavtype),
        }),
        MavMessage::RAW_IMU(m) => scaled_mag(
            boot_from_us(m.time_usec),
            CompassId::RawImu,
            [m.xmag, m.ymag, m.zmag],
            [m.xgyro, m.ygyro, m.zgyro],
        )?,
        MavMessage::SCALED_IMU2(m) => scaled_mag(
            Some(boot_from_ms(m.time_boot_ms)),
            CompassId::ScaledImu2,
            [m.xmag, m.ymag, m.zmag],
            [m.xgyro, m.ygyro, m.zgyro],
        )?,
        MavMessage::SCALED_IMU3(m) => scaled_mag(
            Some(boot_from_ms(m.time_boot_ms)),
            CompassId::ScaledImu3,
            [m.xmag, m.ymag, m.zmag],
            [m.xgyro, m.ygyro, m.zgyro],
        )?,
        MavMessage::HIGHRES_IMU(m) => {
            // PX4 sends gauss; fields_updated bits 6..8 say the mag axes are fresh.
            if m.fields_updated.bits() & 0b1_1100_0000 == 0 && m.fields_updated.bits() != 0 {
                return None;
            }
            Telemetry::Mag(MagSample {
                boot_s: boot_from_us(m.time_usec),
                compass: CompassId::HighresImu,
                field_body_mgauss: mag_vector(
                    m.xmag as f64 * 1000.0,
                    m.ymag as f64 * 1000.0,
                    m.zmag as f64 * 1000.0,
                )?,
                gyro_rad_s: Some([m.xgyro as f64, m.ygyro as f64, m.zgyro as f64]),
            })
        }
        MavMessage::ATTITUDE(m) => Telemetry::Attitude(AttitudeSample {
            boot_s: boot_from_ms(m.time_boot_ms),
            roll_rad: m.roll as f64,
            pitch_rad: m.pitch as f64,
            yaw_rad: m.yaw as f64,
            yaw_rate_rad_s: m.yawspeed as f64,
            euler_yaw_rate_rad_s: euler_yaw_rate(
                m.roll as f64,
                m.pitch as f64,
                m.pitchspeed as f64,
                m.yawspeed as f64,
            ),
        }),
        MavMessage::GPS_RAW_INT(m) => Telemetry::Gps(GpsReport {
            boot_s: boot_from_us(m.time_usec),
            fix_type: fix_type_number(m.fix_type),
            satellites: (m.satellites_visible != 255).then_some(m.satellites_visible),
            hdop: (m.eph != u16::MAX).then_some(m.eph as f64 / 100.0),
            // Zero is what a sender without the extension fields leaves there.
            h_acc_m: (m.h_acc != 0).then_some(m.h_acc as f64 / 1000.0),
            vel_acc_m_s: (m.vel_acc != 0).then_some(m.vel_acc as f64 / 1000.0),
            speed_m_s: (m.vel != u16::MAX).then_some(m.vel as f64 / 100.0),
            course_rad: (m.cog != u16::MAX).then_some((m.cog as f64 / 100.0).to_radians()),
            lat_deg: m.lat as f64 * 1e-7,
            lon_deg: m.lon as f64 * 1e-7,
            alt_m: m.alt as f64 / 1000.0,
        }),
        MavMessage::GLOBAL_POSITION_INT(m) => Telemetry::Position(PositionSample {
            boot_s: boot_from_ms(m.time_boot_ms),
            lat_deg: m.lat as f64 * 1e-7,
            lon_deg: m.lon as f64 * 1e-7,
            alt_m: m.alt as f64 / 1000.0,
        }),
        MavMessage::SYS_STATUS(m) if m.current_battery >= 0 => Telemetry::Battery {
            current_a: m.current_battery as f64 / 100.0,
        },
        MavMessage::PARAM_VALUE(m) => Telemetry::Param {
            name: m.param_id.to_str().ok()?.to_string(),
            param_type: m.param_type,
            value: m.param_value,
        },
        MavMessage::SIMSTATE(m) => Telemetry::Truth(TruthSample {
            roll_rad: m.roll as f64,
            pitch_rad: m.pitch as f64,
            yaw_rad: m.yaw as f64,
        }),
        _ => return None,
    };
    Some(t)
}

/// mG to m/s²: RAW_IMU's accelerometer unit is a thousandth of standard gravity.
const MG_TO_M_S2: f64 = 9.806_65e-3;

/// The inertial part of an IMU message: RAW_IMU's gyro (mrad/s) and
/// accelerometer (mG), HIGHRES_IMU's (rad/s, m/s²). `None` for other messages.
/// Which of them the core uses is its choice, as for the compass.
pub fn imu_from_mavlink(msg: &MavMessage) -> Option<(CompassId, ImuSample)> {
    match msg {
        MavMessage::RAW_IMU(m) => Some((
            CompassId::RawImu,
            ImuSample {
                boot_s: boot_from_us(m.time_usec),
                gyro_rad_s: [m.xgyro, m.ygyro, m.zgyro].map(|g| f64::from(g) * 1e-3),
                specific_force_m_s2: [m.xacc, m.yacc, m.zacc].map(|a| f64::from(a) * MG_TO_M_S2),
            },
        )),
        MavMessage::HIGHRES_IMU(m) => Some((
            CompassId::HighresImu,
            ImuSample {
                boot_s: boot_from_us(m.time_usec),
                gyro_rad_s: [m.xgyro, m.ygyro, m.zgyro].map(f64::from),
                specific_force_m_s2: [m.xacc, m.yacc, m.zacc].map(f64::from),
            },
        )),
        _ => None,
    }
}

fn vehicle_kind(t: MavType) -> VehicleKind {
    use MavType::*;
    match t {
        MAV_TYPE_GROUND_ROVER => VehicleKind::Ground,
        MAV_TYPE_SURFACE_BOAT => VehicleKind::Boat,
        MAV_TYPE_FIXED_WING | MAV_TYPE_FLAPPING_WING | MAV_TYPE_KITE | MAV_TYPE_PARAFOIL => {
            VehicleKind::FixedWing
        }
        _ => VehicleKind::Other,
    }
}

/// ψ̇ from roll, pitch and the body rates q, r; NaN beyond about ±84° pitch.
fn euler_yaw_rate(roll: f64, pitch: f64, q: f64, r: f64) -> f64 {
    heading::euler_yaw_rate_rad_s(q, r, roll, pitch, 0.1).unwrap_or(f64::NAN)
}

fn fix_type_number(f: GpsFixType) -> u8 {
    use GpsFixType::*;
    match f {
        GPS_FIX_TYPE_NO_GPS => 0,
        GPS_FIX_TYPE_NO_FIX => 1,
        GPS_FIX_TYPE_2D_FIX => 2,
        GPS_FIX_TYPE_3D_FIX => 3,
        GPS_FIX_TYPE_DGPS => 4,
        GPS_FIX_TYPE_RTK_FLOAT => 5,
        GPS_FIX_TYPE_RTK_FIXED => 6,
        GPS_FIX_TYPE_STATIC => 7,
        GPS_FIX_TYPE_PPP => 8,
    }
}

/// Whether a sample of this compass is the one configured.
pub fn compass_matches(source: CompassSource, id: CompassId, px4: bool, raw_seen: bool) -> bool {
    match source {
        CompassSource::Auto => match id {
            CompassId::RawImu => true,
            // ArduPilot's HIGHRES_IMU mag scaling is wrong: only PX4's is used.
            CompassId::HighresImu => px4 && !raw_seen,
            _ => false,
        },
        CompassSource::RawImu => id == CompassId::RawImu,
        CompassSource::ScaledImu2 => id == CompassId::ScaledImu2,
        CompassSource::ScaledImu3 => id == CompassId::ScaledImu3,
        CompassSource::HighresImu => id == CompassId::HighresImu,
    }
}

/// Maps the autopilot's boot time onto the core's clock, which never goes
/// backwards: a reboot (boot time falling by more than [`BootClock::REBOOT_S`])
/// starts a new epoch that continues from the last time seen.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct BootClock {
    /// Core time minus boot time in the current epoch.
    offset_s: f64,
    /// Latest boot time seen in this epoch.
    last_boot_s: Option<f64>,
    /// Latest core time handed out.
    now_s: f64,
    /// Record (receive) time of the latest mapped sample, UNIX µs.
    last_recv_us: u64,
    pub reboots: u32,
}

impl BootClock {
    /// Boot time falling by more than this is a reboot, not reordering.
    pub const REBOOT_S: f64 = 2.0;

    /// Maps a boot time received at `recv_us` (UNIX µs, the record or arrival time).
    pub fn map(&mut self, boot_s: f64, recv_us: u64) -> f64 {
        match self.last_boot_s {
            None => {
                self.offset_s = self.now_s - boot_s;
                self.last_boot_s = Some(boot_s);
            }
            Some(last) if boot_s < last - Self::REBOOT_S => {
                let since = recv_us.saturating_sub(self.last_recv_us) as f64 * 1e-6;
                self.offset_s = self.now_s + since.min(60.0) - boot_s;
                self.last_boot_s = Some(boot_s);
                self.reboots += 1;
            }
            Some(last) if boot_s > last => self.last_boot_s = Some(boot_s),
            Some(_) => {}
        }
        let t = boot_s + self.offset_s;
        if t > self.now_s {
            self.now_s = t;
        }
        self.last_recv_us = self.last_recv_us.max(recv_us);
        t
    }

    /// The latest core time.
    pub fn now_s(&self) -> f64 {
        self.now_s
    }

    /// The autopilot boot time that corresponds to core time `t_s`.
    pub fn to_boot_s(&self, t_s: f64) -> f64 {
        t_s - self.offset_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_is_monotonic_across_a_reboot() {
        let mut c = BootClock::default();
        let a = c.map(100.0, 1_000_000);
        let b = c.map(101.0, 2_000_000);
        assert_eq!(b - a, 1.0);
        // Reboot: boot time restarts at 0.5 s, three seconds of records later.
        let r = c.map(0.5, 5_000_000);
        assert_eq!(c.reboots, 1);
        assert!((r - (b + 3.0)).abs() < 1e-9, "{r} vs {b}");
        let s = c.map(1.5, 6_000_000);
        assert!((s - r - 1.0).abs() < 1e-9);
    }

    #[test]
    fn small_reordering_is_not_a_reboot() {
        let mut c = BootClock::default();
        c.map(100.0, 0);
        let t = c.map(99.5, 0);
        assert_eq!(c.reboots, 0);
        assert!((c.now_s() - t - 0.5).abs() < 1e-9);
    }

    #[test]
    fn zero_field_means_no_compass() {
        use mavlink::dialects::ardupilotmega::RAW_IMU_DATA;
        let h = MavHeader::default();
        let m = MavMessage::RAW_IMU(RAW_IMU_DATA::default());
        assert_eq!(from_mavlink(&h, &m), None);
    }

    #[test]
    fn given_raw_imu_when_converted_then_the_inertial_part_is_in_si_units() {
        use mavlink::dialects::ardupilotmega::RAW_IMU_DATA;
        let m = MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: 2_000_000,
            xgyro: 100,
            zgyro: -50,
            zacc: -1000,
            xacc: 20,
            ..Default::default()
        });
        let (id, imu) = imu_from_mavlink(&m).unwrap();
        assert_eq!(id, CompassId::RawImu);
        assert_eq!(imu.boot_s, Some(2.0));
        assert!(
            (imu.gyro_rad_s[0] - 0.1).abs() < 1e-12 && (imu.gyro_rad_s[2] + 0.05).abs() < 1e-12
        );
        assert!((imu.specific_force_m_s2[2] + 9.80665).abs() < 1e-9);
        assert!((imu.specific_force_m_s2[0] - 0.196133).abs() < 1e-9);
    }
}
