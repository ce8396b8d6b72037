//! End-to-end latency of the live bridge over loopback UDP: from a RAW_IMU
//! datagram leaving the autopilot's socket to the VISION_POSITION_ESTIMATE it
//! causes arriving back.
//!
//! The real `live::run` (link task, channels, core, send path) talks to a
//! bare UDP socket that plays a simulated car loop without GPS, one record at
//! a time. The bridge starts from a saved, ready state, so every RAW_IMU that
//! reaches a 10 Hz output slot sends a heading at once. Each RAW_IMU is sent
//! only after the previous one's answer (or 20 ms of silence), so queueing
//! never inflates a figure. Prints the median, p90, p99 and max.
//!
//! `cargo bench --bench latency`

use std::time::{Duration, Instant};

use magbridge::config::Config;
use magbridge::core::bridge::{Bridge, NoObserver};
use magbridge::live;
use magbridge::live::store::StateStore;
use magbridge::sim::standin::records_from_tlog;
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::{Frame, TlogWriter};
use tokio::net::UdpSocket;

const RAW_IMU: u32 = 27;
const VISION_POSITION_ESTIMATE: u32 = 102;

fn simulated(seconds: f64, seed: u64) -> Vec<(u64, Frame)> {
    let opts = SimOptions {
        scenario: Scenario::CarLoop,
        seconds: Some(seconds),
        seed,
        outages: Vec::new(),
        anomalies: Vec::new(),
        ..Default::default()
    };
    let mut w = TlogWriter::new(Vec::new());
    if let Err(e) = sim::simulate(&opts, &mut w) {
        panic!("simulate: {e}");
    }
    match w.finish() {
        Ok(bytes) => records_from_tlog(&bytes),
        Err(e) => panic!("tlog: {e}"),
    }
}

/// The message id of a MAVLink v1 or v2 packet, if it is one.
fn msg_id(datagram: &[u8]) -> Option<u32> {
    match datagram.first()? {
        0xFE => datagram.get(5).map(|&b| u32::from(b)),
        0xFD => {
            let b = datagram.get(7..10)?;
            Some(u32::from(b[0]) | u32::from(b[1]) << 8 | u32::from(b[2]) << 16)
        }
        _ => None,
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

#[derive(Default)]
struct Latencies {
    /// Microseconds, for headings a RAW_IMU caused.
    raw_imu: Vec<f64>,
    /// For headings another message caused (ATTITUDE crossing the output slot).
    other: Vec<f64>,
    /// Headings the lockstep core sent and the live one did not, within 50 ms.
    missed: usize,
    /// Headings that arrived with another time stamp than the lockstep one.
    unpaired: usize,
}

/// `usec` of a VISION_POSITION_ESTIMATE datagram (v2: the payload's first field).
fn vpe_usec(datagram: &[u8]) -> Option<u64> {
    let mut b = [0u8; 8];
    let payload = datagram.get(10..)?;
    let n = payload.len().min(8).min(usize::from(*datagram.get(1)?));
    b[..n].copy_from_slice(&payload[..n]);
    Some(u64::from_le_bytes(b))
}

fn expected_usec(out: &[magbridge::core::bridge::Outgoing]) -> Option<u64> {
    out.iter().find_map(|o| match &o.msg {
        mavlink::dialects::ardupilotmega::MavMessage::VISION_POSITION_ESTIMATE(v) => Some(v.usec),
        _ => None,
    })
}

async fn measure(cfg: Config, twin: Bridge, records: Vec<(u64, Frame)>) -> Latencies {
    let socket = match UdpSocket::bind("127.0.0.1:0").await {
        Ok(s) => s,
        Err(e) => panic!("bind: {e}"),
    };
    let addr = match socket.local_addr() {
        Ok(a) => a,
        Err(e) => panic!("local_addr: {e}"),
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let url = format!("udpout:{addr}");
    let bridge = tokio::spawn(async move {
        live::run(cfg, &url, async {
            let _ = stop_rx.await;
        })
        .await
    });
    let mut buf = [0u8; 2048];
    // The bridge speaks first (its heartbeat); then we know where it is.
    let peer = match tokio::time::timeout(Duration::from_secs(5), socket.recv_from(&mut buf)).await
    {
        Ok(Ok((_, peer))) => peer,
        other => panic!("the bridge sent nothing: {other:?}"),
    };
    // The same core, run here in lockstep from the same saved state, says
    // which datagram makes the live one send: only then is there an answer
    // to wait for, and nothing stale is left in the socket.
    let mut lockstep = twin;
    let mut out = Vec::new();
    let mut latencies = Latencies::default();
    for (t, frame) in &records {
        out.clear();
        if let Ok(msg) = frame.parse() {
            lockstep.handle(*t, &frame.header(), &msg, &mut out, &mut NoObserver);
        }
        if let Err(e) = socket.send_to(frame.as_bytes(), peer).await {
            panic!("send: {e}");
        }
        let sent_at = Instant::now();
        if out.is_empty() {
            continue;
        }
        let deadline = sent_at + Duration::from_millis(50);
        loop {
            let wait = deadline.saturating_duration_since(Instant::now());
            match tokio::time::timeout(wait, socket.recv_from(&mut buf)).await {
                Ok(Ok((n, _))) if msg_id(&buf[..n]) == Some(VISION_POSITION_ESTIMATE) => {
                    let us = sent_at.elapsed().as_secs_f64() * 1e6;
                    if vpe_usec(&buf[..n]) != expected_usec(&out) {
                        latencies.unpaired += 1;
                        continue;
                    }
                    if frame.msg_id() == RAW_IMU {
                        latencies.raw_imu.push(us);
                    } else {
                        latencies.other.push(us);
                    }
                    break;
                }
                Ok(Ok(_)) => {}
                Ok(Err(e)) => panic!("recv: {e}"),
                Err(_) => {
                    latencies.missed += 1;
                    break;
                }
            }
        }
    }
    let _ = stop_tx.send(());
    match bridge.await {
        Ok(Ok(_)) => {}
        other => panic!("run: {other:?}"),
    }
    latencies
}

fn main() {
    // `cargo test --benches` runs benches with `--test`: nothing to time then.
    if std::env::args().any(|a| a == "--test") {
        return;
    }
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => panic!("tempdir: {e}"),
    };
    let mut cfg = Config::embedded();
    let mut trainer = Bridge::new(&cfg);
    magbridge::replay::play(&mut trainer, simulated(150.0, 1), &mut NoObserver);
    assert_eq!(trainer.readiness(), Ok(()), "the trainer is ready");
    let store = match StateStore::open(dir.path()) {
        Ok(s) => s,
        Err(e) => panic!("state dir: {e}"),
    };
    if let Err(e) = store.save(&trainer.snapshot()) {
        panic!("save: {e}");
    }
    cfg.state.dir = Some(dir.path().to_path_buf());
    cfg.state.save_every_s = 3600.0;
    // No GPS reaches the bridge: it is in an outage from the start.
    let mut records = simulated(300.0, 2);
    records.retain(|(_, f)| f.msg_id() != 24 && f.msg_id() != 33);

    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => panic!("runtime: {e}"),
    };
    let twin = match Bridge::restore(&cfg, trainer.snapshot()) {
        Ok(b) => b,
        Err(e) => panic!("restore: {e}"),
    };
    let l = rt.block_on(measure(cfg, twin, records));
    for (what, us) in [("RAW_IMU", l.raw_imu), ("other message", l.other)] {
        let mut us = us;
        us.sort_by(f64::total_cmp);
        if us.is_empty() {
            println!("latency {what} -> VISION_POSITION_ESTIMATE: no heading caused");
            continue;
        }
        println!(
            "latency {what} -> VISION_POSITION_ESTIMATE over loopback UDP ({} headings): \
             median {:.0} µs, p90 {:.0} µs, p99 {:.0} µs, max {:.0} µs",
            us.len(),
            percentile(&us, 0.5),
            percentile(&us, 0.9),
            percentile(&us, 0.99),
            us[us.len() - 1]
        );
    }
    println!(
        "headings the lockstep core sent and the live bridge did not: {}; with another time stamp: {}",
        l.missed, l.unpaired
    );
}
