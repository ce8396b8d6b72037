//! A stand-in autopilot for the demo and the tests: plays tlog records over
//! UDP, paced by their record timestamps at a chosen speed, answers
//! COMMAND_LONG with COMMAND_ACK, and records what the bridge sends back,
//! scored against the log's SIMSTATE truth.
//!
//! It binds a socket and waits for the bridge's first packet (PX4 wakes a
//! link the same way), then replies to that address.
//!
//! Bound to a [`Simulator`] instead of records ([`Standin::bind_sim`]), it
//! plays the simulator tick by tick and hands it what the bridge sends, so
//! the autopilot model's ATTITUDE answers the headings (the closed loop over
//! a real link); the simulator then acknowledges the commands itself.

mod packets;
mod state;

use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::UdpSocket;
use tokio::time::Instant;

use crate::estimator::angle;
use crate::live::signing::LinkSigning;
use crate::replay::report::ErrorStats;
use crate::sim::autopilot::Ekf3Status;
use crate::sim::Simulator;
use crate::tlog::{Frame, TlogDecoder};
use packets::{garbage, SpoofPeer};
use state::State;

/// How the stand-in behaves.
#[derive(Debug, Clone)]
pub struct StandinOptions {
    /// Log seconds per wall second.
    pub speed: f64,
    /// Answer SET_MESSAGE_INTERVAL (false: stay silent, to test the fallback).
    pub ack_intervals: bool,
    pub ack_source_set: bool,
    /// How long to wait for the bridge's first packet.
    pub wait_for_bridge: Duration,
    /// How long to keep listening after the last record.
    pub linger: Duration,
    /// Stop playing (stay silent) from this log time to that one, seconds: a link fault.
    pub silence: Option<(f64, f64)>,
    /// Send a datagram of garbage (random bytes with MAVLink start markers,
    /// and a packet of an unknown message id) after every this many records.
    pub garbage_every: Option<usize>,
    /// MAVLink 2 signing: every record played and every reply is re-encoded
    /// and signed with this key and link id, and the bridge's packets are
    /// checked against the key (counted in the report).
    pub signing: Option<([u8; 32], u8)>,
    /// A second peer on the same link.
    pub spoofer: Option<Spoofer>,
    /// With a simulator: ask its autopilot to arm at this log time, s, and
    /// again every `arm_retry_s` until it does.
    pub arm_after_s: Option<f64>,
    pub arm_retry_s: f64,
    /// A ground station listening here (as SITL's `--out`): it gets the
    /// autopilot's telemetry and what the bridge broadcasts, and what it
    /// sends reaches the bridge unless it is for the autopilot alone, as
    /// ArduPilot routes between its ports.
    pub gcs: Option<SocketAddr>,
}

/// A second peer that sends, from its own socket, a poisoned copy of every
/// HEARTBEAT, RAW_IMU, ATTITUDE and GPS_RAW_INT played, under its own ids:
/// the field turned by 180°, the yaw by 90°, the GPS health inverted (no fix
/// while the autopilot has one, RTK fixed while it has none). It also
/// answers every command the bridge sends with an ACCEPTED ack, before the
/// autopilot does (or does not). Believed, any of this would show in the
/// headings, the outage detection or the command retries.
#[derive(Debug, Clone)]
pub struct Spoofer {
    pub system_id: u8,
    pub component_id: u8,
    /// Sign the spoofed packets with this key and link id (a wrong key, or
    /// the right one for a control); `None` sends them unsigned.
    pub signing: Option<([u8; 32], u8)>,
}

impl Default for StandinOptions {
    fn default() -> Self {
        StandinOptions {
            speed: 20.0,
            ack_intervals: true,
            ack_source_set: true,
            wait_for_bridge: Duration::from_secs(10),
            linger: Duration::from_millis(300),
            silence: None,
            garbage_every: None,
            signing: None,
            spoofer: None,
            arm_after_s: None,
            arm_retry_s: 10.0,
            gcs: None,
        }
    }
}

/// A heading that came back, and the truth at its time.
#[derive(Debug, Clone, Copy)]
pub struct Heading {
    /// Log time of the last record played when it arrived.
    pub log_s: f64,
    /// Its `usec`, as autopilot boot seconds.
    pub boot_s: f64,
    pub yaw_rad: f64,
    pub variance_rad2: f64,
    pub truth_rad: Option<f64>,
    /// The component it came from.
    pub component_id: u8,
}

/// What came back from the bridge.
#[derive(Debug, Clone, Default)]
pub struct StandinReport {
    pub records_played: u64,
    pub log_duration_s: f64,
    pub wall_s: f64,
    /// (system, component, mavtype, autopilot) of each HEARTBEAT received.
    pub heartbeats: Vec<(u8, u8, u8, u8)>,
    /// SET_MESSAGE_INTERVAL requests: (message id, interval µs).
    pub interval_requests: Vec<(u32, f32)>,
    /// REQUEST_DATA_STREAM requests: (stream id, rate Hz).
    pub data_stream_requests: Vec<(u8, u16)>,
    /// SET_EKF_SOURCE_SET commands: (log s, set).
    pub source_sets: Vec<(f64, u8)>,
    pub headings: Vec<Heading>,
    /// ODOMETRY keep-alives: (log s, frame_id, child_frame_id, quality).
    pub keepalives: Vec<(f64, u8, u8, i8)>,
    /// STATUSTEXTs: (log s, severity, text); NAMED_VALUE_FLOATs: (log s, name, value).
    pub statustexts: Vec<(f64, u8, String)>,
    pub named_values: Vec<(f64, String, f32)>,
    /// GPS outages in the log (fix below 3D): (start, end) log s.
    pub gps_outages: Vec<(f64, f64)>,
    /// Inside those outages, against the truth: the uncompensated magnetometer
    /// heading and the autopilot's own ATTITUDE yaw.
    pub raw_outage: ErrorStats,
    pub autopilot_outage: ErrorStats,
    pub undecodable: u64,
    pub garbage_sent: u64,
    /// With `signing`: packets from the bridge whose signature verifies
    /// against the key, and those that are unsigned or do not.
    pub signed_ok: u64,
    pub not_signed_ok: u64,
    /// Packets the spoofer sent.
    pub spoofed_sent: u64,
    /// With a simulator: arm requests (log s, accepted) and the autopilot
    /// model's state at the end.
    pub arming: Vec<(f64, bool)>,
    pub autopilot: Option<Ekf3Status>,
    /// Packets routed from the ground station to the bridge, and from the
    /// bridge to the ground station.
    pub routed_to_bridge: u64,
    pub routed_to_gcs: u64,
    /// The autopilot's own yaw in the first and the last 60 s of each outage.
    pub autopilot_outage_first_60_s: ErrorStats,
    pub autopilot_outage_last_60_s: ErrorStats,
}

impl StandinReport {
    /// Error statistics of the headings inside `window` (log s) that have truth.
    pub fn heading_errors(&self, window: (f64, f64)) -> ErrorStats {
        let mut s = ErrorStats::default();
        for h in &self.headings {
            if h.log_s >= window.0 && h.log_s < window.1 {
                if let Some(t) = h.truth_rad {
                    s.add(angle::diff(h.yaw_rad, t));
                }
            }
        }
        s
    }
}

/// Decodes a whole tlog held in memory into records (UNIX µs, packet).
pub fn records_from_tlog(bytes: &[u8]) -> Vec<(u64, Frame)> {
    let mut d = TlogDecoder::new();
    let mut out = Vec::new();
    for chunk in bytes.chunks(crate::tlog::PUSH_LEN) {
        d.push(chunk);
        while let Some(r) = d.next_record() {
            out.push((r.time_usec, r.frame));
        }
    }
    d.finish();
    while let Some(r) = d.next_record() {
        out.push((r.time_usec, r.frame));
    }
    out
}

/// What went wrong in [`play_to_run`].
#[derive(Debug, thiserror::Error)]
pub enum PlayError {
    #[error("stand-in autopilot: {0}")]
    Standin(#[from] std::io::Error),
    #[error("bridge: {0}")]
    Bridge(#[from] crate::live::LiveError),
    #[error("bridge task: {0}")]
    Task(#[from] tokio::task::JoinError),
}

/// Plays `records` to a real [`crate::live::run`] on loopback: binds the
/// stand-in, tells `on_bound` where, starts the bridge on `udpout:` to it,
/// plays, stops the bridge, and returns what each side saw.
///
/// # Errors
/// The stand-in's socket fails, or the bridge does not start or stop cleanly.
pub async fn play_to_run(
    records: Vec<(u64, Frame)>,
    cfg: crate::config::Config,
    opts: &StandinOptions,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<(StandinReport, crate::live::RunSummary), PlayError> {
    let (standin, addr) = Standin::bind(records).await?;
    run_against(standin, addr, cfg, opts, on_bound).await
}

/// [`play_to_run`] with the simulator stepped live instead of records: the
/// bridge's headings reach the autopilot model.
///
/// # Errors
/// As [`play_to_run`].
pub async fn play_sim_to_run(
    sim: Simulator,
    cfg: crate::config::Config,
    opts: &StandinOptions,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<(StandinReport, crate::live::RunSummary), PlayError> {
    let (standin, addr) = Standin::bind_sim(sim).await?;
    run_against(standin, addr, cfg, opts, on_bound).await
}

async fn run_against(
    standin: Standin,
    addr: SocketAddr,
    cfg: crate::config::Config,
    opts: &StandinOptions,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<(StandinReport, crate::live::RunSummary), PlayError> {
    on_bound(addr);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let url = format!("udpout:{addr}");
    let bridge = tokio::spawn(async move {
        crate::live::run(cfg, &url, async {
            let _ = stop_rx.await;
        })
        .await
    });
    let report = standin.play(opts).await;
    let _ = stop_tx.send(());
    let summary = bridge.await??;
    Ok((report?, summary))
}

/// The ground station's port of the stand-in.
/// The ground station's link. Like an ArduPilot telemetry port with its own
/// stream rates (`SRn_*`), it gets each stream at most [`GCS_STREAM_HZ`] of
/// wall time however fast the log plays; the answers to the ground station
/// (parameters, texts, acks) go as they come.
pub(crate) struct GcsPort {
    socket: UdpSocket,
    to: SocketAddr,
    last_sent: std::sync::Mutex<std::collections::HashMap<u32, Instant>>,
}

/// The most, per message id and second of wall time, the ground station
/// gets of a stream.
pub const GCS_STREAM_HZ: f64 = 10.0;

/// PARAM_VALUE, COMMAND_ACK, STATUSTEXT: what answers the ground station.
const GCS_ANSWERS: [u32; 3] = [22, 77, 253];

impl GcsPort {
    /// Whether it went (a stream above its rate does not).
    pub(super) async fn send(&self, msg_id: u32, bytes: &[u8]) -> bool {
        if !GCS_ANSWERS.contains(&msg_id) {
            let now = Instant::now();
            let mut last = self.last_sent.lock().unwrap_or_else(|e| e.into_inner());
            let gap = Duration::from_secs_f64(1.0 / GCS_STREAM_HZ);
            if last.get(&msg_id).is_some_and(|t| now < *t + gap) {
                return false;
            }
            last.insert(msg_id, now);
        }
        // A ground station that is not listening loses packets, not the run.
        let _ = self.socket.send_to(bytes, self.to).await;
        true
    }
}

/// The next datagram from the ground station (its length); never, without one.
async fn recv_gcs(gcs: Option<&GcsPort>, buf: &mut [u8]) -> std::io::Result<usize> {
    match gcs {
        Some(g) => {
            let (n, from) = g.socket.recv_from(buf).await?;
            // Only the ground station's own address is a ground station.
            Ok(if from == g.to { n } else { 0 })
        }
        None => std::future::pending().await,
    }
}

pub struct Standin {
    socket: UdpSocket,
    records: Vec<(u64, Frame)>,
    sim: Option<Box<Simulator>>,
}

impl Standin {
    /// Binds `127.0.0.1:0`.
    ///
    /// # Errors
    /// The socket cannot be bound.
    pub async fn bind(records: Vec<(u64, Frame)>) -> std::io::Result<(Standin, SocketAddr)> {
        let socket = UdpSocket::bind("127.0.0.1:0").await?;
        let addr = socket.local_addr()?;
        Ok((
            Standin {
                socket,
                records,
                sim: None,
            },
            addr,
        ))
    }

    /// Binds `127.0.0.1:0` to play `sim`, stepped as the records fall due.
    ///
    /// # Errors
    /// The socket cannot be bound.
    pub async fn bind_sim(sim: Simulator) -> std::io::Result<(Standin, SocketAddr)> {
        let (mut standin, addr) = Standin::bind(Vec::new()).await?;
        standin.sim = Some(Box::new(sim));
        Ok((standin, addr))
    }

    /// Plays every record, then lingers; returns what came back.
    ///
    /// # Errors
    /// The socket failed, or the bridge sent nothing within `wait_for_bridge`.
    pub async fn play(self, opts: &StandinOptions) -> std::io::Result<StandinReport> {
        let t0 = match &self.sim {
            Some(sim) => sim.start_unix_us(),
            None => self.records.first().map_or(0, |r| r.0),
        };
        let mut st = State {
            signer: opts.signing.map(|(k, l)| LinkSigning::new(k, l, false)),
            key: opts.signing.map(|(k, _)| k),
            next_arm_s: opts.arm_after_s,
            sim: self.sim,
            ..Default::default()
        };
        let mut records = self.records.into_iter();
        let spoofer = match &opts.spoofer {
            Some(sp) => Some(SpoofPeer {
                socket: UdpSocket::bind("127.0.0.1:0").await?,
                ids: (sp.system_id, sp.component_id),
                signer: sp.signing.map(|(k, l)| LinkSigning::new(k, l, false)),
            }),
            None => None,
        };
        st.spoofer = spoofer;
        let gcs = match opts.gcs {
            Some(to) => {
                let any = if to.ip().is_loopback() {
                    "127.0.0.1:0"
                } else {
                    "0.0.0.0:0"
                };
                Some(GcsPort {
                    socket: UdpSocket::bind(any).await?,
                    to,
                    last_sent: Default::default(),
                })
            }
            None => None,
        };
        let gcs = gcs.as_ref();
        let mut buf = [0u8; 2048];
        let mut gcs_buf = [0u8; 2048];
        let peer = match tokio::time::timeout(opts.wait_for_bridge, self.socket.recv_from(&mut buf))
            .await
        {
            Ok(Ok((n, peer))) => {
                st.on_datagram(&buf[..n], &self.socket, peer, gcs, opts)
                    .await;
                peer
            }
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "the bridge sent nothing",
                ))
            }
        };
        let start = Instant::now();
        let speed = opts.speed.max(1e-3);
        let mut i = 0;
        let mut next = st.next_record(&mut records);
        let end = loop {
            let due = next.as_ref().map(|(t, _)| {
                let log_s = t.saturating_sub(t0) as f64 * 1e-6;
                start + Duration::from_secs_f64(log_s / speed)
            });
            let Some(due) = due else {
                break Instant::now() + opts.linger;
            };
            if Instant::now() >= due {
                let Some((t, frame)) = next.take() else {
                    continue;
                };
                next = st.next_record(&mut records);
                i += 1;
                let log_s = t.saturating_sub(t0) as f64 * 1e-6;
                if let Some((a, b)) = opts.silence {
                    if log_s >= a && log_s < b {
                        continue;
                    }
                }
                st.log_s = log_s;
                st.maybe_arm(opts);
                st.on_played(t, &frame);
                let wire = st.wire(&frame);
                self.socket.send_to(&wire, peer).await?;
                if let Some(g) = gcs {
                    let _ = g.send(frame.msg_id(), &wire).await;
                }
                st.spoof(&frame, peer).await?;
                if opts.garbage_every.is_some_and(|n| n > 0 && i % n == 0) {
                    self.socket.send_to(&garbage(i as u64), peer).await?;
                    st.report.garbage_sent += 1;
                }
                continue;
            }
            tokio::select! {
                _ = tokio::time::sleep_until(due) => {}
                r = self.socket.recv_from(&mut buf) => {
                    let (n, from) = r?;
                    st.on_datagram(&buf[..n], &self.socket, from, gcs, opts).await;
                }
                r = recv_gcs(gcs, &mut gcs_buf) => {
                    st.from_gcs(&gcs_buf[..r?], &self.socket, peer).await;
                }
            }
        };
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(end) => break,
                r = self.socket.recv_from(&mut buf) => {
                    let (n, from) = r?;
                    st.on_datagram(&buf[..n], &self.socket, from, gcs, opts).await;
                }
                r = recv_gcs(gcs, &mut gcs_buf) => {
                    st.from_gcs(&gcs_buf[..r?], &self.socket, peer).await;
                }
            }
        }
        st.report.records_played = i as u64;
        st.report.log_duration_s = st.log_s;
        st.report.wall_s = start.elapsed().as_secs_f64();
        st.finish();
        Ok(st.report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_ground_station_gets_streams_at_its_rate_and_every_answer() {
        let listener = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let g = GcsPort {
            socket: UdpSocket::bind("127.0.0.1:0").await.unwrap(),
            to: listener.local_addr().unwrap(),
            last_sent: Default::default(),
        };
        let mut went = (0, 0);
        for _ in 0..20 {
            // ATTITUDE, as a log played fast sends it.
            went.0 += usize::from(g.send(30, b"attitude").await);
            // PARAM_VALUE, as a list answers.
            went.1 += usize::from(g.send(22, b"param").await);
        }
        assert_eq!(went, (1, 20));
        tokio::time::sleep(Duration::from_secs_f64(1.0 / GCS_STREAM_HZ)).await;
        assert!(g.send(30, b"attitude").await);
    }
}
