//! Tests of the setup check: the findings for set-up and mis-set vehicles,
//! how values are decoded, and reading parameters with retries.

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
        f.iter()
            .any(|l| l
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
    assert!(!wanted(Firmware::ArduPilot, Vehicle::Copter, &cfg).contains(&"AHRS_OPTIONS".into()));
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
