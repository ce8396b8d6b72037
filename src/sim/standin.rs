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

// REQUEST_DATA_STREAM is deprecated in the XML, but it is the fallback that
// older ArduPilot firmware still honours.
#![allow(deprecated)]

use std::net::SocketAddr;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, MavResult, COMMAND_ACK_DATA};
use mavlink::{MavHeader, MavlinkVersion};
use tokio::net::UdpSocket;
use tokio::time::Instant;

use crate::estimator::angle;
use crate::estimator::heading;
use crate::live::signing::LinkSigning;
use crate::replay::report::ErrorStats;
use crate::sim::autopilot::Ekf3Status;
use crate::sim::Simulator;
use crate::tlog::{Frame, TlogDecoder};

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
        let mut buf = [0u8; 2048];
        let peer = match tokio::time::timeout(opts.wait_for_bridge, self.socket.recv_from(&mut buf))
            .await
        {
            Ok(Ok((n, peer))) => {
                st.on_datagram(&buf[..n], &self.socket, peer, opts).await;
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
                self.socket.send_to(&st.wire(&frame), peer).await?;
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
                    st.on_datagram(&buf[..n], &self.socket, from, opts).await;
                }
            }
        };
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(end) => break,
                r = self.socket.recv_from(&mut buf) => {
                    let (n, from) = r?;
                    st.on_datagram(&buf[..n], &self.socket, from, opts).await;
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

/// The spoofer's own socket and ids.
struct SpoofPeer {
    socket: UdpSocket,
    ids: (u8, u8),
    signer: Option<LinkSigning>,
}

impl SpoofPeer {
    async fn send(&self, msg: &MavMessage, to: SocketAddr) -> std::io::Result<()> {
        let header = MavHeader {
            system_id: u32::from(self.ids.0),
            component_id: self.ids.1,
            sequence: 0,
        };
        self.socket
            .send_to(&encode(self.signer.as_ref(), header, msg), to)
            .await?;
        Ok(())
    }
}

/// `msg` as a MAVLink 2 packet, signed when a signer is given.
fn encode(signer: Option<&LinkSigning>, header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    match signer {
        Some(s) => s.sign(header, msg).raw_bytes().to_vec(),
        None => Frame::encode(MavlinkVersion::V2, header, msg)
            .as_bytes()
            .to_vec(),
    }
}

/// The spoofer's version of a record: the same message, poisoned.
fn poisoned(msg: MavMessage) -> Option<MavMessage> {
    Some(match msg {
        MavMessage::HEARTBEAT(h) => MavMessage::HEARTBEAT(h),
        MavMessage::ATTITUDE(mut a) => {
            a.yaw = angle::wrap_pi(f64::from(a.yaw) + std::f64::consts::FRAC_PI_2) as f32;
            MavMessage::ATTITUDE(a)
        }
        MavMessage::RAW_IMU(mut m) => {
            m.xmag = m.xmag.saturating_neg();
            m.ymag = m.ymag.saturating_neg();
            MavMessage::RAW_IMU(m)
        }
        MavMessage::GPS_RAW_INT(mut g) => {
            use mavlink::dialects::ardupilotmega::GpsFixType;
            let healthy = g.fix_type as u8 >= 3;
            if healthy {
                g.fix_type = GpsFixType::GPS_FIX_TYPE_NO_FIX;
            } else {
                g.fix_type = GpsFixType::GPS_FIX_TYPE_RTK_FIXED;
                g.satellites_visible = 20;
                g.eph = 60;
                g.h_acc = 100;
                g.vel_acc = 50;
                g.lat = 473_977_418;
                g.lon = 85_455_939;
            }
            MavMessage::GPS_RAW_INT(g)
        }
        _ => return None,
    })
}

#[derive(Default)]
struct State {
    report: StandinReport,
    /// Signs what the autopilot sends (`StandinOptions::signing`).
    signer: Option<LinkSigning>,
    /// The key the bridge's signatures are checked against.
    key: Option<[u8; 32]>,
    spoofer: Option<SpoofPeer>,
    /// Played tick by tick instead of records, and told what comes back.
    sim: Option<Box<Simulator>>,
    /// Records of the tick stepped last, not yet played.
    sim_pending: std::collections::VecDeque<(u64, Frame)>,
    next_arm_s: Option<f64>,
    log_s: f64,
    /// The autopilot's ids, from the log's first HEARTBEAT.
    autopilot: Option<(u8, u8)>,
    last_attitude: Option<(f64, f64)>,
    /// (boot s of the ATTITUDE before it, yaw, roll, pitch) per SIMSTATE.
    truth: Vec<(f64, f64)>,
    last_truth: Option<(f64, f64, f64)>,
    position: Option<(f64, f64, f64)>,
    declination: Option<(f64, f64)>,
    outage_start: Option<f64>,
    /// (log s, autopilot yaw error) inside outages, for the last 60 s of each.
    outage_errors: Vec<(f64, f64)>,
}

impl State {
    /// The next record to play: from the simulator (stepping it) or the list.
    fn next_record(
        &mut self,
        records: &mut std::vec::IntoIter<(u64, Frame)>,
    ) -> Option<(u64, Frame)> {
        let Some(sim) = self.sim.as_mut() else {
            return records.next();
        };
        let mut batch = Vec::new();
        while self.sim_pending.is_empty() && sim.step(&mut batch) {
            self.sim_pending.extend(batch.drain(..));
        }
        self.sim_pending.pop_front()
    }

    /// The pilot's arm request, once due (and again until it is accepted).
    fn maybe_arm(&mut self, opts: &StandinOptions) {
        let (Some(sim), Some(at)) = (self.sim.as_mut(), self.next_arm_s) else {
            return;
        };
        if self.log_s < at {
            return;
        }
        let ok = sim.arm_request().is_ok();
        self.report.arming.push((self.log_s, ok));
        self.next_arm_s = (!ok).then(|| at + opts.arm_retry_s.max(0.1));
    }

    /// The bytes to send for a record: as recorded, or re-encoded and signed.
    fn wire(&self, frame: &Frame) -> Vec<u8> {
        match (&self.signer, frame.parse()) {
            (Some(s), Ok(msg)) => encode(Some(s), frame.header(), &msg),
            _ => frame.as_bytes().to_vec(),
        }
    }

    /// The spoofer's copy of a record, if it sends one.
    async fn spoof(&mut self, frame: &Frame, to: SocketAddr) -> std::io::Result<()> {
        let (Some(sp), Ok(msg)) = (&self.spoofer, frame.parse()) else {
            return Ok(());
        };
        if let Some(m) = poisoned(msg) {
            sp.send(&m, to).await?;
            self.report.spoofed_sent += 1;
        }
        Ok(())
    }

    fn on_played(&mut self, t_us: u64, frame: &Frame) {
        let Ok(msg) = frame.parse() else {
            return;
        };
        let h = frame.header();
        let in_outage = self.outage_start.is_some();
        match msg {
            MavMessage::HEARTBEAT(_) if self.autopilot.is_none() => {
                self.autopilot = Some((h.system_id as u8, h.component_id));
            }
            MavMessage::ATTITUDE(a) => {
                self.last_attitude = Some((f64::from(a.time_boot_ms) * 1e-3, f64::from(a.yaw)));
            }
            MavMessage::SIMSTATE(s) => {
                let (roll, pitch, yaw) = (f64::from(s.roll), f64::from(s.pitch), f64::from(s.yaw));
                if let Some((boot_s, att_yaw)) = self.last_attitude {
                    self.truth.push((boot_s, yaw));
                    if let Some(start) = self.outage_start {
                        let e = angle::diff(att_yaw, yaw);
                        self.report.autopilot_outage.add(e);
                        if self.log_s - start < 60.0 {
                            self.report.autopilot_outage_first_60_s.add(e);
                        }
                        self.outage_errors.push((self.log_s, e));
                    }
                }
                self.last_truth = Some((roll, pitch, yaw));
            }
            MavMessage::GPS_RAW_INT(g) => {
                let fix = g.fix_type as u8;
                if fix >= 3 {
                    self.position = Some((
                        f64::from(g.lat) * 1e-7,
                        f64::from(g.lon) * 1e-7,
                        f64::from(g.alt) * 1e-3,
                    ));
                    if let Some(s) = self.outage_start.take() {
                        self.report.gps_outages.push((s, self.log_s));
                    }
                } else if self.outage_start.is_none() && self.position.is_some() {
                    self.outage_start = Some(self.log_s);
                }
            }
            MavMessage::RAW_IMU(m) if in_outage => {
                let (Some((roll, pitch, yaw)), Some((lat, lon, alt))) =
                    (self.last_truth, self.position)
                else {
                    return;
                };
                let decl = match self.declination {
                    Some((d, _)) => d,
                    None => {
                        let Some(f) = heading::earth_field(lat, lon, alt, t_us as f64 * 1e-6)
                        else {
                            return;
                        };
                        self.declination = Some((f.declination_rad, 0.0));
                        f.declination_rad
                    }
                };
                let field = [f64::from(m.xmag), f64::from(m.ymag), f64::from(m.zmag)];
                let raw = heading::magnetic_heading(field, roll, pitch) + decl;
                self.report.raw_outage.add(angle::diff(raw, yaw));
            }
            _ => {}
        }
    }

    async fn on_datagram(
        &mut self,
        bytes: &[u8],
        socket: &UdpSocket,
        from: SocketAddr,
        opts: &StandinOptions,
    ) {
        // A datagram may hold several packets; the tlog decoder frames them
        // once each is given a record timestamp.
        let mut d = TlogDecoder::new();
        let mut framed = Vec::with_capacity(bytes.len() + 8);
        let mut rest = bytes;
        while !rest.is_empty() {
            let n = packet_len(rest).unwrap_or(rest.len()).min(rest.len());
            framed.extend_from_slice(&crate::tlog::MIN_TIME_USEC.to_be_bytes());
            framed.extend_from_slice(&rest[..n]);
            rest = &rest[n..];
        }
        d.push(&framed);
        d.finish();
        while let Some(r) = d.next_record() {
            if let Some(key) = &self.key {
                if signature_verifies(key, r.frame.as_bytes()) {
                    self.report.signed_ok += 1;
                } else {
                    self.report.not_signed_ok += 1;
                }
            }
            match r.frame.parse() {
                Ok(msg) => {
                    self.on_reply(r.frame.header(), msg, socket, from, opts)
                        .await
                }
                Err(_) => self.report.undecodable += 1,
            }
        }
    }

    async fn on_reply(
        &mut self,
        h: MavHeader,
        msg: MavMessage,
        socket: &UdpSocket,
        from: SocketAddr,
        opts: &StandinOptions,
    ) {
        let ack = |command| {
            MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command,
                result: MavResult::MAV_RESULT_ACCEPTED,
                progress: 0,
                result_param2: 0,
                target_system: h.system_id as u8,
                target_component: h.component_id,
            })
        };
        if let (MavMessage::COMMAND_LONG(c), Some(sp)) = (&msg, &self.spoofer) {
            let fake = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command: c.command,
                result: MavResult::MAV_RESULT_ACCEPTED,
                progress: 0,
                result_param2: 0,
                target_system: h.system_id as u8,
                target_component: h.component_id,
            });
            if sp.send(&fake, from).await.is_ok() {
                self.report.spoofed_sent += 1;
            }
        }
        if let Some(sim) = self.sim.as_mut() {
            // The simulator acknowledges commands itself, with its records.
            sim.on_message(&h, &msg);
        }
        let simulated = self.sim.is_some();
        let reply = match msg {
            MavMessage::HEARTBEAT(hb) => {
                self.report.heartbeats.push((
                    h.system_id as u8,
                    h.component_id,
                    hb.mavtype as u8,
                    hb.autopilot as u8,
                ));
                None
            }
            MavMessage::COMMAND_LONG(c) => match c.command {
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                    self.report
                        .interval_requests
                        .push((c.param1 as u32, c.param2));
                    (opts.ack_intervals && !simulated).then(|| ack(c.command))
                }
                MavCmd::MAV_CMD_SET_EKF_SOURCE_SET => {
                    self.report.source_sets.push((self.log_s, c.param1 as u8));
                    (opts.ack_source_set && !simulated).then(|| ack(c.command))
                }
                _ => None,
            },
            MavMessage::REQUEST_DATA_STREAM(r) => {
                self.report
                    .data_stream_requests
                    .push((r.req_stream_id as u8, r.req_message_rate));
                None
            }
            MavMessage::VISION_POSITION_ESTIMATE(v) => {
                self.report.headings.push(Heading {
                    log_s: self.log_s,
                    boot_s: v.usec as f64 * 1e-6,
                    yaw_rad: f64::from(v.yaw),
                    variance_rad2: f64::from(v.covariance[20]),
                    truth_rad: None,
                    component_id: h.component_id,
                });
                None
            }
            MavMessage::ODOMETRY(o) => {
                self.report.keepalives.push((
                    self.log_s,
                    o.frame_id as u8,
                    o.child_frame_id as u8,
                    o.quality,
                ));
                None
            }
            MavMessage::STATUSTEXT(t) => {
                let text = t.text.to_str().unwrap_or("").to_string();
                self.report
                    .statustexts
                    .push((self.log_s, t.severity as u8, text));
                None
            }
            MavMessage::NAMED_VALUE_FLOAT(v) => {
                let name = v.name.to_str().unwrap_or("").to_string();
                self.report.named_values.push((self.log_s, name, v.value));
                None
            }
            _ => None,
        };
        if let (Some(m), Some((sys, comp))) = (reply, self.autopilot) {
            let header = MavHeader {
                system_id: u32::from(sys),
                component_id: comp,
                sequence: 0,
            };
            let f = encode(self.signer.as_ref(), header, &m);
            // A lost ACK is what the bridge's retries are for.
            let _ = socket.send_to(&f, from).await;
        }
    }

    /// Scores each heading against the truth interpolated at its boot time.
    fn finish(&mut self) {
        if let Some(s) = self.outage_start.take() {
            self.report.gps_outages.push((s, self.log_s));
        }
        for &(a, b) in &self.report.gps_outages {
            for &(t, e) in &self.outage_errors {
                if t >= (b - 60.0).max(a) && t < b {
                    self.report.autopilot_outage_last_60_s.add(e);
                }
            }
        }
        self.report.autopilot = self.sim.as_ref().and_then(|s| s.autopilot_status());
        self.truth.sort_by(|a, b| a.0.total_cmp(&b.0));
        for h in &mut self.report.headings {
            let i = self.truth.partition_point(|&(t, _)| t < h.boot_s);
            h.truth_rad = match (
                i.checked_sub(1).and_then(|k| self.truth.get(k)),
                self.truth.get(i),
            ) {
                (Some(&(t0, y0)), Some(&(t1, y1))) if t1 - t0 < 1.0 && t1 > t0 => {
                    Some(angle::lerp(y0, y1, (h.boot_s - t0) / (t1 - t0)))
                }
                (_, Some(&(t1, y1))) if (t1 - h.boot_s).abs() < 0.05 => Some(y1),
                _ => None,
            };
        }
    }
}

/// Checks a packet's signature the way the MAVLink 2 specification defines it,
/// independently of the `mavlink` crate: the first 6 bytes of
/// SHA-256(key ‖ the packet up to and including the timestamp) are the last 6.
fn signature_verifies(key: &[u8; 32], packet: &[u8]) -> bool {
    use sha2::{Digest, Sha256};
    let signed = packet.first() == Some(&crate::tlog::STX_V2)
        && packet
            .get(2)
            .is_some_and(|f| f & crate::tlog::IFLAG_SIGNED != 0);
    if !signed || packet.len() < 10 + 2 + 13 {
        return false;
    }
    let (body, sig) = packet.split_at(packet.len() - 6);
    let mut h = Sha256::new();
    h.update(key);
    h.update(body);
    h.finalize()[..6] == *sig
}

/// The length of the MAVLink packet at the start of `b`, if it starts with one.
fn packet_len(b: &[u8]) -> Option<usize> {
    match (b.first(), b.get(1), b.get(2)) {
        (Some(&crate::tlog::STX_V1), Some(&len), _) => Some(6 + len as usize + 2),
        (Some(&crate::tlog::STX_V2), Some(&len), Some(&flags)) => Some(
            10 + len as usize
                + 2
                + if flags & crate::tlog::IFLAG_SIGNED != 0 {
                    13
                } else {
                    0
                },
        ),
        _ => None,
    }
}

/// Bytes no autopilot would send: random, sprinkled with start markers, and a
/// well-framed v2 packet of a message id no dialect has.
fn garbage(seed: u64) -> Vec<u8> {
    let mut rng = crate::estimator::rng::SplitMix64::new(seed);
    let mut b: Vec<u8> = (0..64).map(|_| (rng.next_u64() & 0xFF) as u8).collect();
    b[5] = crate::tlog::STX_V2;
    b[30] = crate::tlog::STX_V1;
    let mut unknown = vec![
        crate::tlog::STX_V2,
        4,
        0,
        0,
        0,
        1,
        1,
        0x3F,
        0x9C,
        0x00,
        1,
        2,
        3,
        4,
    ];
    let crc = mavlink::calculate_crc(&unknown[1..], 0);
    unknown.extend_from_slice(&crc.to_le_bytes());
    b.extend_from_slice(&unknown);
    b
}
