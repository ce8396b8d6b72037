//! Tests of the orchestrator.

use super::*;
use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA, RAW_IMU_DATA,
};

fn header(sys: u32, comp: u8) -> MavHeader {
    MavHeader {
        system_id: sys,
        component_id: comp,
        sequence: 0,
    }
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GROUND_ROVER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn attitude(boot_ms: u32, yaw: f32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: boot_ms,
        yaw,
        ..Default::default()
    })
}

fn raw_imu(boot_us: u64) -> MavMessage {
    MavMessage::RAW_IMU(RAW_IMU_DATA {
        time_usec: boot_us,
        xmag: 200,
        ymag: 10,
        zmag: 400,
        ..Default::default()
    })
}

#[test]
fn given_a_reboot_when_boot_time_restarts_then_the_clock_goes_on() {
    let mut b = Bridge::new(&Config::default());
    let (mut out, ap) = (Vec::new(), header(1, 1));
    let mut recv = 1_700_000_000_000_000u64;
    b.handle(recv, &ap, &heartbeat(), &mut out, &mut NoObserver);
    for i in 0..50u32 {
        recv += 100_000;
        b.handle(
            recv,
            &ap,
            &attitude(100_000 + i * 100, 0.5),
            &mut out,
            &mut NoObserver,
        );
    }
    let before = b.now_s();
    // Reboot: boot time back to 0.2 s, a second of records later.
    recv += 1_000_000;
    b.handle(recv, &ap, &attitude(200, 0.5), &mut out, &mut NoObserver);
    b.handle(recv, &ap, &raw_imu(250_000), &mut out, &mut NoObserver);
    assert_eq!(b.counters().reboots, 1);
    assert!(
        b.now_s() > before && b.now_s() - before < 1.5,
        "{} {before}",
        b.now_s()
    );
    // Not ready: no heading, only ArduPilot's keep-alive and the values.
    assert!(
        out.iter().all(|o| matches!(
            o.msg,
            MavMessage::ODOMETRY(_) | MavMessage::NAMED_VALUE_FLOAT(_)
        )),
        "{out:?}"
    );
    assert!(out.iter().any(|o| matches!(o.msg, MavMessage::ODOMETRY(_))));
}

#[test]
fn only_the_autopilot_is_believed() {
    let mut b = Bridge::new(&Config::default());
    let mut out = Vec::new();
    // A ground station's traffic before and after the autopilot's heartbeat.
    b.handle(
        1,
        &header(255, 190),
        &attitude(1000, 1.0),
        &mut out,
        &mut NoObserver,
    );
    b.handle(2, &header(1, 1), &heartbeat(), &mut out, &mut NoObserver);
    b.handle(
        3,
        &header(255, 190),
        &attitude(2000, 1.0),
        &mut out,
        &mut NoObserver,
    );
    b.handle(
        4,
        &header(1, 2),
        &raw_imu(2_000_000),
        &mut out,
        &mut NoObserver,
    );
    let c = b.counters();
    assert_eq!((c.before_autopilot, c.foreign, c.mag_samples), (1, 2, 0));
}
