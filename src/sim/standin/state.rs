//! What the stand-in keeps while it plays: the records still to play, the
//! truth to score against, and its answers to what the bridge sends.

// REQUEST_DATA_STREAM is deprecated in the XML, but it is the fallback that
// older ArduPilot firmware still honours.
#![allow(deprecated)]

use std::net::SocketAddr;

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, MavResult, COMMAND_ACK_DATA};
use mavlink::{MavHeader, Message};
use tokio::net::UdpSocket;

use super::packets::{encode, packet_len, poisoned, signature_verifies, SpoofPeer};
use super::{GcsPort, Heading, StandinOptions, StandinReport};
use crate::estimator::{angle, heading};
use crate::live::signing::LinkSigning;
use crate::sim::Simulator;
use crate::tlog::{Frame, TlogDecoder};

#[derive(Default)]
pub(super) struct State {
    pub(super) report: StandinReport,
    /// Signs what the autopilot sends (`StandinOptions::signing`).
    pub(super) signer: Option<LinkSigning>,
    /// The key the bridge's signatures are checked against.
    pub(super) key: Option<[u8; 32]>,
    pub(super) spoofer: Option<SpoofPeer>,
    /// Played tick by tick instead of records, and told what comes back.
    pub(super) sim: Option<Box<Simulator>>,
    /// Records of the tick stepped last, not yet played.
    pub(super) sim_pending: std::collections::VecDeque<(u64, Frame)>,
    pub(super) next_arm_s: Option<f64>,
    pub(super) log_s: f64,
    /// The autopilot's ids, from the log's first HEARTBEAT.
    pub(super) autopilot: Option<(u8, u8)>,
    /// The ground station's system id, from its packets.
    pub(super) gcs_system: Option<u8>,
    pub(super) last_attitude: Option<(f64, f64)>,
    /// (boot s of the ATTITUDE before it, yaw, roll, pitch) per SIMSTATE.
    pub(super) truth: Vec<(f64, f64)>,
    pub(super) last_truth: Option<(f64, f64, f64)>,
    pub(super) position: Option<(f64, f64, f64)>,
    pub(super) declination: Option<(f64, f64)>,
    pub(super) outage_start: Option<f64>,
    /// (log s, autopilot yaw error) inside outages, for the last 60 s of each.
    pub(super) outage_errors: Vec<(f64, f64)>,
}

impl State {
    /// The next record to play: from the simulator (stepping it) or the list.
    pub(super) fn next_record(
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
    pub(super) fn maybe_arm(&mut self, opts: &StandinOptions) {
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
    pub(super) fn wire(&self, frame: &Frame) -> Vec<u8> {
        match (&self.signer, frame.parse()) {
            (Some(s), Ok(msg)) => encode(Some(s), frame.header(), &msg),
            _ => frame.as_bytes().to_vec(),
        }
    }

    /// The spoofer's copy of a record, if it sends one.
    pub(super) async fn spoof(&mut self, frame: &Frame, to: SocketAddr) -> std::io::Result<()> {
        let (Some(sp), Ok(msg)) = (&self.spoofer, frame.parse()) else {
            return Ok(());
        };
        if let Some(m) = poisoned(msg) {
            sp.send(&m, to).await?;
            self.report.spoofed_sent += 1;
        }
        Ok(())
    }

    pub(super) fn on_played(&mut self, t_us: u64, frame: &Frame) {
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
}

/// The packets of a datagram (it may hold several); the tlog decoder frames
/// them once each is given a record timestamp.
fn frames(bytes: &[u8]) -> Vec<Frame> {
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
    let mut out = Vec::new();
    while let Some(r) = d.next_record() {
        out.push(r.frame);
    }
    out
}

impl State {
    pub(super) async fn on_datagram(
        &mut self,
        bytes: &[u8],
        socket: &UdpSocket,
        from: SocketAddr,
        gcs: Option<&GcsPort>,
        opts: &StandinOptions,
    ) {
        for frame in frames(bytes) {
            self.on_frame(frame, socket, from, gcs, opts).await;
        }
    }

    async fn on_frame(
        &mut self,
        frame: Frame,
        socket: &UdpSocket,
        from: SocketAddr,
        gcs: Option<&GcsPort>,
        opts: &StandinOptions,
    ) {
        if let Some(key) = &self.key {
            if signature_verifies(key, frame.as_bytes()) {
                self.report.signed_ok += 1;
            } else {
                self.report.not_signed_ok += 1;
            }
        }
        let Ok(msg) = frame.parse() else {
            self.report.undecodable += 1;
            return;
        };
        if let Some(g) = gcs {
            // What has no target, or targets the ground station's system.
            let to_gcs = match msg.target_system_id() {
                None | Some(0) => true,
                Some(s) => Some(s) == self.gcs_system,
            };
            if to_gcs && g.send(frame.msg_id(), frame.as_bytes()).await {
                self.report.routed_to_gcs += 1;
            }
        }
        self.on_reply(frame.header(), msg, socket, from, opts).await;
    }

    /// A datagram from the ground station: what is not for the autopilot
    /// alone goes on to the bridge, as sent.
    pub(super) async fn from_gcs(&mut self, bytes: &[u8], socket: &UdpSocket, bridge: SocketAddr) {
        for frame in frames(bytes) {
            let Ok(msg) = frame.parse() else { continue };
            self.gcs_system = Some(frame.header().system_id as u8);
            let for_autopilot_alone = match (
                self.autopilot,
                msg.target_system_id(),
                msg.target_component_id(),
            ) {
                (Some((s, c)), Some(ts), Some(tc)) => ts == s && tc == c,
                _ => false,
            };
            if !for_autopilot_alone {
                // A lost packet is what the ground station's retries are for.
                let _ = socket.send_to(frame.as_bytes(), bridge).await;
                self.report.routed_to_bridge += 1;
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
    pub(super) fn finish(&mut self) {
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
