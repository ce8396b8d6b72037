//! ArduPilot onboard logs (DataFlash `.bin`), read with the `ardupilot-binlog`
//! crate and turned into the MAVLink messages the autopilot would have
//! streamed, so that replay feeds the core exactly as it does from a tlog.
//!
//! What is read, and what it becomes (all from system 1, component 1):
//! - `MAG` (instance `I` 0, 1, 2; or the older `MAG2`, `MAG3`) → `RAW_IMU`,
//!   `SCALED_IMU2`, `SCALED_IMU3`: MagX/Y/Z, milligauss of the corrected
//!   field, as RAW_IMU's `xmag`; with the gyro and accelerometer of the
//!   newest `IMU` of the same instance (else IMU 0) at or before it. A MAG
//!   before any IMU is skipped and counted, not given a zero gyro.
//! - `ATT` → `ATTITUDE`: Roll/Pitch/Yaw, degrees; body rates from the newest
//!   IMU 0 gyro (NaN before the first).
//! - `GPS` instance 0 with the `GPA` that follows it at the same TimeUS →
//!   `GPS_RAW_INT`: Status (the fix type), NSats, HDop, Lat/Lng (1e-7°), Alt
//!   (m), Spd (m/s), GCrs (°); GPA HAcc (m) and SAcc (m/s).
//! - `BAT` instance 0, or `CURR` → `SYS_STATUS`: Curr, amperes (centiamperes in
//!   the oldest CURR, whose field is an integer).
//! - `SIM` (SITL's truth) → `SIMSTATE`: Roll/Pitch/Yaw, degrees.
//! - `PARM` → `PARAM_VALUE` (as REAL32, the way ArduPilot sends them).
//! - a `HEARTBEAT` of an ArduPilot autopilot once a second of log time, its
//!   vehicle type from the firmware string in `MSG` (`ArduRover`, `ArduCopter`,
//!   `ArduPlane`, `ArduSub`; a Rover with `FRAME_CLASS` 2 is a boat).
//!
//! Times: a message's own time (`time_usec`, `time_boot_ms`) is the entry's
//! TimeUS, boot time as in a tlog; its record time is TimeUS plus the UNIX
//! time of boot, found from the first GPS entry with a 3D fix and a GPS
//! week (GWk, GMS), since the core takes the record time for the date of
//! the magnetic model. A log without one keeps TimeUS as record time.

mod guard;
pub mod writer;

pub use guard::{check_fmt, GuardState, FMT_LEN, FMT_TYPE, MAGIC};
pub use writer::BinWriter;

use std::cell::RefCell;
use std::collections::VecDeque;
use std::io::{self, Read};
use std::rc::Rc;

use ardupilot_binlog::{Entry, FieldValue, Reader};
use mavlink::dialects::ardupilotmega::{
    GpsFixType, MavAutopilot, MavMessage, MavModeFlag, MavParamType, MavState, MavType,
    ATTITUDE_DATA, GPS_RAW_INT_DATA, HEARTBEAT_DATA, PARAM_VALUE_DATA, RAW_IMU_DATA,
    SCALED_IMU2_DATA, SCALED_IMU3_DATA, SIMSTATE_DATA, SYS_STATUS_DATA,
};
use mavlink::MavHeader;

use crate::estimator::angle;
use crate::tlog::TlogStats;
use guard::Guard;

/// The header every message from a .bin carries: the autopilot's.
pub const HEADER: MavHeader = MavHeader {
    system_id: 1,
    component_id: 1,
    sequence: 0,
};

/// Whether these first bytes of a file are a DataFlash log's.
pub fn is_dataflash(head: &[u8]) -> bool {
    head.starts_with(&MAGIC)
}

/// UNIX time of the GPS epoch (1980-01-06), ms, and GPS time's lead over UTC
/// (leap seconds since then, 18 from 2017), ms: ArduPilot's own constants.
pub const GPS_EPOCH_UNIX_MS: i64 = 315_964_800_000;
pub const GPS_LEAP_MS: i64 = 18_000;
pub const MS_PER_WEEK: i64 = 604_800_000;

/// Standard gravity: m/s² per mG is this over 1000.
const G_M_S2: f64 = 9.806_65;

/// Entries the survey reads at least before it settles what it has not found.
const SURVEY_ENTRIES: u64 = 20_000;

/// What a first pass over the log finds, needed before the first message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Survey {
    /// UNIX µs minus TimeUS, from the first GPS entry with a 3D fix and a week.
    pub unix_minus_boot_us: Option<i64>,
    /// From the firmware string in `MSG` (and `FRAME_CLASS`); generic without one.
    pub vehicle: MavType,
    /// The log has `SIM` (SITL's truth) among its first entries.
    pub has_sim: bool,
}

fn instance(e: &Entry, base: &str) -> Option<usize> {
    match e.name.strip_prefix(base)? {
        "" => Some(e.get_f64("I").map_or(0, |i| i.clamp(0.0, 255.0) as usize)),
        "2" => Some(1),
        "3" => Some(2),
        _ => None,
    }
}

fn finite(e: &Entry, field: &str) -> Option<f64> {
    e.get_f64(field).filter(|v| v.is_finite())
}

fn vehicle_of(firmware: &str) -> Option<MavType> {
    let has = |names: &[&str]| names.iter().any(|n| firmware.contains(n));
    Some(if has(&["ArduRover", "APM:Rover"]) {
        MavType::MAV_TYPE_GROUND_ROVER
    } else if has(&["ArduCopter", "APM:Copter"]) {
        MavType::MAV_TYPE_QUADROTOR
    } else if has(&["ArduPlane", "APM:Plane"]) {
        MavType::MAV_TYPE_FIXED_WING
    } else if has(&["ArduSub"]) {
        MavType::MAV_TYPE_SUBMARINE
    } else if has(&["Blimp"]) {
        MavType::MAV_TYPE_AIRSHIP
    } else {
        return None;
    })
}

/// UNIX ms of a GPS week and millisecond of week.
pub fn gps_to_unix_ms(week: i64, ms_of_week: i64) -> i64 {
    GPS_EPOCH_UNIX_MS + week * MS_PER_WEEK + ms_of_week - GPS_LEAP_MS
}

/// Reads entries until the boot time's UNIX time, the vehicle and whether
/// SIM is there are known (or, for what is not found, [`SURVEY_ENTRIES`] on).
///
/// # Errors
/// The input failed before its end.
pub fn survey<R: Read>(input: R) -> io::Result<Survey> {
    let (guard, state) = Guard::new(input);
    let mut unix_minus_boot_us = None;
    let mut firmware = None;
    let mut frame_class = None;
    let mut has_sim = false;
    for (n, entry) in Reader::new(guard).enumerate() {
        let Ok(e) = entry else { continue };
        match e.name.as_str() {
            "SIM" => has_sim = true,
            "MSG" if firmware.is_none() => {
                firmware = e.get_str("Message").and_then(vehicle_of);
            }
            "PARM" if e.get_str("Name") == Some("FRAME_CLASS") => {
                frame_class = finite(&e, "Value");
            }
            _ if unix_minus_boot_us.is_none() && instance(&e, "GPS") == Some(0) => {
                if let (Some(status), Some(week), Some(ms), Some(t)) = (
                    finite(&e, "Status"),
                    finite(&e, "GWk"),
                    finite(&e, "GMS"),
                    e.timestamp_usec,
                ) {
                    if status >= 3.0 && week > 0.0 {
                        let unix_ms = gps_to_unix_ms(week as i64, ms as i64);
                        let boot_us = i64::try_from(t).unwrap_or(i64::MAX);
                        unix_minus_boot_us = Some(unix_ms.saturating_mul(1000) - boot_us);
                    }
                }
            }
            _ => {}
        }
        let settled = n as u64 >= SURVEY_ENTRIES;
        if unix_minus_boot_us.is_some() && (has_sim || settled) && (firmware.is_some() || settled) {
            break;
        }
    }
    if let Some(e) = state.borrow_mut().error.take() {
        return Err(e);
    }
    let vehicle = match firmware {
        Some(MavType::MAV_TYPE_GROUND_ROVER) if frame_class == Some(2.0) => {
            MavType::MAV_TYPE_SURFACE_BOAT
        }
        Some(v) => v,
        None => MavType::MAV_TYPE_GENERIC,
    };
    Ok(Survey {
        unix_minus_boot_us,
        vehicle,
        has_sim,
    })
}

/// An IMU sample: gyro rad/s, accelerometer m/s².
#[derive(Debug, Clone, Copy)]
struct Imu {
    gyro_rad_s: [f64; 3],
    accel_m_s2: [f64; 3],
}

fn to_i16(v: f64) -> i16 {
    v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

fn to_u16(v: f64) -> u16 {
    v.round().clamp(0.0, f64::from(u16::MAX)) as u16
}

fn to_u32(v: f64) -> u32 {
    v.round().clamp(0.0, f64::from(u32::MAX)) as u32
}

fn to_i32(v: f64) -> i32 {
    v.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

fn fix_type(status: f64) -> GpsFixType {
    use GpsFixType::*;
    match status as i64 {
        0 => GPS_FIX_TYPE_NO_GPS,
        2 => GPS_FIX_TYPE_2D_FIX,
        3 => GPS_FIX_TYPE_3D_FIX,
        4 => GPS_FIX_TYPE_DGPS,
        5 => GPS_FIX_TYPE_RTK_FLOAT,
        6 => GPS_FIX_TYPE_RTK_FIXED,
        7 => GPS_FIX_TYPE_STATIC,
        8 => GPS_FIX_TYPE_PPP,
        _ => GPS_FIX_TYPE_NO_FIX,
    }
}

/// Counts of what the conversion left out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Skipped {
    /// MAG entries before any IMU entry (no gyro to send with them).
    pub mag_before_imu: u64,
    /// Entries of a message this reads that lacked a field it needs or held
    /// a value that is not a number.
    pub incomplete: u64,
}

/// Streams a DataFlash log as (record time µs, message) pairs.
pub struct BinReader<R: Read> {
    entries: Reader<Guard<R>>,
    state: Rc<RefCell<GuardState>>,
    survey: Survey,
    queue: VecDeque<(u64, MavMessage)>,
    imu: [Option<Imu>; 3],
    /// A GPS entry waiting for the GPA ArduPilot writes right after it.
    pending_gps: Option<(u64, GPS_RAW_INT_DATA)>,
    next_heartbeat_us: Option<u64>,
    done: bool,
    pub skipped: Skipped,
}

impl<R: Read> BinReader<R> {
    /// A reader over `input`, with what [`survey`] found in the same log.
    pub fn new(input: R, survey: Survey) -> Self {
        let (guard, state) = Guard::new(input);
        BinReader {
            entries: Reader::new(guard),
            state,
            survey,
            queue: VecDeque::new(),
            imu: [None; 3],
            pending_gps: None,
            next_heartbeat_us: None,
            done: false,
            skipped: Skipped::default(),
        }
    }

    /// Input bytes read so far.
    pub fn bytes_read(&self) -> u64 {
        self.state.borrow().bytes
    }

    /// What the guard in front of the crate's reader saw.
    pub fn guard_state(&self) -> GuardState {
        self.state.borrow().counts()
    }

    /// The replay report's `tlog` figures: records are DataFlash records (FMT
    /// included), skipped bytes what did not frame; a .bin has no CRC, no
    /// MAVLink versions and no signatures, so those stay 0.
    pub fn stats(&self) -> TlogStats {
        let s = self.state.borrow();
        TlogStats {
            records: s.records,
            skipped_bytes: s.skipped_bytes,
            ..TlogStats::default()
        }
    }

    fn record_us(&self, boot_us: u64) -> u64 {
        match self.survey.unix_minus_boot_us {
            Some(off) => {
                let t = i128::from(boot_us) + i128::from(off);
                u64::try_from(t.max(0)).unwrap_or(u64::MAX)
            }
            None => boot_us,
        }
    }

    fn push(&mut self, boot_us: u64, msg: MavMessage) {
        if self.next_heartbeat_us.is_none_or(|next| boot_us >= next) {
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: self.survey.vehicle,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            self.queue.push_back((self.record_us(boot_us), hb));
            self.next_heartbeat_us = Some(boot_us.saturating_add(1_000_000));
        }
        self.queue.push_back((self.record_us(boot_us), msg));
    }

    fn flush_gps(&mut self) {
        if let Some((t, gps)) = self.pending_gps.take() {
            self.push(t, MavMessage::GPS_RAW_INT(gps));
        }
    }

    /// The next message, or `None` at the end of the log.
    ///
    /// # Errors
    /// The input failed before its end.
    pub fn next_message(&mut self) -> io::Result<Option<(u64, MavMessage)>> {
        loop {
            if let Some(m) = self.queue.pop_front() {
                return Ok(Some(m));
            }
            if self.done {
                return Ok(None);
            }
            match self.entries.next() {
                Some(Ok(e)) => self.convert(&e),
                // The guard passes only records the reader decodes, so this
                // is the reader's own resynchronisation: nothing to convert.
                Some(Err(_)) => {}
                None => {
                    self.done = true;
                    self.flush_gps();
                    if let Some(e) = self.state.borrow_mut().error.take() {
                        return Err(e);
                    }
                }
            }
        }
    }

    fn convert(&mut self, e: &Entry) {
        let Some(t) = e.timestamp_usec else {
            return;
        };
        if let Some((gps_t, _)) = self.pending_gps {
            if instance(e, "GPA") == Some(0) && gps_t == t {
                if let Some((_, gps)) = self.pending_gps.as_mut() {
                    if let Some(h) = finite(e, "HAcc") {
                        gps.h_acc = to_u32(h * 1000.0);
                    }
                    if let Some(s) = finite(e, "SAcc") {
                        gps.vel_acc = to_u32(s * 1000.0);
                    }
                }
            }
            self.flush_gps();
        }
        let ok = match e.name.as_str() {
            "ATT" => self.attitude(t, e),
            "SIM" => self.sim(t, e),
            "BAT" | "CURR" => self.battery(t, e),
            "PARM" => self.param(t, e),
            _ => {
                if let Some(i) = instance(e, "MAG") {
                    self.mag(t, i, e)
                } else if let Some(i) = instance(e, "IMU") {
                    self.imu(i, e)
                } else if instance(e, "GPS") == Some(0) {
                    self.gps(t, e)
                } else {
                    true
                }
            }
        };
        if !ok {
            self.skipped.incomplete += 1;
        }
    }

    fn imu(&mut self, i: usize, e: &Entry) -> bool {
        let (Some(gx), Some(gy), Some(gz), Some(ax), Some(ay), Some(az)) = (
            finite(e, "GyrX"),
            finite(e, "GyrY"),
            finite(e, "GyrZ"),
            finite(e, "AccX"),
            finite(e, "AccY"),
            finite(e, "AccZ"),
        ) else {
            return false;
        };
        if let Some(slot) = self.imu.get_mut(i) {
            *slot = Some(Imu {
                gyro_rad_s: [gx, gy, gz],
                accel_m_s2: [ax, ay, az],
            });
        }
        true
    }

    fn mag(&mut self, t: u64, i: usize, e: &Entry) -> bool {
        let (Some(x), Some(y), Some(z)) = (finite(e, "MagX"), finite(e, "MagY"), finite(e, "MagZ"))
        else {
            return false;
        };
        let Some(imu) = self.imu.get(i).copied().flatten().or(self.imu[0]) else {
            self.skipped.mag_before_imu += 1;
            return true;
        };
        let [xmag, ymag, zmag] = [x, y, z].map(to_i16);
        let [xgyro, ygyro, zgyro] = imu.gyro_rad_s.map(|g| to_i16(g * 1000.0));
        let [xacc, yacc, zacc] = imu.accel_m_s2.map(|a| to_i16(a / G_M_S2 * 1000.0));
        let time_boot_ms = (t / 1000) as u32;
        let msg = match i {
            0 => MavMessage::RAW_IMU(RAW_IMU_DATA {
                time_usec: t,
                xacc,
                yacc,
                zacc,
                xgyro,
                ygyro,
                zgyro,
                xmag,
                ymag,
                zmag,
                ..Default::default()
            }),
            1 => MavMessage::SCALED_IMU2(SCALED_IMU2_DATA {
                time_boot_ms,
                xacc,
                yacc,
                zacc,
                xgyro,
                ygyro,
                zgyro,
                xmag,
                ymag,
                zmag,
                ..Default::default()
            }),
            2 => MavMessage::SCALED_IMU3(SCALED_IMU3_DATA {
                time_boot_ms,
                xacc,
                yacc,
                zacc,
                xgyro,
                ygyro,
                zgyro,
                xmag,
                ymag,
                zmag,
                ..Default::default()
            }),
            // MAVLink carries three compasses; a fourth has nowhere to go.
            _ => return true,
        };
        self.push(t, msg);
        true
    }

    fn attitude(&mut self, t: u64, e: &Entry) -> bool {
        let (Some(r), Some(p), Some(y)) = (finite(e, "Roll"), finite(e, "Pitch"), finite(e, "Yaw"))
        else {
            return false;
        };
        let rates = self.imu[0].map_or([f32::NAN; 3], |imu| imu.gyro_rad_s.map(|g| g as f32));
        self.push(
            t,
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: (t / 1000) as u32,
                roll: r.to_radians() as f32,
                pitch: p.to_radians() as f32,
                yaw: angle::wrap_pi(y.to_radians()) as f32,
                rollspeed: rates[0],
                pitchspeed: rates[1],
                yawspeed: rates[2],
            }),
        );
        true
    }

    fn gps(&mut self, t: u64, e: &Entry) -> bool {
        let (Some(status), Some(lat), Some(lon)) =
            (finite(e, "Status"), finite(e, "Lat"), finite(e, "Lng"))
        else {
            return false;
        };
        let gps = GPS_RAW_INT_DATA {
            time_usec: t,
            fix_type: fix_type(status),
            lat: to_i32(lat),
            lon: to_i32(lon),
            alt: finite(e, "Alt").map_or(0, |a| to_i32(a * 1000.0)),
            eph: finite(e, "HDop").map_or(u16::MAX, |h| to_u16(h * 100.0)),
            epv: u16::MAX,
            vel: finite(e, "Spd").map_or(u16::MAX, |s| to_u16(s * 100.0)),
            cog: finite(e, "GCrs").map_or(u16::MAX, |c| {
                to_u16(angle::wrap_2pi(c.to_radians()).to_degrees() * 100.0) % 36_000
            }),
            satellites_visible: finite(e, "NSats").map_or(u8::MAX, |n| n.clamp(0.0, 254.0) as u8),
            ..Default::default()
        };
        self.pending_gps = Some((t, gps));
        true
    }

    fn battery(&mut self, t: u64, e: &Entry) -> bool {
        if e.name == "BAT" && e.get_f64("Inst").is_some_and(|i| i != 0.0) {
            return true;
        }
        let current_a = match e.get("Curr") {
            // The oldest CURR logs an integer of centiamperes.
            Some(FieldValue::Int(ca)) => *ca as f64 / 100.0,
            Some(v) => match v.as_f64() {
                Some(a) if a.is_finite() => a,
                _ => return false,
            },
            None => return false,
        };
        self.push(
            t,
            MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                current_battery: to_i16(current_a * 100.0),
                voltage_battery: finite(e, "Volt").map_or(u16::MAX, |v| to_u16(v * 1000.0)),
                battery_remaining: -1,
                ..Default::default()
            }),
        );
        true
    }

    fn sim(&mut self, t: u64, e: &Entry) -> bool {
        let (Some(r), Some(p), Some(y)) = (finite(e, "Roll"), finite(e, "Pitch"), finite(e, "Yaw"))
        else {
            return false;
        };
        self.push(
            t,
            MavMessage::SIMSTATE(SIMSTATE_DATA {
                roll: r.to_radians() as f32,
                pitch: p.to_radians() as f32,
                yaw: angle::wrap_pi(y.to_radians()) as f32,
                lat: finite(e, "Lat").map_or(0, to_i32),
                lng: finite(e, "Lng").map_or(0, to_i32),
                ..Default::default()
            }),
        );
        true
    }

    fn param(&mut self, t: u64, e: &Entry) -> bool {
        let (Some(name), Some(value)) = (e.get_str("Name"), finite(e, "Value")) else {
            return false;
        };
        let mut id = [0u8; 16];
        let n = name.len().min(16);
        id[..n].copy_from_slice(&name.as_bytes()[..n]);
        self.push(
            t,
            MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                param_value: value as f32,
                param_count: 0,
                param_index: u16::MAX,
                param_id: id.into(),
                param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
            }),
        );
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::Message as _;

    /// UNIX µs at boot in these tests (a whole millisecond, as GPS time is).
    const BOOT_UNIX_US: i64 = 1_700_000_000_000_000;

    fn unix(boot_us: u64) -> u64 {
        boot_us + BOOT_UNIX_US as u64
    }

    fn write(msgs: &[(u64, MavMessage)]) -> Vec<u8> {
        let mut w = BinWriter::new(Vec::new(), BOOT_UNIX_US);
        for (t, m) in msgs {
            w.write_message(*t, m).unwrap();
        }
        w.finish().unwrap()
    }

    fn read(bytes: &[u8]) -> (Survey, Vec<(u64, MavMessage)>) {
        let survey = survey(bytes).unwrap();
        let mut r = BinReader::new(bytes, survey);
        let mut out = Vec::new();
        while let Some(m) = r.next_message().unwrap() {
            out.push(m);
        }
        (survey, out)
    }

    fn heartbeat(mavtype: MavType) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn given_what_ardupilot_streams_when_logged_and_read_back_then_values_and_units_survive() {
        let raw = RAW_IMU_DATA {
            time_usec: 10_000_000,
            xacc: 20,
            yacc: -3,
            zacc: -1000,
            xgyro: 100,
            ygyro: -50,
            zgyro: 7,
            xmag: 200,
            ymag: -150,
            zmag: 400,
            ..Default::default()
        };
        let att = ATTITUDE_DATA {
            time_boot_ms: 10_005,
            roll: 0.1,
            pitch: -0.2,
            yaw: -3.0,
            ..Default::default()
        };
        let gps = GPS_RAW_INT_DATA {
            time_usec: 10_010_000,
            fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
            lat: 473_977_000,
            lon: 85_000_000,
            alt: 500_000,
            eph: 120,
            vel: 1234,
            cog: 27_000,
            satellites_visible: 12,
            h_acc: 1500,
            vel_acc: 300,
            ..Default::default()
        };
        let sys = SYS_STATUS_DATA {
            current_battery: 1234,
            voltage_battery: 12_000,
            ..Default::default()
        };
        let sim = SIMSTATE_DATA {
            roll: 0.1,
            pitch: -0.2,
            yaw: -3.0,
            lat: 473_977_000,
            lng: 85_000_000,
            ..Default::default()
        };
        let bytes = write(&[
            (unix(9_990_000), heartbeat(MavType::MAV_TYPE_GROUND_ROVER)),
            (unix(10_000_000), MavMessage::RAW_IMU(raw.clone())),
            (unix(10_005_000), MavMessage::ATTITUDE(att)),
            (unix(10_010_000), MavMessage::GPS_RAW_INT(gps.clone())),
            (unix(10_020_000), MavMessage::SYS_STATUS(sys)),
            (unix(10_030_000), MavMessage::SIMSTATE(sim)),
        ]);
        let (survey, msgs) = read(&bytes);
        assert_eq!(
            survey,
            Survey {
                unix_minus_boot_us: Some(BOOT_UNIX_US),
                vehicle: MavType::MAV_TYPE_GROUND_ROVER,
                has_sim: true,
            }
        );
        let names: Vec<&str> = msgs.iter().map(|(_, m)| m.message_name()).collect();
        assert_eq!(
            names,
            [
                "HEARTBEAT",
                "PARAM_VALUE",
                "RAW_IMU",
                "ATTITUDE",
                "GPS_RAW_INT",
                "SYS_STATUS",
                "SIMSTATE"
            ]
        );
        let close = |a: f32, b: f32, tol: f32| assert!((a - b).abs() <= tol, "{a} vs {b}");
        // Centidegrees: a hundredth of a degree is 1.7e-4 rad.
        let cdeg = 0.01f32.to_radians();
        for (t, m) in &msgs {
            match m {
                MavMessage::PARAM_VALUE(p) => {
                    assert_eq!(p.param_id.to_str().unwrap(), "FRAME_CLASS");
                    assert_eq!(p.param_value, 1.0);
                }
                MavMessage::RAW_IMU(r) => {
                    assert_eq!(*t, unix(10_000_000));
                    assert_eq!(r, &raw);
                }
                MavMessage::ATTITUDE(a) => {
                    assert_eq!(*t, unix(10_005_000));
                    assert_eq!(a.time_boot_ms, 10_005);
                    close(a.roll, 0.1, cdeg);
                    close(a.pitch, -0.2, cdeg);
                    close(a.yaw, -3.0, cdeg);
                    // Body rates: the IMU's gyro, rad/s.
                    close(a.rollspeed, 0.1, 1e-6);
                    close(a.pitchspeed, -0.05, 1e-6);
                    close(a.yawspeed, 0.007, 1e-6);
                }
                MavMessage::GPS_RAW_INT(g) => {
                    assert_eq!(*t, unix(10_010_000));
                    let want = GPS_RAW_INT_DATA {
                        epv: u16::MAX,
                        ..gps
                    };
                    assert_eq!(g, &want);
                }
                MavMessage::SYS_STATUS(s) => {
                    assert_eq!((s.current_battery, s.voltage_battery), (1234, 12_000));
                }
                MavMessage::SIMSTATE(s) => {
                    close(s.roll, 0.1, cdeg);
                    close(s.pitch, -0.2, cdeg);
                    close(s.yaw, -3.0, cdeg);
                    assert_eq!((s.lat, s.lng), (473_977_000, 85_000_000));
                }
                _ => {}
            }
        }
    }

    #[test]
    fn given_a_second_compass_then_it_comes_as_scaled_imu2_and_a_mag_before_any_imu_is_skipped() {
        // The FMT records and the firmware string, then records written by hand.
        let mut w = BinWriter::new(Vec::new(), BOOT_UNIX_US);
        w.write_message(0, &heartbeat(MavType::MAV_TYPE_QUADROTOR))
            .unwrap();
        let mut bytes = w.finish().unwrap();
        let record = |ty: u8, payload: &[u8]| {
            let mut r = vec![MAGIC[0], MAGIC[1], ty];
            r.extend_from_slice(payload);
            r
        };
        let mag = |t: u64, i: u8, x: i16| {
            let mut p = t.to_le_bytes().to_vec();
            p.push(i);
            for v in [x, 0, 0, 0, 0, 0, 0, 0, 0] {
                p.extend_from_slice(&v.to_le_bytes());
            }
            p.push(1);
            p.extend_from_slice(&0u32.to_le_bytes());
            record(0x84, &p)
        };
        let imu = |t: u64| {
            let mut p = t.to_le_bytes().to_vec();
            p.push(0);
            for v in [0.01f32, 0.0, 0.0, 0.0, 0.0, -9.8] {
                p.extend_from_slice(&v.to_le_bytes());
            }
            p.extend_from_slice(&[0; 4 + 4 + 4 + 1 + 1 + 2 + 2]);
            record(0x83, &p)
        };
        bytes.extend(mag(1_000_000, 0, 111));
        bytes.extend(imu(1_010_000));
        bytes.extend(mag(1_020_000, 1, 222));
        let survey = survey(&bytes[..]).unwrap();
        assert_eq!(survey.vehicle, MavType::MAV_TYPE_QUADROTOR);
        assert_eq!(survey.unix_minus_boot_us, None);
        let mut r = BinReader::new(&bytes[..], survey);
        let mut got = Vec::new();
        while let Some((t, m)) = r.next_message().unwrap() {
            got.push((t, m));
        }
        assert_eq!(r.skipped.mag_before_imu, 1);
        let Some((t, MavMessage::SCALED_IMU2(m))) = got.last() else {
            panic!("{got:?}");
        };
        // Without a GPS time, the record time is TimeUS itself.
        assert_eq!(*t, 1_020_000);
        assert_eq!(
            (m.time_boot_ms, m.xmag, m.xgyro, m.zacc),
            (1020, 222, 10, -999)
        );
    }
}
