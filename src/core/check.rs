//! Whether the autopilot is set up to use our heading, sans-I/O: which
//! parameters decide it ([`wanted`]), reading them by name with retries
//! ([`ParamReader`]), and what each one's value means ([`findings`], a pure
//! function of the values, the autopilot, the vehicle and our config).
//! `magbridge check` and `run` (at connect) drive the same code.

use std::collections::BTreeMap;
use std::fmt;

use mavlink::dialects::ardupilotmega::{
    MavMessage, MavParamType, MavType, PARAM_REQUEST_READ_DATA,
};

use crate::config::Config;
use crate::core::output::Firmware;

/// Seconds to wait for an answer before asking again.
pub const PARAM_TIMEOUT_S: f64 = 1.0;
/// Requests per parameter; ArduPilot 4.x does not answer an unknown name.
pub const PARAM_ATTEMPTS: u32 = 3;
/// Requests sent per poll, so that the autopilot's queue is not overrun.
pub const REQUESTS_PER_POLL: usize = 6;

/// The kinds of vehicle whose setup differs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vehicle {
    /// Rover and boat: ArduPilot falls back to DCM while driving.
    Ground,
    /// Plane and VTOL: falls back to DCM in forward and VTOL flight.
    FixedWing,
    /// Multirotor and helicopter: no DCM fallback for a lost GPS.
    Copter,
    Other,
}

impl Vehicle {
    pub fn from_mav_type(t: MavType) -> Self {
        use MavType::*;
        match t {
            MAV_TYPE_GROUND_ROVER | MAV_TYPE_SURFACE_BOAT => Vehicle::Ground,
            MAV_TYPE_FIXED_WING
            | MAV_TYPE_VTOL_TAILSITTER_DUOROTOR
            | MAV_TYPE_VTOL_TAILSITTER_QUADROTOR
            | MAV_TYPE_VTOL_TILTROTOR
            | MAV_TYPE_VTOL_FIXEDROTOR
            | MAV_TYPE_VTOL_TAILSITTER
            | MAV_TYPE_VTOL_TILTWING
            | MAV_TYPE_VTOL_RESERVED5
            | MAV_TYPE_VTOL_GYRODYNE => Vehicle::FixedWing,
            MAV_TYPE_QUADROTOR | MAV_TYPE_COAXIAL | MAV_TYPE_HELICOPTER | MAV_TYPE_HEXAROTOR
            | MAV_TYPE_OCTOROTOR | MAV_TYPE_TRICOPTER | MAV_TYPE_DODECAROTOR
            | MAV_TYPE_DECAROTOR => Vehicle::Copter,
            _ => Vehicle::Other,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Vehicle::Ground => "Rover",
            Vehicle::FixedWing => "Plane",
            Vehicle::Copter => "Copter",
            Vehicle::Other => "vehicle",
        }
    }
}

/// Parameter values by name; `None`: the autopilot has no such parameter
/// (PARAM_ERROR, or no answer to any attempt).
pub type Params = BTreeMap<String, Option<f64>>;

/// ArduPilot's serial ports checked for MAVLink 1 (`SERIAL1`..`SERIAL8`).
const SERIAL_PORTS: std::ops::RangeInclusive<u8> = 1..=8;

/// The parameters that decide whether our heading is used.
pub fn wanted(firmware: Firmware, vehicle: Vehicle, cfg: &Config) -> Vec<String> {
    match firmware {
        Firmware::ArduPilot => {
            let n = cfg.output.source_set_outage;
            let mut v: Vec<String> = [
                "VISO_TYPE",
                "VISO_YAW_M_NSE",
                "VISO_DELAY_MS",
                "VISO_QUAL_MIN",
                "AHRS_EKF_TYPE",
                "ARMING_CHECK",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            v.insert(1, format!("EK3_SRC{n}_YAW"));
            v.insert(2, format!("EK3_SRC{n}_POSXY"));
            v.insert(3, format!("EK3_SRC{n}_VELXY"));
            if matches!(vehicle, Vehicle::Ground | Vehicle::FixedWing) {
                v.push("AHRS_OPTIONS".into());
            }
            v.extend(SERIAL_PORTS.map(|k| format!("SERIAL{k}_PROTOCOL")));
            v
        }
        Firmware::Px4 => [
            "EKF2_EV_CTRL",
            "EKF2_EVA_NOISE",
            "EKF2_EV_DELAY",
            "EKF2_HGT_REF",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        Firmware::Other => Vec::new(),
    }
}

/// One line of the check's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// A parameter name, or a config key (`output.switch_source_set`).
    pub name: String,
    /// Its value (`None`: absent).
    pub value: Option<f64>,
    pub verdict: Verdict,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Fine; the note says why when it is not obvious.
    Ok(Option<String>),
    /// Set `to` (an exact value), because `why`.
    Set { to: String, why: String },
}

impl Line {
    pub fn is_finding(&self) -> bool {
        matches!(self.verdict, Verdict::Set { .. })
    }
}

/// A parameter value as a person types it: `6`, `0.05`.
pub fn fmt_value(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else {
        // Parameters are f32: print the shortest text that gives that f32.
        format!("{}", v as f32)
    }
}

impl fmt::Display for Line {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.value {
            Some(v) => write!(f, "{} = {}: ", self.name, fmt_value(v))?,
            None => write!(f, "{} (absent): ", self.name)?,
        }
        match &self.verdict {
            Verdict::Ok(None) => write!(f, "ok"),
            Verdict::Ok(Some(note)) => write!(f, "ok ({note})"),
            Verdict::Set { to, why } => write!(f, "set {to} {why}"),
        }
    }
}

fn line(name: &str, value: Option<f64>, verdict: Verdict) -> Line {
    Line {
        name: name.to_string(),
        value,
        verdict,
    }
}

fn set(to: impl Into<String>, why: impl Into<String>) -> Verdict {
    Verdict::Set {
        to: to.into(),
        why: why.into(),
    }
}

const OK: Verdict = Verdict::Ok(None);

fn ok_note(note: impl Into<String>) -> Verdict {
    Verdict::Ok(Some(note.into()))
}

/// What each parameter's value means for our heading; a finding for each
/// one that keeps the autopilot from using it as intended.
pub fn findings(params: &Params, firmware: Firmware, vehicle: Vehicle, cfg: &Config) -> Vec<Line> {
    let get = |name: &str| params.get(name).copied().flatten();
    match firmware {
        Firmware::ArduPilot => ardupilot(&get, vehicle, cfg),
        Firmware::Px4 => px4(&get),
        Firmware::Other => Vec::new(),
    }
}

fn ardupilot(get: &dyn Fn(&str) -> Option<f64>, vehicle: Vehicle, cfg: &Config) -> Vec<Line> {
    let mut out = Vec::new();
    let viso = get("VISO_TYPE");
    let viso_on = viso == Some(1.0);
    out.push(match viso {
        Some(1.0) => line("VISO_TYPE", viso, OK),
        None => line(
            "VISO_TYPE",
            None,
            set(
                "1 (MAVLink)",
                "and reboot: this firmware answers no VISO_TYPE (built without visual odometry?)",
            ),
        ),
        v => line(
            "VISO_TYPE",
            v,
            set(
                "1 (MAVLink)",
                "and reboot, so that ArduPilot takes our heading (the driver is created at boot)",
            ),
        ),
    });
    let n = cfg.output.source_set_outage;
    let yaw = format!("EK3_SRC{n}_YAW");
    out.push(match get(&yaw) {
        Some(6.0) => line(&yaw, Some(6.0), OK),
        v => line(
            &yaw,
            v,
            set(
                "6 (ExternalNav)",
                format!("so that source set {n} takes its yaw from magbridge"),
            ),
        ),
    });
    for (axis, what) in [("POSXY", "position"), ("VELXY", "velocity")] {
        let name = format!("EK3_SRC{n}_{axis}");
        out.push(match get(&name) {
            Some(6.0) => line(
                &name,
                Some(6.0),
                set(
                    "0 (None)",
                    format!("(not 6): magbridge sends no {what}, its 0 would be fused"),
                ),
            ),
            v => line(&name, v, OK),
        });
    }
    // The VISO_* parameters exist only once VISO_TYPE is on and the autopilot rebooted.
    let viso_param = |name: &str, good: &dyn Fn(f64) -> bool, to: &str, why: &str| {
        let v = get(name);
        match v {
            Some(x) if good(x) => line(name, v, OK),
            Some(_) => line(name, v, set(to, why)),
            None if !viso_on => line(
                name,
                None,
                set(
                    to,
                    format!("once VISO_TYPE = 1 and a reboot show it: {why}"),
                ),
            ),
            None => line(name, None, set(to, why)),
        }
    };
    out.push(viso_param(
        "VISO_YAW_M_NSE",
        &|x| x <= 0.05 + 1e-6,
        "0.05",
        "so that EKF3 weighs our heading by the σ we send (its noise is then max(0.05 rad, σ, 5°))",
    ));
    out.push(viso_param(
        "VISO_DELAY_MS",
        &|x| x == 0.0,
        "0",
        "because magbridge carries its heading to the send time and stamps it with that time",
    ));
    out.push(viso_param(
        "VISO_QUAL_MIN",
        &|x| x >= 0.0,
        "0",
        "so that the keep-alive magbridge sends before it is ready (quality -1) is never fused",
    ));
    let ekf = get("AHRS_EKF_TYPE");
    out.push(match ekf {
        Some(3.0) => line("AHRS_EKF_TYPE", ekf, OK),
        v => line(
            "AHRS_EKF_TYPE",
            v,
            set(
                "3 (EKF3)",
                "because source sets and ExternalNav yaw are EKF3's",
            ),
        ),
    });
    if matches!(vehicle, Vehicle::Ground | Vehicle::FixedWing) {
        let v = get("AHRS_OPTIONS");
        let bits = v.map_or(0, |x| x as i64);
        // Rover drives "fly forward" only (bit 0); a quadplane needs bit 1 too.
        let need = if vehicle == Vehicle::Ground { 1 } else { 3 };
        out.push(if bits & need == need {
            line("AHRS_OPTIONS", v, OK)
        } else {
            line(
                "AHRS_OPTIONS",
                v,
                set(
                    fmt_value((bits | 3) as f64),
                    format!(
                        "so that a {} does not fall back to DCM (the compass) about 6 s after GPS is lost",
                        vehicle.name()
                    ),
                ),
            )
        });
    }
    let arming = get("ARMING_CHECK");
    out.push(match arming {
        None => line(
            "ARMING_CHECK",
            None,
            ok_note("not on this firmware; arming may still need VisOdom healthy"),
        ),
        Some(x) if x as i64 == 1 || (x as i64) & (1 << 18) != 0 => line(
            "ARMING_CHECK",
            arming,
            ok_note("arming needs VisOdom healthy: magbridge streams from start-up"),
        ),
        Some(_) => line(
            "ARMING_CHECK",
            arming,
            ok_note("VisOdom not checked at arming"),
        ),
    });
    // MAVLink 1 on the port magbridge uses would drop the keep-alive's
    // quality: it can be told only when no port speaks MAVLink 2.
    let ports: Vec<(String, f64)> = SERIAL_PORTS
        .filter_map(|k| {
            let name = format!("SERIAL{k}_PROTOCOL");
            get(&name).map(|v| (name, v))
        })
        .collect();
    let any_v2 = ports.iter().any(|(_, v)| *v == 2.0);
    for (name, v) in ports.iter().filter(|(_, v)| *v == 1.0) {
        out.push(if any_v2 {
            line(
                name,
                Some(*v),
                ok_note("MAVLink 1: if magbridge is on this port, set 2"),
            )
        } else {
            line(
                name,
                Some(*v),
                set(
                    "2 (MAVLink 2)",
                    "if magbridge is on this port: the keep-alive's quality needs MAVLink 2",
                ),
            )
        });
    }
    if !cfg.output.switch_source_set {
        out.push(Line {
            name: "output.switch_source_set".into(),
            value: Some(0.0),
            verdict: set(
                "true (magbridge config)",
                format!(
                    "so that EKF3 switches to source set {n} in an outage (or switch it yourself)"
                ),
            ),
        });
    }
    out
}

fn px4(get: &dyn Fn(&str) -> Option<f64>) -> Vec<Line> {
    let mut out = Vec::new();
    let ctrl = get("EKF2_EV_CTRL");
    out.push(match ctrl {
        Some(8.0) => line("EKF2_EV_CTRL", ctrl, OK),
        v => line(
            "EKF2_EV_CTRL",
            v,
            set(
                "8 (yaw only)",
                "because bit 3 fuses our yaw and bits 0-2 would fuse the position 0 magbridge sends",
            ),
        ),
    });
    let noise = get("EKF2_EVA_NOISE");
    out.push(match noise {
        Some(x) if x <= 0.05 + 1e-6 => line("EKF2_EVA_NOISE", noise, OK),
        v => line(
            "EKF2_EVA_NOISE",
            v,
            set(
                "0.05 (its minimum)",
                "because PX4 floors our σ with it (releases read it as a variance: 0.1 is 18°)",
            ),
        ),
    });
    let delay = get("EKF2_EV_DELAY");
    out.push(match delay {
        Some(0.0) => line("EKF2_EV_DELAY", delay, OK),
        v => line(
            "EKF2_EV_DELAY",
            v,
            set(
                "0",
                "and reboot: magbridge stamps its heading with the send time",
            ),
        ),
    });
    let hgt = get("EKF2_HGT_REF");
    out.push(match hgt {
        Some(3.0) => line(
            "EKF2_HGT_REF",
            hgt,
            set(
                "0 (barometer)",
                "(not 3, vision): magbridge sends no height",
            ),
        ),
        v => line("EKF2_HGT_REF", v, OK),
    });
    out
}

/// A PARAM_VALUE's value: ArduPilot sends every type as the float of its
/// value (C cast), PX4 the integer's bytes in the float's place.
pub fn decode(firmware: Firmware, param_type: MavParamType, value: f32) -> f64 {
    use MavParamType::*;
    if firmware != Firmware::Px4 {
        return f64::from(value);
    }
    let bits = value.to_bits();
    match param_type {
        MAV_PARAM_TYPE_UINT8 => f64::from(bits as u8),
        MAV_PARAM_TYPE_INT8 => f64::from(bits as u8 as i8),
        MAV_PARAM_TYPE_UINT16 => f64::from(bits as u16),
        MAV_PARAM_TYPE_INT16 => f64::from(bits as u16 as i16),
        MAV_PARAM_TYPE_UINT32 => f64::from(bits),
        MAV_PARAM_TYPE_INT32 => f64::from(bits as i32),
        _ => f64::from(value),
    }
}

/// The inverse of [`decode`]: `value` in a PARAM_VALUE's float field as
/// the firmware's ground stations read it.
pub fn encode(firmware: Firmware, param_type: MavParamType, value: f64) -> f32 {
    use MavParamType::*;
    if firmware != Firmware::Px4 {
        return value as f32;
    }
    let bits = match param_type {
        MAV_PARAM_TYPE_UINT8 => u32::from(value as u8),
        MAV_PARAM_TYPE_INT8 => u32::from(value as i8 as u8),
        MAV_PARAM_TYPE_UINT16 => u32::from(value as u16),
        MAV_PARAM_TYPE_INT16 => u32::from(value as i16 as u16),
        MAV_PARAM_TYPE_UINT32 => value as u32,
        MAV_PARAM_TYPE_INT32 => value as i32 as u32,
        _ => return value as f32,
    };
    f32::from_bits(bits)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Slot {
    Asking { attempts: u32, next_s: f64 },
    Answered(Option<f64>),
}

/// Reads parameters by name (PARAM_REQUEST_READ, param_index −1): each is
/// asked again after [`PARAM_TIMEOUT_S`] without an answer, and counts as
/// absent after [`PARAM_ATTEMPTS`] (or at once on PARAM_ERROR). Time is
/// passed in (seconds, any monotonic clock).
#[derive(Debug, Clone)]
pub struct ParamReader {
    firmware: Firmware,
    slots: Vec<(String, Slot)>,
    /// Answers (PARAM_VALUE or PARAM_ERROR) received for our names.
    pub answers: u64,
}

impl ParamReader {
    pub fn new(firmware: Firmware, names: Vec<String>) -> Self {
        ParamReader {
            firmware,
            slots: names
                .into_iter()
                .map(|n| {
                    (
                        n,
                        Slot::Asking {
                            attempts: 0,
                            next_s: f64::NEG_INFINITY,
                        },
                    )
                })
                .collect(),
            answers: 0,
        }
    }

    /// The requests due at `now_s` for the autopilot `target`.
    pub fn poll(&mut self, now_s: f64, target: (u8, u8), out: &mut Vec<MavMessage>) {
        let mut sent = 0;
        for (name, slot) in &mut self.slots {
            let Slot::Asking { attempts, next_s } = *slot else {
                continue;
            };
            if now_s < next_s {
                continue;
            }
            if attempts >= PARAM_ATTEMPTS {
                *slot = Slot::Answered(None);
                continue;
            }
            if sent == REQUESTS_PER_POLL {
                continue;
            }
            out.push(MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: -1,
                target_system: target.0,
                target_component: target.1,
                param_id: name.as_str().into(),
            }));
            sent += 1;
            *slot = Slot::Asking {
                attempts: attempts + 1,
                next_s: now_s + PARAM_TIMEOUT_S,
            };
        }
    }

    /// A message from the autopilot: PARAM_VALUE or PARAM_ERROR for one of ours.
    pub fn on_message(&mut self, msg: &MavMessage) {
        let (id, value) = match msg {
            MavMessage::PARAM_VALUE(v) => (
                v.param_id,
                Some(decode(self.firmware, v.param_type, v.param_value)),
            ),
            MavMessage::PARAM_ERROR(e) => (e.param_id, None),
            _ => return,
        };
        let Ok(name) = id.to_str() else {
            return;
        };
        if let Some((_, slot)) = self.slots.iter_mut().find(|(n, _)| n == name) {
            if matches!(slot, Slot::Asking { .. }) {
                self.answers += 1;
                *slot = Slot::Answered(value.filter(|v| v.is_finite()));
            }
        }
    }

    pub fn done(&self) -> bool {
        self.slots
            .iter()
            .all(|(_, s)| matches!(s, Slot::Answered(_)))
    }

    /// The values, once every parameter is answered or given up on.
    pub fn result(&self) -> Option<Params> {
        self.done().then(|| {
            self.slots
                .iter()
                .map(|(n, s)| {
                    let v = match s {
                        Slot::Answered(v) => *v,
                        Slot::Asking { .. } => None,
                    };
                    (n.clone(), v)
                })
                .collect()
        })
    }
}

#[cfg(test)]
#[path = "check_tests.rs"]
mod tests;
