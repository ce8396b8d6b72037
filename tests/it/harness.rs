//! The fuzz harnesses, shared by the cargo-fuzz targets (`fuzz/fuzz_targets/`,
//! which include this file by path) and by `tests/it/fuzz_regressions.rs`, which
//! runs every saved crash input through the same function in a normal
//! `cargo test`. Each function panics exactly when it finds a bug: a panic
//! inside the library, or an invariant of what it returned broken.

#![allow(dead_code)]

use std::path::Path;

use arbitrary::{Result as ArbResult, Unstructured};
use magbridge::config::{Config, ModelKind, SendPolicy};
use magbridge::core::bridge::{Bridge, NoObserver, Outgoing};
use magbridge::core::state;
use magbridge::core::telemetry;
use magbridge::tlog::{Record, TlogDecoder, TlogReader};
use mavlink::dialects::ardupilotmega::{
    GpsFixType, HighresImuUpdatedFlags, MavAutopilot, MavMessage, MavModeFlag, MavState,
    MavSysStatusSensor, MavType, ATTITUDE_DATA, GLOBAL_POSITION_INT_DATA, GPS_RAW_INT_DATA,
    HEARTBEAT_DATA, HIGHRES_IMU_DATA, RAW_IMU_DATA, SCALED_IMU2_DATA, SIMSTATE_DATA,
    SYS_STATUS_DATA,
};
use mavlink::MavHeader;

/// Bytes → decoder and reader. The same records and statistics however the
/// input is split; every byte in a record or counted as skipped; every frame
/// parses or fails cleanly, and converts at the boundary without panicking.
pub fn tlog(data: &[u8]) {
    let mut whole = TlogDecoder::new();
    whole.push(data);
    whole.finish();
    let mut records = Vec::new();
    while let Some(r) = whole.next_record() {
        records.push(r);
    }
    let stats = whole.stats();
    let delivered: u64 = records
        .iter()
        .map(|r| 8 + r.frame.as_bytes().len() as u64)
        .sum();
    assert_eq!(
        delivered + stats.skipped_bytes,
        data.len() as u64,
        "every byte is in a record or skipped: {stats:?}"
    );
    assert_eq!(stats.records, records.len() as u64);
    // The first byte chooses a split; the records must not depend on it.
    let step = usize::from(data.first().copied().unwrap_or(1)).max(1);
    let mut split = TlogDecoder::new();
    let mut chunked: Vec<Record> = Vec::new();
    for chunk in data.chunks(step) {
        split.push(chunk);
        while let Some(r) = split.next_record() {
            chunked.push(r);
        }
    }
    split.finish();
    while let Some(r) = split.next_record() {
        chunked.push(r);
    }
    assert!(chunked == records, "split by {step} gives other records");
    assert_eq!(split.stats(), stats);
    let read: Vec<Record> = TlogReader::new(data).filter_map(Result::ok).collect();
    assert!(read == records, "the reader disagrees with the decoder");
    for r in &records {
        let header = r.frame.header();
        if let Ok(msg) = r.frame.parse() {
            let _ = telemetry::from_mavlink(&header, &msg);
        }
    }
}

/// TOML text → `Config::from_toml_str`. An error is one line naming the
/// file; a config that passes its checks survives a round trip through TOML
/// and drives a bridge without panicking.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new("fuzz.toml");
    match Config::from_toml_str(text, path) {
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("fuzz.toml: "), "{msg:?}");
            assert!(!msg.contains('\n'), "more than one line: {msg:?}");
        }
        Ok(cfg) => {
            let again = match toml::to_string(&cfg) {
                Ok(t) => t,
                Err(e) => panic!("a valid config does not serialise: {e}"),
            };
            match Config::from_toml_str(&again, path) {
                Ok(back) => assert!(back == cfg, "round trip changed the config:\n{again}"),
                Err(e) => panic!("a valid config does not parse back: {e}\n{again}"),
            }
            let mut b = Bridge::new(&cfg);
            let mut out = Vec::new();
            let ap = MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0,
            };
            for k in 0..40u32 {
                let recv = T0_US + u64::from(k) * 100_000;
                b.handle(
                    recv,
                    &ap,
                    &heartbeat(MavType::MAV_TYPE_GROUND_ROVER),
                    &mut out,
                    &mut NoObserver,
                );
                b.handle(
                    recv,
                    &ap,
                    &attitude(k * 100, 0.01 * k as f32),
                    &mut out,
                    &mut NoObserver,
                );
                b.handle(
                    recv,
                    &ap,
                    &raw_imu(u64::from(k) * 100_000 + 1, [200, 30, 400]),
                    &mut out,
                    &mut NoObserver,
                );
                check_sent(&out);
                out.clear();
            }
        }
    }
}

/// The record time the synthetic messages start at (2023-11-14).
const T0_US: u64 = 1_700_000_000_000_000;
/// Most messages one input may feed, so that an input cannot be a hang.
const MAX_STEPS: usize = 20_000;

/// Bytes → a message sequence → `Bridge::handle`.
///
/// The input is `[n: u16 BE][n bytes of tlog][choices]`: the tlog part is a
/// base sequence of real messages (the seeds cut from `sitl-logs/`), and the
/// choices, read with `arbitrary`, pick the model and output policy, then for
/// each step pass the next base message, drop, duplicate or hold it back
/// (reordering), change one of its fields to NaN, ±∞, zero or a huge value,
/// move its time or all later times back or forth, or insert a message of
/// one of the kinds the bridge reads, with arbitrary fields, from the
/// autopilot or from someone else. Whatever comes in, every heading sent is
/// finite and on the circle with a finite positive variance, and the saved
/// state serialises and restores. Returns how many headings were sent.
pub fn core(data: &[u8]) -> usize {
    let (base, choices) = split_input(data);
    let mut u = Unstructured::new(choices);
    let cfg = fuzz_config(&mut u);
    let mut bridge = Bridge::new(&cfg);
    if u.arbitrary::<bool>().unwrap_or(false) {
        let a = f64::from(u.int_in_range(0u16..=600).unwrap_or(0));
        let len = f64::from(u.int_in_range(1u16..=600).unwrap_or(1));
        bridge.set_forced_outages(vec![(a, a + len)]);
    }
    let mut out: Vec<Outgoing> = Vec::new();
    let mut next = 0usize;
    let mut held: Option<(u64, MavHeader, MavMessage)> = None;
    let mut last: Option<(u64, MavHeader, MavMessage)> = None;
    let mut recv_shift: i64 = 0;
    let mut boot_shift_us: i64 = 0;
    let mut sent = 0;
    for _ in 0..MAX_STEPS {
        if next >= base.len() && u.is_empty() && held.is_none() {
            break;
        }
        let op: u8 = if u.is_empty() {
            0
        } else {
            u.int_in_range(0..=9).unwrap_or(0)
        };
        let item = match op {
            // Drop the next base message.
            1 => {
                next += 1;
                None
            }
            2 => last.clone(),
            // Hold the next one back until after the one that follows it.
            3 if held.is_none() && next < base.len() => {
                held = base.get(next).cloned();
                next += 1;
                None
            }
            4 => {
                let Some(mut m) = base.get(next).cloned() else {
                    continue;
                };
                next += 1;
                if nasty_field(&mut u, &mut m.2).is_err() {
                    continue;
                }
                Some(m)
            }
            5 => {
                recv_shift = recv_shift
                    .saturating_add(u.int_in_range(-100_000_000i64..=100_000_000).unwrap_or(0));
                None
            }
            6 => {
                boot_shift_us = boot_shift_us
                    .saturating_add(u.int_in_range(-10_000_000i64..=10_000_000).unwrap_or(0));
                None
            }
            7 | 8 => {
                let t = last.as_ref().map_or(T0_US, |l| l.0);
                let dt = u.int_in_range(0u64..=2_000_000).unwrap_or(0);
                let Ok((header, msg)) = synthetic(&mut u) else {
                    continue;
                };
                Some((t.saturating_add(dt), header, msg))
            }
            _ => {
                let m = base.get(next).cloned();
                next += 1;
                match (m, held.take()) {
                    (Some(m), Some(h)) => {
                        sent += feed(&mut bridge, &m, recv_shift, boot_shift_us, &mut out);
                        Some(h)
                    }
                    (m, h) => m.or(h),
                }
            }
        };
        if let Some(m) = item {
            sent += feed(&mut bridge, &m, recv_shift, boot_shift_us, &mut out);
            last = Some(m);
        }
    }
    let snapshot = bridge.snapshot();
    let json = match serde_json::to_string(&snapshot) {
        Ok(j) => j,
        Err(e) => panic!("the state does not serialise: {e}"),
    };
    let back = match state::parse(Path::new("state.json"), &json) {
        Ok(s) => s,
        Err(e) => panic!("the saved state does not load: {e}"),
    };
    if let Err(e) = Bridge::restore(&cfg, back) {
        panic!("the saved state does not restore: {e}");
    }
    sent
}

fn split_input(data: &[u8]) -> (Vec<(u64, MavHeader, MavMessage)>, &[u8]) {
    let n = match data {
        [a, b, ..] => usize::from(u16::from_be_bytes([*a, *b])),
        _ => 0,
    };
    let rest = data.get(2..).unwrap_or(&[]);
    let n = n.min(rest.len());
    let (tlog, choices) = rest.split_at(n);
    let base = TlogReader::new(tlog)
        .filter_map(Result::ok)
        .filter_map(|r| Some((r.time_usec, r.frame.header(), r.frame.parse().ok()?)))
        .collect();
    (base, choices)
}

fn feed(
    bridge: &mut Bridge,
    m: &(u64, MavHeader, MavMessage),
    recv_shift: i64,
    boot_shift_us: i64,
    out: &mut Vec<Outgoing>,
) -> usize {
    let recv = m.0.saturating_add_signed(recv_shift);
    let mut msg = m.2.clone();
    shift_boot_time(&mut msg, boot_shift_us);
    bridge.handle(recv, &m.1, &msg, out, &mut NoObserver);
    check_sent(out);
    let n = out
        .iter()
        .filter(|o| matches!(o.msg, MavMessage::VISION_POSITION_ESTIMATE(_)))
        .count();
    out.clear();
    n
}

/// Every heading sent is one an autopilot can take; every keep-alive is one
/// ArduPilot counts and never fuses.
fn check_sent(out: &[Outgoing]) {
    for o in out {
        if let MavMessage::ODOMETRY(k) = &o.msg {
            assert_eq!(
                (k.frame_id as u8, k.child_frame_id as u8, k.quality),
                (20, 12, -1)
            );
            assert!(k.vx.is_nan() && k.pose_covariance[0].is_nan());
        }
        if let MavMessage::VISION_POSITION_ESTIMATE(v) = &o.msg {
            assert!(
                v.yaw.is_finite() && v.yaw.abs() <= std::f32::consts::PI + 1e-5,
                "yaw sent {}",
                v.yaw
            );
            assert!(
                v.covariance.iter().all(|c| c.is_finite() && *c >= 0.0) && v.covariance[20] > 0.0,
                "covariance sent {:?}",
                v.covariance
            );
            assert!([v.x, v.y, v.z, v.roll, v.pitch]
                .iter()
                .all(|f| f.is_finite()));
        }
    }
}

fn fuzz_config(u: &mut Unstructured) -> Config {
    let mut cfg = Config::default();
    cfg.compensator.model = *u.choose(ModelKind::ALL).unwrap_or(&ModelKind::Paper);
    if u.arbitrary::<bool>().unwrap_or(false) {
        cfg.output.send = SendPolicy::Always;
    }
    if u.arbitrary::<bool>().unwrap_or(false) {
        // Ready early, so that short inputs reach the output path.
        cfg.readiness.min_samples = 1;
        cfg.readiness.min_sectors = 1;
        cfg.readiness.samples_per_sector = 1;
        cfg.readiness.max_innovation_rms_deg = 90.0;
        cfg.gps.healthy_after_s = 0.0;
    }
    if u.arbitrary::<bool>().unwrap_or(false) {
        cfg.input.wavelet = true;
    }
    cfg
}

/// A float that is often one of the values that break arithmetic.
fn nasty_f32(u: &mut Unstructured) -> ArbResult<f32> {
    Ok(match u.int_in_range(0u8..=9)? {
        0 => f32::NAN,
        1 => f32::INFINITY,
        2 => f32::NEG_INFINITY,
        3 => 0.0,
        4 => f32::MAX,
        5 => -f32::MAX,
        6 => f32::MIN_POSITIVE,
        7 => 1e30,
        _ => f32::from_bits(u.arbitrary()?),
    })
}

fn nasty_int<'a, T: arbitrary::Arbitrary<'a> + Copy>(
    u: &mut Unstructured<'a>,
    special: [T; 3],
) -> ArbResult<T> {
    Ok(match u.int_in_range(0u8..=4)? {
        k @ 0..=2 => special[usize::from(k)],
        _ => u.arbitrary()?,
    })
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

fn attitude(boot_ms: u32, yaw: f32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: boot_ms,
        yaw,
        ..Default::default()
    })
}

fn raw_imu(boot_us: u64, mag: [i16; 3]) -> MavMessage {
    MavMessage::RAW_IMU(RAW_IMU_DATA {
        time_usec: boot_us,
        xmag: mag[0],
        ymag: mag[1],
        zmag: mag[2],
        ..Default::default()
    })
}

fn fix_type(k: u8) -> GpsFixType {
    use GpsFixType::*;
    [
        GPS_FIX_TYPE_NO_GPS,
        GPS_FIX_TYPE_NO_FIX,
        GPS_FIX_TYPE_2D_FIX,
        GPS_FIX_TYPE_3D_FIX,
        GPS_FIX_TYPE_DGPS,
        GPS_FIX_TYPE_RTK_FLOAT,
        GPS_FIX_TYPE_RTK_FIXED,
        GPS_FIX_TYPE_STATIC,
        GPS_FIX_TYPE_PPP,
    ][usize::from(k % 9)]
}

/// A message of one of the kinds the bridge reads, with arbitrary fields,
/// from the autopilot (1, 1), another component of it, or a stranger.
fn synthetic(u: &mut Unstructured) -> ArbResult<(MavHeader, MavMessage)> {
    let (system_id, component_id) = match u.int_in_range(0u8..=3)? {
        0 | 1 => (1, 1),
        2 => (1, u.arbitrary()?),
        _ => (u32::from(u.arbitrary::<u8>()?), u.arbitrary()?),
    };
    let header = MavHeader {
        system_id,
        component_id,
        sequence: u.arbitrary()?,
    };
    let msg = match u.int_in_range(0u8..=8)? {
        0 => {
            let types = [
                MavType::MAV_TYPE_GROUND_ROVER,
                MavType::MAV_TYPE_QUADROTOR,
                MavType::MAV_TYPE_GCS,
                MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            ];
            let mut hb = heartbeat(*u.choose(&types)?);
            if let MavMessage::HEARTBEAT(h) = &mut hb {
                h.autopilot = *u.choose(&[
                    MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                    MavAutopilot::MAV_AUTOPILOT_PX4,
                    MavAutopilot::MAV_AUTOPILOT_INVALID,
                ])?;
            }
            hb
        }
        1 => MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: nasty_int(u, [0, u32::MAX, 1])?,
            roll: nasty_f32(u)?,
            pitch: nasty_f32(u)?,
            yaw: nasty_f32(u)?,
            rollspeed: nasty_f32(u)?,
            pitchspeed: nasty_f32(u)?,
            yawspeed: nasty_f32(u)?,
        }),
        2 => MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: nasty_int(u, [0, u64::MAX, 1])?,
            xmag: nasty_int(u, [0, i16::MAX, i16::MIN])?,
            ymag: nasty_int(u, [0, i16::MAX, i16::MIN])?,
            zmag: nasty_int(u, [0, i16::MAX, i16::MIN])?,
            zgyro: u.arbitrary()?,
            ..Default::default()
        }),
        3 => MavMessage::SCALED_IMU2(SCALED_IMU2_DATA {
            time_boot_ms: nasty_int(u, [0, u32::MAX, 1])?,
            xmag: u.arbitrary()?,
            ymag: u.arbitrary()?,
            zmag: u.arbitrary()?,
            ..Default::default()
        }),
        4 => MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: nasty_int(u, [0, u64::MAX, 1])?,
            xmag: nasty_f32(u)?,
            ymag: nasty_f32(u)?,
            zmag: nasty_f32(u)?,
            xgyro: nasty_f32(u)?,
            fields_updated: HighresImuUpdatedFlags::from_bits_truncate(u.arbitrary()?),
            ..Default::default()
        }),
        5 => MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            time_usec: nasty_int(u, [0, u64::MAX, 1])?,
            lat: nasty_int(u, [0, i32::MAX, i32::MIN])?,
            lon: nasty_int(u, [0, i32::MAX, i32::MIN])?,
            alt: nasty_int(u, [0, i32::MAX, i32::MIN])?,
            eph: nasty_int(u, [0, u16::MAX, 1])?,
            fix_type: fix_type(u.arbitrary()?),
            satellites_visible: u.arbitrary()?,
            h_acc: nasty_int(u, [0, u32::MAX, 1])?,
            vel_acc: nasty_int(u, [0, u32::MAX, 1])?,
            ..Default::default()
        }),
        6 => MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: nasty_int(u, [0, u32::MAX, 1])?,
            lat: nasty_int(u, [0, i32::MAX, i32::MIN])?,
            lon: nasty_int(u, [0, i32::MAX, i32::MIN])?,
            alt: nasty_int(u, [0, i32::MAX, i32::MIN])?,
            ..Default::default()
        }),
        7 => MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            current_battery: nasty_int(u, [0, i16::MAX, -1])?,
            onboard_control_sensors_present: MavSysStatusSensor::empty(),
            ..Default::default()
        }),
        _ => MavMessage::SIMSTATE(SIMSTATE_DATA {
            roll: nasty_f32(u)?,
            pitch: nasty_f32(u)?,
            yaw: nasty_f32(u)?,
            ..Default::default()
        }),
    };
    Ok((header, msg))
}

/// Sets one field the bridge reads to an arbitrary, often nasty, value.
fn nasty_field(u: &mut Unstructured, msg: &mut MavMessage) -> ArbResult<()> {
    let k = u.int_in_range(0u8..=5)?;
    match msg {
        MavMessage::ATTITUDE(a) => match k {
            0 => a.time_boot_ms = nasty_int(u, [0, u32::MAX, 1])?,
            1 => a.roll = nasty_f32(u)?,
            2 => a.pitch = nasty_f32(u)?,
            3 => a.yawspeed = nasty_f32(u)?,
            _ => a.yaw = nasty_f32(u)?,
        },
        MavMessage::RAW_IMU(m) => match k {
            0 => m.time_usec = nasty_int(u, [0, u64::MAX, 1])?,
            1 => m.xmag = nasty_int(u, [0, i16::MAX, i16::MIN])?,
            2 => m.ymag = nasty_int(u, [0, i16::MAX, i16::MIN])?,
            3 => m.zmag = nasty_int(u, [0, i16::MAX, i16::MIN])?,
            _ => {
                m.xmag = 0;
                m.ymag = 0;
                m.zmag = 0;
            }
        },
        MavMessage::GPS_RAW_INT(g) => match k {
            0 => g.time_usec = nasty_int(u, [0, u64::MAX, 1])?,
            1 => g.lat = nasty_int(u, [0, i32::MAX, i32::MIN])?,
            2 => g.lon = nasty_int(u, [0, i32::MAX, i32::MIN])?,
            3 => g.h_acc = nasty_int(u, [0, u32::MAX, 1])?,
            4 => g.fix_type = fix_type(u.arbitrary()?),
            _ => g.alt = nasty_int(u, [0, i32::MAX, i32::MIN])?,
        },
        MavMessage::GLOBAL_POSITION_INT(p) => match k {
            0 => p.time_boot_ms = nasty_int(u, [0, u32::MAX, 1])?,
            1 => p.lat = nasty_int(u, [0, i32::MAX, i32::MIN])?,
            2 => p.lon = nasty_int(u, [0, i32::MAX, i32::MIN])?,
            _ => p.alt = nasty_int(u, [0, i32::MAX, i32::MIN])?,
        },
        MavMessage::SYS_STATUS(s) => s.current_battery = nasty_int(u, [0, i16::MAX, i16::MIN])?,
        MavMessage::SIMSTATE(s) => s.yaw = nasty_f32(u)?,
        _ => {}
    }
    Ok(())
}

/// Moves the autopilot's own clock in a message by `us` (wrapping at the field's size).
fn shift_boot_time(msg: &mut MavMessage, us: i64) {
    if us == 0 {
        return;
    }
    let ms = (us / 1000) as i32;
    match msg {
        MavMessage::ATTITUDE(a) => a.time_boot_ms = a.time_boot_ms.wrapping_add_signed(ms),
        MavMessage::RAW_IMU(m) => m.time_usec = m.time_usec.wrapping_add_signed(us),
        MavMessage::SCALED_IMU2(m) => m.time_boot_ms = m.time_boot_ms.wrapping_add_signed(ms),
        MavMessage::HIGHRES_IMU(m) => m.time_usec = m.time_usec.wrapping_add_signed(us),
        MavMessage::GPS_RAW_INT(g) => g.time_usec = g.time_usec.wrapping_add_signed(us),
        MavMessage::GLOBAL_POSITION_INT(p) => {
            p.time_boot_ms = p.time_boot_ms.wrapping_add_signed(ms)
        }
        _ => {}
    }
}

/// Bytes → the DataFlash guard, the crate's reader behind it, and the
/// conversion to MAVLink, then the core. Every byte passed on in a record or
/// counted as skipped; the same messages however the input arrives; every
/// message converts at the boundary and goes through the core without a panic.
pub fn binlog(data: &[u8]) {
    use magbridge::binlog::{self, BinReader};
    // A slice never fails to read: an error here is a bug.
    let survey = binlog::survey(data).expect("a slice reads without error");
    let mut whole = BinReader::new(data, survey);
    let mut messages = Vec::new();
    while let Some(m) = whole.next_message().expect("a slice reads without error") {
        messages.push(m);
    }
    let s = whole.guard_state();
    assert_eq!(
        s.passed_bytes + s.skipped_bytes,
        data.len() as u64,
        "every byte passed on or skipped: {s:?}"
    );
    assert!(s.truncated_bytes <= s.skipped_bytes, "{s:?}");
    // The first byte chooses how the input arrives; the messages must not depend on it.
    let step = usize::from(data.first().copied().unwrap_or(1)).max(1);
    let mut split = BinReader::new(Trickle { data, step }, survey);
    let mut again = Vec::new();
    while let Some(m) = split.next_message().expect("a slice reads without error") {
        again.push(m);
    }
    assert_eq!(again.len(), messages.len());
    for (a, b) in again.iter().zip(&messages) {
        // NaN rates (ATTITUDE before any IMU) differ from themselves: compare bytes.
        assert_eq!(a.0, b.0);
        assert_eq!(format!("{:?}", a.1), format!("{:?}", b.1));
    }
    let mut bridge = Bridge::new(&Config::embedded());
    let mut out: Vec<Outgoing> = Vec::new();
    for (t, msg) in &messages {
        let _ = telemetry::from_mavlink(&binlog::HEADER, msg);
        let _ = telemetry::imu_from_mavlink(msg);
        bridge.handle(*t, &binlog::HEADER, msg, &mut out, &mut NoObserver);
        out.clear();
    }
}

/// A reader that hands out at most `step` bytes a call.
struct Trickle<'a> {
    data: &'a [u8],
    step: usize,
}

impl std::io::Read for Trickle<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.step.min(buf.len()).min(self.data.len());
        buf[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        Ok(n)
    }
}
