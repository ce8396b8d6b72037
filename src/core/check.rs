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
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{MavParamError, PARAM_ERROR_DATA, PARAM_VALUE_DATA};

    fn ardupilot_cfg() -> Config {
        let mut c = Config::default();
        c.output.switch_source_set = true;
        c
    }

    /// A Rover set up as the README says.
    fn good_rover() -> Params {
        [
            ("VISO_TYPE", 1.0),
            ("EK3_SRC2_YAW", 6.0),
            ("EK3_SRC2_POSXY", 0.0),
            ("EK3_SRC2_VELXY", 0.0),
            ("VISO_YAW_M_NSE", 0.05),
            ("VISO_DELAY_MS", 0.0),
            ("VISO_QUAL_MIN", 0.0),
            ("AHRS_EKF_TYPE", 3.0),
            ("AHRS_OPTIONS", 3.0),
            ("ARMING_CHECK", 1.0),
            ("SERIAL1_PROTOCOL", 2.0),
            ("SERIAL2_PROTOCOL", 2.0),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), Some(f64::from(*v as f32))))
        .collect()
    }

    fn findings_of(p: &Params, v: Vehicle, cfg: &Config) -> Vec<String> {
        findings(p, Firmware::ArduPilot, v, cfg)
            .iter()
            .filter(|l| l.is_finding())
            .map(|l| l.to_string())
            .collect()
    }

    #[test]
    fn given_a_rover_set_up_as_documented_then_no_findings() {
        let lines = findings(
            &good_rover(),
            Firmware::ArduPilot,
            Vehicle::Ground,
            &ardupilot_cfg(),
        );
        assert!(lines.iter().all(|l| !l.is_finding()), "{lines:#?}");
        assert_eq!(lines[0].to_string(), "VISO_TYPE = 1: ok");
        assert!(lines.iter().any(|l| l.name == "AHRS_OPTIONS"));
        assert_eq!(
            lines
                .iter()
                .find(|l| l.name == "VISO_YAW_M_NSE")
                .map(|l| l.to_string()),
            Some("VISO_YAW_M_NSE = 0.05: ok".into())
        );
    }

    #[test]
    fn given_wrong_viso_type_source_and_options_then_each_is_named_with_its_value() {
        let mut p = good_rover();
        p.insert("VISO_TYPE".into(), Some(0.0));
        p.insert("EK3_SRC2_YAW".into(), Some(1.0));
        p.insert("AHRS_OPTIONS".into(), Some(0.0));
        // With VISO_TYPE 0 the other VISO_* do not exist.
        for k in ["VISO_YAW_M_NSE", "VISO_DELAY_MS", "VISO_QUAL_MIN"] {
            p.insert(k.into(), None);
        }
        let f = findings_of(&p, Vehicle::Ground, &ardupilot_cfg());
        assert_eq!(
            f[0],
            "VISO_TYPE = 0: set 1 (MAVLink) and reboot, so that ArduPilot takes our heading (the driver is created at boot)"
        );
        assert_eq!(
            f[1],
            "EK3_SRC2_YAW = 1: set 6 (ExternalNav) so that source set 2 takes its yaw from magbridge"
        );
        assert!(
            f[2].starts_with("VISO_YAW_M_NSE (absent): set 0.05 once VISO_TYPE = 1 and a reboot"),
            "{}",
            f[2]
        );
        assert!(
            f.iter().any(|l| l
                .starts_with("AHRS_OPTIONS = 0: set 3 so that a Rover does not fall back to DCM")),
            "{f:#?}"
        );
        assert_eq!(f.len(), 6, "{f:#?}");
    }

    #[test]
    fn given_a_position_source_or_negative_quality_or_default_noise_then_findings() {
        let mut p = good_rover();
        p.insert("EK3_SRC2_POSXY".into(), Some(6.0));
        p.insert("VISO_QUAL_MIN".into(), Some(-1.0));
        p.insert("VISO_YAW_M_NSE".into(), Some(0.2));
        p.insert("VISO_DELAY_MS".into(), Some(10.0));
        let f = findings_of(&p, Vehicle::Ground, &ardupilot_cfg());
        let names: Vec<&str> = f
            .iter()
            .map(|l| l.split(' ').next().unwrap_or(""))
            .collect();
        assert_eq!(
            names,
            [
                "EK3_SRC2_POSXY",
                "VISO_YAW_M_NSE",
                "VISO_DELAY_MS",
                "VISO_QUAL_MIN"
            ]
        );
        assert!(f[0].contains("set 0 (None) (not 6)"), "{}", f[0]);
        assert!(
            f[1].starts_with("VISO_YAW_M_NSE = 0.2: set 0.05"),
            "{}",
            f[1]
        );
    }

    #[test]
    fn given_a_copter_then_ahrs_options_is_not_asked_and_a_plane_needs_both_bits() {
        let cfg = ardupilot_cfg();
        assert!(
            !wanted(Firmware::ArduPilot, Vehicle::Copter, &cfg).contains(&"AHRS_OPTIONS".into())
        );
        let mut p = good_rover();
        p.remove("AHRS_OPTIONS");
        assert!(findings_of(&p, Vehicle::Copter, &cfg).is_empty());
        p.insert("AHRS_OPTIONS".into(), Some(1.0));
        assert!(findings_of(&p, Vehicle::Ground, &cfg).is_empty());
        let f = findings_of(&p, Vehicle::FixedWing, &cfg);
        assert_eq!(f.len(), 1);
        assert!(
            f[0].starts_with("AHRS_OPTIONS = 1: set 3 so that a Plane"),
            "{}",
            f[0]
        );
        // Other bits are kept.
        p.insert("AHRS_OPTIONS".into(), Some(4.0));
        assert!(findings_of(&p, Vehicle::Ground, &cfg)[0].contains("set 7"));
    }

    #[test]
    fn given_another_outage_set_and_no_switching_then_those_are_named() {
        let mut cfg = Config::default();
        cfg.output.source_set_outage = 3;
        let names = wanted(Firmware::ArduPilot, Vehicle::Ground, &cfg);
        assert!(names.contains(&"EK3_SRC3_YAW".into()));
        let mut p = good_rover();
        p.insert("EK3_SRC3_YAW".into(), Some(6.0));
        let f = findings_of(&p, Vehicle::Ground, &cfg);
        assert_eq!(f.len(), 1, "{f:#?}");
        assert!(
            f[0].starts_with("output.switch_source_set = 0: set true"),
            "{}",
            f[0]
        );
    }

    #[test]
    fn given_only_mavlink1_ports_then_a_finding_and_with_a_mavlink2_port_a_note() {
        let mut p = good_rover();
        p.insert("SERIAL1_PROTOCOL".into(), Some(1.0));
        p.insert("SERIAL2_PROTOCOL".into(), Some(1.0));
        let f = findings_of(&p, Vehicle::Ground, &ardupilot_cfg());
        assert_eq!(f.len(), 2, "{f:#?}");
        assert!(f[0].starts_with("SERIAL1_PROTOCOL = 1: set 2 (MAVLink 2)"));
        p.insert("SERIAL2_PROTOCOL".into(), Some(2.0));
        assert!(findings_of(&p, Vehicle::Ground, &ardupilot_cfg()).is_empty());
    }

    #[test]
    fn given_px4_then_yaw_only_vision_minimum_noise_no_delay_and_no_vision_height() {
        let good: Params = [
            ("EKF2_EV_CTRL", 8.0),
            ("EKF2_EVA_NOISE", 0.05),
            ("EKF2_EV_DELAY", 0.0),
            ("EKF2_HGT_REF", 1.0),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), Some(f64::from(*v as f32))))
        .collect();
        let cfg = Config::default();
        assert!(findings(&good, Firmware::Px4, Vehicle::Copter, &cfg)
            .iter()
            .all(|l| !l.is_finding()));
        let mut bad = good.clone();
        bad.insert("EKF2_EV_CTRL".into(), Some(15.0));
        bad.insert("EKF2_EVA_NOISE".into(), Some(f64::from(0.1f32)));
        bad.insert("EKF2_HGT_REF".into(), Some(3.0));
        let f: Vec<String> = findings(&bad, Firmware::Px4, Vehicle::Copter, &cfg)
            .iter()
            .filter(|l| l.is_finding())
            .map(|l| l.to_string())
            .collect();
        assert_eq!(f.len(), 3, "{f:#?}");
        assert!(f[0].starts_with("EKF2_EV_CTRL = 15: set 8 (yaw only)"));
        assert!(f[1].starts_with("EKF2_EVA_NOISE = 0.1: set 0.05"));
        assert!(f[2].starts_with("EKF2_HGT_REF = 3: set 0 (barometer)"));
    }

    #[test]
    fn ardupilot_values_are_c_cast_and_px4_integers_bytewise() {
        use MavParamType::*;
        assert_eq!(decode(Firmware::ArduPilot, MAV_PARAM_TYPE_INT8, 6.0), 6.0);
        assert_eq!(
            decode(Firmware::ArduPilot, MAV_PARAM_TYPE_REAL32, 0.05),
            f64::from(0.05f32)
        );
        let as_float = |bits: u32| f32::from_bits(bits);
        assert_eq!(
            decode(Firmware::Px4, MAV_PARAM_TYPE_INT32, as_float(8)),
            8.0
        );
        assert_eq!(
            decode(
                Firmware::Px4,
                MAV_PARAM_TYPE_INT32,
                as_float((-1i32) as u32)
            ),
            -1.0
        );
        assert_eq!(
            decode(Firmware::Px4, MAV_PARAM_TYPE_UINT8, as_float(0xFFFF_FF03)),
            3.0
        );
        assert_eq!(
            decode(Firmware::Px4, MAV_PARAM_TYPE_REAL32, 0.1),
            f64::from(0.1f32)
        );
    }

    fn requested(out: &[MavMessage]) -> Vec<String> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::PARAM_REQUEST_READ(r) => {
                    assert_eq!(
                        (r.param_index, r.target_system, r.target_component),
                        (-1, 1, 1)
                    );
                    r.param_id.to_str().ok().map(str::to_string)
                }
                _ => None,
            })
            .collect()
    }

    #[test]
    fn given_an_unknown_name_when_unanswered_then_asked_three_times_then_absent() {
        let mut r = ParamReader::new(
            Firmware::ArduPilot,
            vec!["VISO_TYPE".into(), "NO_SUCH_PARAM".into(), "GONE".into()],
        );
        let mut out = Vec::new();
        r.poll(0.0, (1, 1), &mut out);
        assert_eq!(requested(&out), ["VISO_TYPE", "NO_SUCH_PARAM", "GONE"]);
        r.on_message(&MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: 1.0,
            param_count: 900,
            param_index: 12,
            param_id: "VISO_TYPE".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT8,
        }));
        // A newer ArduPilot says so at once.
        r.on_message(&MavMessage::PARAM_ERROR(PARAM_ERROR_DATA {
            param_index: -1,
            target_system: 197,
            target_component: 197,
            param_id: "GONE".into(),
            error: MavParamError::MAV_PARAM_ERROR_DOES_NOT_EXIST,
        }));
        out.clear();
        let mut t = 0.0;
        while !r.done() && t < 10.0 {
            t += 0.1;
            r.poll(t, (1, 1), &mut out);
        }
        assert_eq!(requested(&out), ["NO_SUCH_PARAM", "NO_SUCH_PARAM"]);
        assert!((t - 3.0).abs() < 0.15, "given up at {t}");
        let p = r.result().unwrap();
        assert_eq!(p["VISO_TYPE"], Some(1.0));
        assert_eq!((p["NO_SUCH_PARAM"], p["GONE"]), (None, None));
        assert_eq!(r.answers, 2);
    }

    #[test]
    fn many_names_are_asked_a_few_at_a_time() {
        let names: Vec<String> = (0..14).map(|k| format!("P{k}")).collect();
        let mut r = ParamReader::new(Firmware::ArduPilot, names);
        let mut out = Vec::new();
        r.poll(0.0, (1, 1), &mut out);
        assert_eq!(out.len(), REQUESTS_PER_POLL);
        r.poll(0.1, (1, 1), &mut out);
        r.poll(0.2, (1, 1), &mut out);
        assert_eq!(out.len(), 14);
    }
}
