//! `magbridge check` end to end: the real binary against a small autopilot
//! on 127.0.0.1 that sends its heartbeat and answers PARAM_REQUEST_READ from
//! a table (an unknown name gets no answer, as ArduPilot 4.x does).

use std::collections::HashMap;
use std::net::UdpSocket;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavMessage, MavModeFlag, MavParamType, MavState, MavType, HEARTBEAT_DATA,
    PARAM_VALUE_DATA,
};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};

/// A Rover set up as the README says.
fn good_rover() -> HashMap<&'static str, f32> {
    HashMap::from([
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
    ])
}

struct FakeAutopilot {
    port: u16,
    requests: Arc<AtomicU32>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for FakeAutopilot {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn encode(msg: &MavMessage) -> Vec<u8> {
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let mut b = Vec::new();
    mavlink::write_versioned_msg(&mut b, MavlinkVersion::V2, header, msg).unwrap();
    b
}

/// Waits for the first datagram, then heartbeats once a second to its
/// sender and answers each parameter request found in `table`.
fn fake_autopilot(mavtype: MavType, table: HashMap<&'static str, f32>) -> FakeAutopilot {
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let port = socket.local_addr().unwrap().port();
    let requests = Arc::new(AtomicU32::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let (r, s) = (requests.clone(), stop.clone());
    let thread = std::thread::spawn(move || {
        let heartbeat = encode(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        }));
        let mut peer = None;
        let mut last_hb = std::time::Instant::now() - Duration::from_secs(2);
        let mut buf = [0u8; 2048];
        while !s.load(Ordering::Relaxed) {
            if let Some(p) = peer {
                if last_hb.elapsed() >= Duration::from_secs(1) {
                    let _ = socket.send_to(&heartbeat, p);
                    last_hb = std::time::Instant::now();
                }
            }
            let Ok((n, from)) = socket.recv_from(&mut buf) else {
                continue;
            };
            peer = Some(from);
            let mut reader = MavlinkReader::new(&buf[..n]);
            while let Ok((_, msg)) = reader.read_any_message::<MavMessage>() {
                let MavMessage::PARAM_REQUEST_READ(q) = msg else {
                    continue;
                };
                r.fetch_add(1, Ordering::Relaxed);
                let name = q.param_id.to_str().unwrap_or("").to_string();
                if let Some(&v) = table.get(name.as_str()) {
                    let reply = encode(&MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                        param_value: v,
                        param_count: 1200,
                        param_index: 7,
                        param_id: name.as_str().into(),
                        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                    }));
                    let _ = socket.send_to(&reply, from);
                }
            }
        }
    });
    FakeAutopilot {
        port,
        requests,
        stop,
        thread: Some(thread),
    }
}

fn check_against(ap: &FakeAutopilot, config: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args([
            "check",
            "--config",
            config.to_str().unwrap(),
            "--connect",
            &format!("udpout:127.0.0.1:{}", ap.port),
        ])
        .output()
        .unwrap()
}

fn rover_config() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples/ardupilot-rover.toml")
}

#[test]
fn a_rover_set_up_as_documented_passes_with_exit_0() {
    let ap = fake_autopilot(MavType::MAV_TYPE_GROUND_ROVER, good_rover());
    let o = check_against(&ap, &rover_config());
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        out.starts_with("ArduPilot Rover (system 1, component 1)"),
        "{out}"
    );
    assert!(out.contains("VISO_TYPE = 1: ok\n"), "{out}");
    assert!(out.contains("EK3_SRC2_YAW = 6: ok\n"), "{out}");
    assert!(out.contains("AHRS_OPTIONS = 3: ok\n"), "{out}");
    assert!(out.contains("all well"), "{out}");
    // SERIAL3..8 are not in the table: asked three times each, then absent.
    assert!(ap.requests.load(Ordering::Relaxed) >= 12 + 6 * 3);
}

#[test]
fn wrong_viso_type_source_and_ahrs_options_exit_1_naming_each() {
    let mut t = good_rover();
    t.insert("VISO_TYPE", 0.0);
    t.insert("EK3_SRC2_YAW", 1.0);
    t.insert("AHRS_OPTIONS", 0.0);
    let ap = fake_autopilot(MavType::MAV_TYPE_GROUND_ROVER, t);
    let o = check_against(&ap, &rover_config());
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(1), "{out}");
    for want in [
        "VISO_TYPE = 0: set 1 (MAVLink) and reboot",
        "EK3_SRC2_YAW = 1: set 6 (ExternalNav) so that source set 2 takes its yaw from magbridge",
        "AHRS_OPTIONS = 0: set 3 so that a Rover does not fall back to DCM",
    ] {
        assert!(out.contains(want), "no {want:?} in\n{out}");
    }
    assert!(out.contains("3 to change"), "{out}");
}

#[test]
fn no_autopilot_is_a_link_error_exit_2() {
    // A socket that never answers.
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let url = format!("udpout:{}", silent.local_addr().unwrap());
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["check", "--connect", &url])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("no heartbeat from an autopilot"), "{e}");
}

/// `run` reads the autopilot's compass calibration at connect with the setup
/// parameters and keeps it in the state for `params`.
#[test]
fn run_keeps_the_autopilots_compass_calibration_in_the_state() {
    let mut table = good_rover();
    let calibration = crate::common::compass_calibration([25.0, -40.0, 10.0], 1.0);
    table.extend(calibration.iter().copied());
    let ap = fake_autopilot(MavType::MAV_TYPE_GROUND_ROVER, table);
    let dir = tempfile::tempdir().unwrap();
    let state_dir = dir.path().join("state");
    let mut child = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args([
            "run",
            "--config",
            rover_config().to_str().unwrap(),
            "--connect",
            &format!("udpout:127.0.0.1:{}", ap.port),
            "--state-dir",
            state_dir.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // The setup parameters and the calibration are asked for in batches.
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while ap.requests.load(Ordering::Relaxed) < 26 && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    let k = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    assert!(child.wait().unwrap().success());

    let text = std::fs::read_to_string(state_dir.join("state.json")).unwrap();
    let state: serde_json::Value = serde_json::from_str(&text).unwrap();
    for &(name, value) in &calibration {
        assert_eq!(
            state["compass_params"][name].as_f64(),
            Some(f64::from(value)),
            "{name} in {}",
            state["compass_params"]
        );
    }
    assert!(state["compass_params"].get("VISO_TYPE").is_none());

    // No magnetometer sample yet: nothing learned to give back, and said so
    // (the autopilot's calibration is there, so that is not what is missing).
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["params", "--state-dir", state_dir.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("learned no calibration yet"), "{err}");
}
