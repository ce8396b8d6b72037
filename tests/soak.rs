//! Load and soak: the real binary (`magbridge run`) fed an
//! accelerated flight at 100× real time: RAW_IMU at 200 Hz, ATTITUDE at
//! 10 Hz, GPS_RAW_INT at 5 Hz with a 60 s GPS outage every 15 minutes, and
//! 1000 messages/s of traffic the bridge has no use for (VFR_HUD,
//! SERVO_OUTPUT_RAW, RC_CHANNELS_RAW, SYSTEM_TIME from the autopilot, and
//! NAMED_VALUE_FLOAT from a ground station), all in message time.
//!
//! Measured: the child's resident memory (VmRSS) over the run, its CPU time
//! per message, the messages it received, and, in every outage, the gaps
//! between the headings' timestamps (the output deadline is one heading every
//! 1/output.rate_hz of message time).
//!
//! The telemetry is generated as it is sent (a 2-hour log would be half a
//! gigabyte in memory): a level vehicle turning circles, its field the World
//! Magnetic Model's at the place plus a hard-iron offset. The CI version flies
//! 10 minutes; `cargo test --release --test soak -- --ignored` flies 2 hours.
//!
//! A test binary of its own: cargo runs test binaries one after another, so
//! the bridge does not share the machine's cores with the other tests.

use std::net::{SocketAddr, UdpSocket};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use magbridge::estimator::angle;
use magbridge::estimator::heading;
use magbridge::estimator::rng::SplitMix64;
use magbridge::tlog::Frame;
use mavlink::dialects::ardupilotmega::*;
use mavlink::{MavHeader, MavlinkVersion};

const SPEED: f64 = 100.0;
const IMU_HZ: u64 = 200;
const UNRELATED_PER_S: u64 = 1000;
const OUTAGE_S: f64 = 60.0;
const LAT: f64 = 47.397742;
const LON: f64 = 8.545594;
const HARD_IRON_MG: [f64; 3] = [40.0, -30.0, 15.0];
/// Packets are batched into datagrams of at most this many bytes, as a
/// serial-to-UDP bridge would.
const DATAGRAM: usize = 1200;
/// The autopilot's system and component.
const AP: (u8, u8) = (1, 1);

/// The true yaw (rad) and yaw rate (rad/s) at `t` s: circles of about a
/// minute with a slow weave, so every heading sector is visited.
fn yaw(t: f64) -> (f64, f64) {
    (
        angle::wrap_pi(0.1 * t + 0.5 * (0.05 * t).sin()),
        0.1 + 0.025 * (0.05 * t).cos(),
    )
}

fn in_outage(t: f64, outages: &[(f64, f64)]) -> bool {
    outages.iter().any(|&(a, b)| t >= a && t < b)
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GROUND_ROVER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
        ..Default::default()
    })
}

/// Streams the flight's packets, step by step (one RAW_IMU period each).
struct Flight {
    ned_mgauss: [f64; 3],
    unix0_s: f64,
    outages: Vec<(f64, f64)>,
    rng: SplitMix64,
    seq: u8,
}

impl Flight {
    fn new(outages: Vec<(f64, f64)>) -> Self {
        let unix0_s = 1.75e9;
        let f = heading::earth_field(LAT, LON, 400.0, unix0_s).unwrap();
        Flight {
            ned_mgauss: f.ned_mgauss,
            unix0_s,
            outages,
            rng: SplitMix64::new(7),
            seq: 0,
        }
    }

    fn push(&mut self, out: &mut Vec<u8>, ids: (u8, u8), msg: &MavMessage) {
        let header = MavHeader {
            system_id: u32::from(ids.0),
            component_id: ids.1,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        out.extend_from_slice(Frame::encode(MavlinkVersion::V2, header, msg).as_bytes());
    }

    fn noise(&mut self, amplitude: f64) -> f64 {
        (self.rng.next_u64() as f64 / u64::MAX as f64 * 2.0 - 1.0) * amplitude
    }

    /// The packets of step `k` (at `k / IMU_HZ` s); returns how many.
    fn step(&mut self, k: u64, out: &mut Vec<u8>) -> u64 {
        let t = k as f64 / IMU_HZ as f64;
        let boot_ms = (10_000.0 + t * 1e3) as u32;
        let boot_us = 10_000_000 + k * 1_000_000 / IMU_HZ;
        let (psi, rate) = yaw(t);
        let [n, e, d] = self.ned_mgauss;
        let field = [
            n * psi.cos() + e * psi.sin() + HARD_IRON_MG[0] + self.noise(2.0),
            -n * psi.sin() + e * psi.cos() + HARD_IRON_MG[1] + self.noise(2.0),
            d + HARD_IRON_MG[2] + self.noise(2.0),
        ];
        let mut count = 0;
        let imu = MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: boot_us,
            zacc: -1000,
            zgyro: (rate * 1e3) as i16,
            xmag: field[0].round() as i16,
            ymag: field[1].round() as i16,
            zmag: field[2].round() as i16,
            ..Default::default()
        });
        self.push(out, AP, &imu);
        count += 1;
        if k.is_multiple_of(IMU_HZ / 10) {
            let att = MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: boot_ms,
                yaw: psi as f32,
                yawspeed: rate as f32,
                ..Default::default()
            });
            self.push(out, AP, &att);
            count += 1;
        }
        if k.is_multiple_of(IMU_HZ / 5) {
            let lost = in_outage(t, &self.outages);
            let gps = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                time_usec: ((self.unix0_s + t) * 1e6) as u64,
                fix_type: if lost {
                    GpsFixType::GPS_FIX_TYPE_NO_FIX
                } else {
                    GpsFixType::GPS_FIX_TYPE_3D_FIX
                },
                lat: (LAT * 1e7) as i32,
                lon: (LON * 1e7) as i32,
                alt: 400_000,
                eph: 80,
                epv: 120,
                vel: 1000,
                cog: (angle::wrap_2pi(psi).to_degrees() * 100.0) as u16,
                satellites_visible: if lost { 0 } else { 14 },
                h_acc: 600,
                v_acc: 900,
                vel_acc: 200,
                ..Default::default()
            });
            self.push(out, AP, &gps);
            count += 1;
        }
        if k.is_multiple_of(IMU_HZ) {
            self.push(out, AP, &heartbeat());
            count += 1;
        }
        // 1000 unrelated messages a second: five a step at 200 Hz.
        for i in 0..UNRELATED_PER_S / IMU_HZ {
            let (ids, m) = match (k + i) % 5 {
                0 => (
                    AP,
                    MavMessage::VFR_HUD(VFR_HUD_DATA {
                        groundspeed: 10.0,
                        heading: angle::wrap_2pi(psi).to_degrees() as i16,
                        ..Default::default()
                    }),
                ),
                1 => (
                    AP,
                    MavMessage::SERVO_OUTPUT_RAW(SERVO_OUTPUT_RAW_DATA {
                        time_usec: boot_us as u32,
                        servo1_raw: 1500,
                        servo3_raw: 1600,
                        ..Default::default()
                    }),
                ),
                2 => (
                    AP,
                    MavMessage::RC_CHANNELS_RAW(RC_CHANNELS_RAW_DATA {
                        time_boot_ms: boot_ms,
                        chan1_raw: 1500,
                        ..Default::default()
                    }),
                ),
                3 => (
                    AP,
                    MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                        time_unix_usec: ((self.unix0_s + t) * 1e6) as u64,
                        time_boot_ms: boot_ms,
                    }),
                ),
                _ => (
                    (255, 190),
                    MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                        time_boot_ms: boot_ms,
                        value: t as f32,
                        ..Default::default()
                    }),
                ),
            };
            self.push(out, ids, &m);
            count += 1;
        }
        count
    }
}

/// What came back: (VISION_POSITION_ESTIMATE usec as boot s, yaw).
#[derive(Default)]
struct Back {
    headings: Vec<(f64, f64)>,
    heartbeats: u64,
}

fn receive(socket: UdpSocket, back: Arc<Mutex<Back>>, stop: Arc<AtomicBool>) {
    let mut buf = [0u8; 2048];
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    while !stop.load(Ordering::Relaxed) {
        let Ok((n, _)) = socket.recv_from(&mut buf) else {
            continue;
        };
        let f = Frame::from_bytes_unchecked(&buf[..n]);
        let mut b = back.lock().unwrap();
        match f.parse() {
            Ok(MavMessage::VISION_POSITION_ESTIMATE(v)) => {
                b.headings.push((v.usec as f64 * 1e-6, f64::from(v.yaw)))
            }
            Ok(MavMessage::HEARTBEAT(_)) => b.heartbeats += 1,
            _ => {}
        }
    }
}

fn proc_field(pid: u32, file: &str, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/{file}")).ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// utime + stime of `pid`, seconds (clock ticks of 1/100 s, Linux's USER_HZ).
fn cpu_s(pid: u32) -> Option<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name is in parentheses and may hold spaces: fields after it.
    let rest = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn soak(flight_s: f64) {
    let outages: Vec<(f64, f64)> = (0..)
        .map(|i| 400.0 + 900.0 * i as f64)
        .take_while(|a| a + OUTAGE_S + 30.0 <= flight_s)
        .map(|a| (a, a + OUTAGE_S))
        .collect();
    assert!(!outages.is_empty());
    let dir = tempfile::tempdir().unwrap();
    let status_file = dir.path().join("status.json");
    let cfg = dir.path().join("c.toml");
    std::fs::write(
        &cfg,
        format!(
            "[state]\nstatus_file = {:?}\n",
            status_file.to_str().unwrap()
        ),
    )
    .unwrap();
    // The bridge listens (`udpin:`, as on a companion computer) on a port
    // that was free a moment ago.
    let peer: SocketAddr = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--connect", &format!("udpin:{peer}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let child = Kill(child);
    let pid = child.0.id();
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    // Heartbeats until the bridge answers: then it is bound and knows us.
    let mut hello = Vec::new();
    Flight::new(Vec::new()).push(&mut hello, AP, &heartbeat());
    let mut buf = [0u8; 2048];
    let waited = Instant::now();
    let mut hellos = 0u64;
    while socket.recv_from(&mut buf).is_err() {
        assert!(
            waited.elapsed() < Duration::from_secs(10),
            "the bridge never answered"
        );
        if socket.send_to(&hello, peer).is_ok() {
            hellos += 1;
        }
    }

    let back = Arc::new(Mutex::new(Back::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let rx = {
        let (s, b, st) = (socket.try_clone().unwrap(), back.clone(), stop.clone());
        std::thread::spawn(move || receive(s, b, st))
    };
    let rss = Arc::new(Mutex::new(Vec::<u64>::new()));
    let sampler = {
        let (r, st) = (rss.clone(), stop.clone());
        std::thread::spawn(move || {
            while !st.load(Ordering::Relaxed) {
                if let Some(kb) = proc_field(pid, "status", "VmRSS:") {
                    r.lock().unwrap().push(kb);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };

    let mut flight = Flight::new(outages.clone());
    let steps = (flight_s * IMU_HZ as f64) as u64;
    let cpu0 = cpu_s(pid).unwrap();
    let start = Instant::now();
    let mut out = Vec::with_capacity(2 * DATAGRAM);
    let (mut sent, mut datagrams, mut late_max_s) = (hellos, 0u64, 0.0f64);
    for k in 0..steps {
        let due = start + Duration::from_secs_f64(k as f64 / IMU_HZ as f64 / SPEED);
        let now = Instant::now();
        if now < due {
            if !out.is_empty() {
                socket.send_to(&out, peer).unwrap();
                datagrams += 1;
                out.clear();
            }
            // Sleeps rather than spins: the bridge needs the cores more.
            std::thread::sleep(due - now);
        } else {
            late_max_s = late_max_s.max((now - due).as_secs_f64());
        }
        sent += flight.step(k, &mut out);
        if out.len() >= DATAGRAM {
            socket.send_to(&out, peer).unwrap();
            datagrams += 1;
            out.clear();
        }
    }
    if !out.is_empty() {
        socket.send_to(&out, peer).unwrap();
        datagrams += 1;
    }
    let wall_s = start.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(300));
    let cpu = cpu_s(pid).unwrap() - cpu0;
    let hwm_kb = proc_field(pid, "status", "VmHWM:").unwrap_or(0);
    let term = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let mut child = child;
    let exit = child.0.wait().unwrap();
    stop.store(true, Ordering::Relaxed);
    rx.join().unwrap();
    sampler.join().unwrap();
    assert!(exit.success(), "{exit:?}");

    let status: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&status_file).unwrap()).unwrap();
    let received = status["received"].as_u64().unwrap();
    let rss = rss.lock().unwrap().clone();
    let tenth = (rss.len() / 10).max(1);
    let first = *rss[..tenth].iter().max().unwrap();
    let last = *rss[rss.len() - tenth..].iter().max().unwrap();

    // The output deadline, outage by outage: the first heading within 1 s of
    // message time after the GPS is lost, then one at least every 1.5 periods
    // of output.rate_hz (10 Hz) until GPS has been healthy again for 10 s.
    let back = back.lock().unwrap();
    let boot = |t: f64| 10.0 + t;
    // Headings are stamped with message time: where the kernel dropped a
    // run of datagrams on a busy machine there is no time to stamp. A gap
    // as long as all the flight time lost is the link's, not the bridge's.
    let lost_log_s = sent.saturating_sub(received) as f64 / (sent as f64 / flight_s);
    let mut missed = Vec::new();
    let mut errs = Vec::new();
    let mut in_outages = 0;
    for &(a, b) in &outages {
        let hs: Vec<(f64, f64)> = back
            .headings
            .iter()
            .copied()
            .filter(|h| h.0 >= boot(a) && h.0 < boot(b))
            .collect();
        in_outages += hs.len();
        match hs.first() {
            Some(h) if h.0 - boot(a) <= 1.0 + lost_log_s => {}
            other => missed.push(format!("outage {a}: first heading {other:?}")),
        }
        for w in hs.windows(2) {
            if w[1].0 - w[0].0 > 0.15 + lost_log_s {
                missed.push(format!("gap {:.3} s at {:.2}", w[1].0 - w[0].0, w[0].0));
            }
        }
        if hs.last().is_none_or(|h| boot(b) - h.0 > 0.15 + lost_log_s) {
            missed.push(format!("outage {a}: last heading {:?}", hs.last()));
        }
        for &(t, y) in &hs {
            errs.push(angle::diff(y, yaw(t - 10.0).0).to_degrees());
        }
    }
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len().max(1) as f64).sqrt();
    eprintln!(
        "soak: {flight_s:.0} s of flight at {SPEED}x in {wall_s:.1} s: {sent} messages in {datagrams} datagrams \
         ({:.0} messages/s), sender at most {:.1} ms late; bridge received {received} ({:.3} % lost); \
         CPU {cpu:.2} s = {:.2} us/message; VmRSS max {first} kB in the first 10 %, {last} kB in the last 10 % \
         ({} samples), VmHWM {hwm_kb} kB; {} outages, {in_outages} headings in them (RMS {rms:.2} deg), \
         {} deadlines missed {:?}; {} headings and {} heartbeats in all",
        sent as f64 / wall_s,
        late_max_s * 1e3,
        100.0 * (sent.saturating_sub(received)) as f64 / sent as f64,
        cpu * 1e6 / sent as f64,
        rss.len(),
        outages.len(),
        missed.len(),
        &missed[..missed.len().min(5)],
        back.headings.len(),
        back.heartbeats,
    );
    // A few datagrams may overflow the kernel's socket buffer when the
    // machine is busy (0.2–0.35 % measured on a shared 2-core machine, in
    // runs); the deadlines above hold for the time that was received.
    assert!(
        received as f64 >= 0.99 * sent as f64,
        "{received} of {sent}"
    );
    assert!(missed.is_empty(), "{missed:?}");
    assert!(rms < 3.0, "{rms}");
    assert!(
        last <= first + first / 20,
        "resident memory grew from {first} kB to {last} kB"
    );
}

#[test]
fn soak_ten_minutes_of_flight_at_100x() {
    soak(600.0);
}

#[test]
#[ignore = "72 s of wall time: cargo test --release --test soak -- --ignored"]
fn soak_two_hours_of_flight_at_100x() {
    soak(7200.0);
}
