//! The live bridge (`magbridge run`): the sans-I/O core driven by a MAVLink
//! link with tokio.
//!
//! One link task owns the connection (a receive loop and a send loop over
//! it, reconnecting with backoff when either fails); the core in between
//! ([`LiveCore`]) gets every message with its arrival time and returns what
//! to send. [`run`] takes the link's URL and a shutdown future, so a test runs
//! the whole program against a stand-in autopilot ([`standin`]).

pub mod check;
pub mod signing;
pub mod store;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage};
use mavlink::error::{MessageReadError, MessageWriteError};
use mavlink::{
    AsyncConnection, AsyncMavConnection, ConnectionAddress, MAVLinkMessageRaw, MavHeader, Message,
};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use crate::config::Config;
use crate::core::bridge::{Bridge, Event, NoObserver, Observer, Outgoing};
use crate::core::check::{self as setup, ParamReader, Vehicle};
use crate::core::citizen::{self, RateMonitor, SourceSwitch, StreamRequests};
use crate::core::notices::{Notice, Severity};
use crate::core::state::StateError;
use crate::estimator::gps::GpsState;
use signing::{LinkSigning, SigningError, Verdict};
use store::StateStore;

/// What `run` could not start with.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("{url}: not a connection URL (udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcpout:HOST:PORT, serial:PATH:BAUD): {reason}")]
    Address { url: String, reason: std::io::Error },
    // `reason`, not `source`: the message carries it already, and a source
    // would be printed a second time by `{:#}` at the top.
    #[error("{url}: cannot open the link: {reason}")]
    Connect { url: String, reason: std::io::Error },
    #[error("the link task stopped unexpectedly")]
    LinkTask,
    #[error("state.dir {0}")]
    State(#[from] StateError),
    #[error(transparent)]
    Signing(#[from] SigningError),
}

/// What a run did, for the demo and the tests.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RunSummary {
    pub counters: crate::core::bridge::Counters,
    pub link: LinkCounters,
    /// Source sets commanded: (wall s since start, set, acknowledged).
    pub source_sets: Vec<(f64, u8, bool)>,
    pub training_samples: u64,
    pub ready: bool,
    pub innovation_rms_deg: Option<f64>,
    /// The bridge went on from a saved state.
    pub restored: bool,
    /// States saved to `state.dir` (periodic and at shutdown).
    pub saves: u64,
    /// Saves that failed, and how many times that was reported (at most once a minute).
    pub failed_saves: u64,
    pub save_fault_reports: u64,
}

/// What happened on the link.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct LinkCounters {
    pub received: u64,
    /// Packets the crate framed but could not decode (unknown id, bad enum), skipped.
    pub malformed: u64,
    pub heartbeats_sent: u64,
    pub commands_sent: u64,
    /// Messages dropped because the link could not take them fast enough.
    pub dropped_out: u64,
    pub reconnects: u64,
    /// Times the autopilot went silent for `link.timeout_s`.
    pub silences: u64,
    /// Packets dropped unread because they were not signed (`link.signing.require`).
    pub unsigned_dropped: u64,
    /// Packets dropped unread because their signature did not verify (another
    /// key, or a timestamp already seen: a replay).
    pub bad_signature_dropped: u64,
}

/// Wall clock: UNIX µs at the start plus tokio's monotonic time since, so that
/// tests with paused time see a consistent clock.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    unix_start_us: u64,
    start: Instant,
}

impl Clock {
    pub fn start() -> Self {
        let unix_start_us = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0);
        Clock {
            unix_start_us,
            start: Instant::now(),
        }
    }

    pub fn now_us(&self) -> u64 {
        self.unix_start_us + self.start.elapsed().as_micros() as u64
    }

    pub fn wall_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

/// One thing from the link task to the core.
#[derive(Debug)]
enum Inbound {
    Message {
        recv_us: u64,
        header: MavHeader,
        msg: MavMessage,
    },
    Malformed,
    /// Dropped by the signature check.
    Rejected(Verdict),
    Down(String),
    Up,
}

/// The link's health as the core sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkState {
    /// No heartbeat from the autopilot yet.
    Waiting,
    Up,
    /// The autopilot has been silent for `link.timeout_s`.
    Silent,
    /// The transport failed; reconnecting.
    Down,
}

impl LinkState {
    pub fn as_str(self) -> &'static str {
        match self {
            LinkState::Waiting => "waiting for autopilot",
            LinkState::Up => "up",
            LinkState::Silent => "autopilot silent",
            LinkState::Down => "reconnecting",
        }
    }
}

/// Keeps the core's GPS and sent events for the link logic.
struct Events<'a> {
    gps: Vec<GpsState>,
    sent: bool,
    /// Whoever else watches the core (the closed loop's scorer).
    outer: &'a mut dyn Observer,
}

impl Observer for Events<'_> {
    fn event(&mut self, e: &Event) {
        self.outer.event(e);
        match e {
            Event::Gps { state, .. } => self.gps.push(*state),
            Event::Sent { .. } => self.sent = true,
            _ => {}
        }
    }
}

/// The live bridge between the link and the sans-I/O [`Bridge`]: the bridge
/// plus the citizen duties (heartbeat, stream requests, source sets, link
/// timeout). Sans-I/O too: wall time is passed in.
pub struct LiveCore {
    cfg: Config,
    pub bridge: Bridge,
    pub out: Vec<Outgoing>,
    pub link_state: LinkState,
    last_heard_s: f64,
    streams: Option<StreamRequests>,
    rates: RateMonitor,
    pub source: SourceSwitch,
    pub link: LinkCounters,
    sequence: u8,
    /// When packets dropped by the signature check were last reported (wall s).
    rejected_reported_s: Option<f64>,
    /// Source-set outcomes already passed to the bridge.
    source_sets_told: usize,
    /// The vehicle type of the autopilot's heartbeat.
    vehicle: Option<Vehicle>,
    /// The setup check at connect, while it reads parameters; `checked`
    /// once it has reported.
    params: Option<ParamReader>,
    checked: bool,
}

impl LiveCore {
    pub fn new(cfg: &Config) -> Self {
        Self::with_bridge(cfg, Bridge::new(cfg))
    }

    /// Around a bridge that may come from a saved state.
    pub fn with_bridge(cfg: &Config, bridge: Bridge) -> Self {
        LiveCore {
            cfg: cfg.clone(),
            bridge,
            out: Vec::new(),
            link_state: LinkState::Waiting,
            last_heard_s: 0.0,
            streams: None,
            rates: RateMonitor::default(),
            source: SourceSwitch::default(),
            link: LinkCounters::default(),
            sequence: 0,
            rejected_reported_s: None,
            source_sets_told: 0,
            vehicle: None,
            params: None,
            checked: false,
        }
    }

    /// The system id we send with: the autopilot's once known, else the configured one, else 1.
    fn our_system_id(&self) -> u8 {
        match self.bridge.autopilot() {
            Some((s, _)) => s,
            None if self.cfg.input.system_id != 0 => self.cfg.input.system_id,
            None => 1,
        }
    }

    fn push(&mut self, msg: MavMessage) {
        self.out.push(Outgoing {
            header: MavHeader {
                system_id: u32::from(self.our_system_id()),
                component_id: self.cfg.output.component_id,
                sequence: self.sequence,
            },
            msg,
        });
        self.sequence = self.sequence.wrapping_add(1);
    }

    pub fn heartbeat(&mut self) {
        self.link.heartbeats_sent += 1;
        self.push(citizen::heartbeat());
    }

    fn from_autopilot(&self, header: &MavHeader) -> bool {
        self.bridge
            .autopilot()
            .is_some_and(|(s, c)| header.system_id == u32::from(s) && header.component_id == c)
    }

    /// One message from the link, arrived at `recv_us` (UNIX µs), `wall_s` after the start.
    pub fn on_message(&mut self, wall_s: f64, recv_us: u64, header: &MavHeader, msg: &MavMessage) {
        self.on_message_observed(wall_s, recv_us, header, msg, &mut NoObserver);
    }

    /// [`Self::on_message`], passing the core's events to `outer` too.
    pub fn on_message_observed(
        &mut self,
        wall_s: f64,
        recv_us: u64,
        header: &MavHeader,
        msg: &MavMessage,
        outer: &mut dyn Observer,
    ) {
        self.link.received += 1;
        let mut ev = Events {
            gps: Vec::new(),
            sent: false,
            outer,
        };
        let known_before = self.bridge.autopilot().is_some();
        if self.link_state == LinkState::Silent && self.from_autopilot(header) {
            // The clock of a silent autopilot may have jumped: the core's
            // boot clock handles a reboot; the link just says so.
            tracing::info!("autopilot talking again: resuming");
        }
        self.bridge
            .handle(recv_us, header, msg, &mut self.out, &mut ev);
        if !self.from_autopilot(header) {
            return;
        }
        if !known_before {
            if let Some((s, c)) = self.bridge.autopilot() {
                tracing::info!(
                    system_id = s,
                    component_id = c,
                    "autopilot found: requesting streams"
                );
                self.streams = Some(StreamRequests::new(&self.cfg));
            }
        }
        if matches!(self.link_state, LinkState::Silent | LinkState::Waiting) {
            self.rates.restart(wall_s);
        }
        self.link_state = LinkState::Up;
        self.last_heard_s = wall_s;
        self.rates.count(msg.message_id());
        if let MavMessage::HEARTBEAT(hb) = msg {
            self.vehicle
                .get_or_insert(Vehicle::from_mav_type(hb.mavtype));
        }
        if let Some(p) = self.params.as_mut() {
            p.on_message(msg);
        }
        if let MavMessage::COMMAND_ACK(a) = msg {
            let ours =
                a.target_component == 0 || a.target_component == self.cfg.output.component_id;
            if ours {
                match a.command {
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                        if let Some(s) = self.streams.as_mut() {
                            s.on_ack(a.result);
                        }
                    }
                    MavCmd::MAV_CMD_SET_EKF_SOURCE_SET => self.source.on_ack(wall_s, a.result),
                    _ => {}
                }
            }
        }
        if self.cfg.output.switch_source_set {
            for state in &ev.gps {
                if *state == GpsState::Healthy
                    && self.source.target() == Some(self.cfg.output.source_set_outage)
                {
                    self.source.request(self.cfg.output.source_set_gps);
                }
            }
            // The first heading of an outage is already queued, so EKF3 has
            // our yaw to reset to when it switches.
            if ev.sent && self.bridge.gps_state() != GpsState::Healthy {
                self.source.request(self.cfg.output.source_set_outage);
            }
        }
        self.poll_commands(wall_s);
    }

    fn poll_commands(&mut self, wall_s: f64) {
        let Some(target) = self.bridge.autopilot() else {
            return;
        };
        if self.link_state != LinkState::Up {
            return;
        }
        let mut cmds = Vec::new();
        if let Some(s) = self.streams.as_mut() {
            s.poll(wall_s, target, &mut cmds);
        }
        self.source.poll(wall_s, target, &mut cmds);
        let told = self.source_sets_told;
        for &(_, set, acknowledged) in self.source.history.get(told..).unwrap_or(&[]) {
            self.bridge.on_source_set(set, acknowledged);
        }
        self.source_sets_told = self.source.history.len();
        self.link.commands_sent += cmds.len() as u64;
        for c in cmds {
            self.push(c);
        }
        self.poll_check(wall_s, target);
    }

    /// The setup check at connect: the same parameters and findings as
    /// `magbridge check`, read alongside everything else, logged once and
    /// the findings told to the ground station.
    fn poll_check(&mut self, wall_s: f64, target: (u8, u8)) {
        if self.checked {
            return;
        }
        let (Some(firmware), Some(vehicle)) = (self.bridge.firmware(), self.vehicle) else {
            return;
        };
        let cfg = &self.cfg;
        let reader = self.params.get_or_insert_with(|| {
            ParamReader::new(firmware, setup::wanted(firmware, vehicle, cfg))
        });
        let mut requests = Vec::new();
        reader.poll(wall_s, target, &mut requests);
        let done = reader.result().map(|p| (p, reader.answers));
        for r in requests {
            self.push(r);
        }
        let Some((params, answers)) = done else {
            return;
        };
        self.checked = true;
        self.params = None;
        if answers == 0 && !params.is_empty() {
            tracing::warn!(
                "setup check: the autopilot answered none of {} parameter requests",
                params.len()
            );
            return;
        }
        let lines = setup::findings(&params, firmware, vehicle, &self.cfg);
        let findings = lines.iter().filter(|l| l.is_finding()).count();
        for l in &lines {
            if l.is_finding() {
                tracing::warn!("setup check: {l}");
                if let setup::Verdict::Set { to, .. } = &l.verdict {
                    self.bridge.tell(Notice::new(
                        Severity::Warning,
                        format!("set {} = {to}", l.name),
                    ));
                }
            } else {
                tracing::info!("setup check: {l}");
            }
        }
        tracing::info!(
            "setup check: {} {}: {findings} to change (`magbridge check` prints the same)",
            firmware.name(),
            vehicle.name()
        );
    }

    /// The periodic duties: link timeout, command retries, rate watch.
    pub fn on_tick(&mut self, wall_s: f64) {
        if self.link_state == LinkState::Up && wall_s - self.last_heard_s > self.cfg.link.timeout_s
        {
            self.link_state = LinkState::Silent;
            self.link.silences += 1;
            tracing::warn!(
                "autopilot silent for {:.1} s: keeping the model, sending nothing",
                wall_s - self.last_heard_s
            );
        }
        self.poll_commands(wall_s);
        if self.link_state == LinkState::Up {
            if let Some(s) = self.streams.as_ref() {
                for (id, hz, want) in self.rates.check(wall_s, s) {
                    tracing::warn!(
                        msg_id = id,
                        "message {id} arrives at {hz:.1} Hz, {want:.1} Hz asked"
                    );
                }
            }
        }
    }

    /// A packet the signature check dropped: counted, and reported at most
    /// once a minute (a spoofer must not flood the log).
    pub fn on_rejected(&mut self, wall_s: f64, verdict: Verdict) {
        match verdict {
            Verdict::Accept => return,
            Verdict::Unsigned => self.link.unsigned_dropped += 1,
            Verdict::BadSignature => self.link.bad_signature_dropped += 1,
        }
        if self
            .rejected_reported_s
            .is_none_or(|t| wall_s - t >= FAULT_REPORT_EVERY_S)
        {
            self.rejected_reported_s = Some(wall_s);
            tracing::warn!(
                "dropping packets that fail the signature check: {} unsigned, {} badly signed so far",
                self.link.unsigned_dropped,
                self.link.bad_signature_dropped
            );
        }
    }

    pub fn on_link_down(&mut self, why: &str) {
        tracing::warn!("link failed: {why}: reconnecting");
        self.link_state = LinkState::Down;
    }

    pub fn on_link_up(&mut self) {
        self.link.reconnects += 1;
        tracing::info!("link reopened");
        self.link_state = LinkState::Waiting;
    }

    /// The status line's fields.
    pub fn status(&self) -> Status {
        let c = self.bridge.counters();
        Status {
            link: self.link_state.as_str(),
            autopilot: self.bridge.autopilot(),
            gps: self.bridge.gps_state().as_str(),
            training_samples: c.training_samples,
            innovation_rms_deg: self.bridge.innovation_rms_deg(),
            mag_delay_ms: self.bridge.mag_delay_ms(),
            mag_repeated: c.mag_repeated,
            ready: self.bridge.readiness().is_ok(),
            not_ready: self.bridge.readiness().err().map(|r| r.to_string()),
            sent: c.sent,
            received: self.link.received,
            malformed: self.link.malformed,
            unsigned_dropped: self.link.unsigned_dropped,
            bad_signature_dropped: self.link.bad_signature_dropped,
            saves: 0,
            failed_saves: 0,
            state_fault: None,
            source_set: self.source.confirmed,
            autopilot_following: self.bridge.autopilot_following(),
            rates_hz: self.rates.measured_hz,
        }
    }

    pub fn summary(&self) -> RunSummary {
        let c = self.bridge.counters();
        RunSummary {
            training_samples: c.training_samples,
            counters: c,
            link: self.link.clone(),
            source_sets: self.source.history.clone(),
            ready: self.bridge.readiness().is_ok(),
            innovation_rms_deg: self.bridge.innovation_rms_deg(),
            restored: false,
            saves: 0,
            failed_saves: 0,
            save_fault_reports: 0,
        }
    }
}

/// The bridge to start with: the saved one when `store` has a usable state,
/// else a fresh one. A state that is corrupt, of another version or does not
/// fit the configuration is renamed aside (kept) with one log line.
pub fn load_bridge(cfg: &Config, store: Option<&StateStore>) -> (Bridge, bool) {
    let Some(store) = store else {
        return (Bridge::new(cfg), false);
    };
    let path = store.path();
    let why = match store.load() {
        Ok(None) => {
            tracing::info!("{}: no saved state: starting fresh", path.display());
            return (Bridge::new(cfg), false);
        }
        Ok(Some(st)) => match Bridge::restore(cfg, st) {
            Ok(b) => {
                tracing::info!(
                    "{}: state restored ({} model, {})",
                    path.display(),
                    b.model_name(),
                    match b.readiness() {
                        Ok(()) => "ready".to_string(),
                        Err(why) => format!("not ready: {why}"),
                    }
                );
                return (b, true);
            }
            Err(e) => e,
        },
        Err(e @ StateError::Io { .. }) => {
            // Unreadable (permissions): not ours to move; the next save tells.
            tracing::warn!("{e}: starting fresh");
            return (Bridge::new(cfg), false);
        }
        Err(e) => e,
    };
    match store.set_aside(&why) {
        Ok(to) => tracing::warn!(
            "{}: {why}: set aside as {}, starting fresh",
            path.display(),
            to.display()
        ),
        Err(e) => tracing::warn!(
            "{}: {why}: starting fresh (cannot set it aside: {e})",
            path.display()
        ),
    }
    (Bridge::new(cfg), false)
}

/// Lets a persistent fault be reported at most once every
/// [`FAULT_REPORT_EVERY_S`] (tokio's clock, so paused-time tests see it).
#[derive(Debug, Default)]
struct Throttle {
    last: Option<Instant>,
}

impl Throttle {
    fn ready(&mut self) -> bool {
        let due = self
            .last
            .is_none_or(|t| t.elapsed() >= Duration::from_secs_f64(FAULT_REPORT_EVERY_S));
        if due {
            self.last = Some(Instant::now());
        }
        due
    }
}

/// Saves in the background so a slow disk (an SD card's fsync) never delays
/// a heading; one save at a time. A save that fails (a full, read-only or
/// deleted state dir) is retried at the next period; the fault is reported
/// at most once a minute and shown in the status until a save succeeds.
struct Saver {
    store: StateStore,
    pending: Option<JoinHandle<Result<(), StateError>>>,
    saves: u64,
    failed: u64,
    /// The last failure, while saves fail.
    fault: Option<String>,
    /// Failed saves since the fault was last reported.
    unreported: u64,
    throttle: Throttle,
    fault_reports: u64,
}

impl Saver {
    fn new(store: StateStore) -> Self {
        Saver {
            store,
            pending: None,
            saves: 0,
            failed: 0,
            fault: None,
            unreported: 0,
            throttle: Throttle::default(),
            fault_reports: 0,
        }
    }

    /// Counts a background save that has finished, without waiting.
    async fn reap(&mut self) {
        if self.pending.as_ref().is_some_and(|h| h.is_finished()) {
            self.finish_pending().await;
        }
    }

    async fn finish_pending(&mut self) {
        if let Some(h) = self.pending.take() {
            self.count(h.await.unwrap_or_else(|e| {
                Err(StateError::Io {
                    path: self.store.path(),
                    source: std::io::Error::other(e),
                })
            }));
        }
    }

    fn count(&mut self, r: Result<(), StateError>) {
        match r {
            Ok(()) => {
                self.saves += 1;
                if let Some(f) = self.fault.take() {
                    tracing::info!(
                        "{}: state saved again (the last of {} failed saves: {f})",
                        self.store.path().display(),
                        self.failed
                    );
                    self.unreported = 0;
                }
            }
            Err(e) => {
                self.failed += 1;
                self.unreported += 1;
                if self.throttle.ready() {
                    self.fault_reports += 1;
                    tracing::warn!(
                        "cannot save the state: {e} ({} failed saves since the last report; heading output goes on, saving is retried every state.save_every_s, this is reported at most once a minute)",
                        self.unreported
                    );
                    self.unreported = 0;
                }
                self.fault = Some(e.to_string());
            }
        }
    }

    async fn periodic(&mut self, st: crate::core::state::BridgeState) {
        if self.pending.as_ref().is_some_and(|h| !h.is_finished()) {
            tracing::debug!("previous save still running: skipping this one");
            return;
        }
        self.finish_pending().await;
        let store = self.store.clone();
        self.pending = Some(tokio::task::spawn_blocking(move || store.save(&st)));
    }

    async fn last(&mut self, st: crate::core::state::BridgeState) {
        self.finish_pending().await;
        let r = self.store.save(&st);
        if r.is_ok() {
            tracing::info!("{}: state saved", self.store.path().display());
        }
        self.count(r);
    }
}

/// One status line, also written as JSON to `state.status_file`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Status {
    pub link: &'static str,
    pub autopilot: Option<(u8, u8)>,
    pub gps: &'static str,
    pub training_samples: u64,
    pub innovation_rms_deg: Option<f64>,
    /// The magnetometer delay in use (configured, or estimated; 0 while unknown), ms.
    pub mag_delay_ms: f64,
    /// RAW_IMU field vectors that repeated the previous one (not samples).
    pub mag_repeated: u64,
    pub ready: bool,
    pub not_ready: Option<String>,
    pub sent: u64,
    pub received: u64,
    pub malformed: u64,
    /// Packets dropped by the signature check (see [`LinkCounters`]).
    pub unsigned_dropped: u64,
    pub bad_signature_dropped: u64,
    /// States saved and saves that failed since the start.
    pub saves: u64,
    pub failed_saves: u64,
    /// Why saving fails, while it does (`None` once a save succeeds again).
    pub state_fault: Option<String>,
    pub source_set: Option<u8>,
    /// Whether the autopilot's yaw follows our heading after the switch to
    /// the outage set (`None`: not judged, e.g. GPS healthy).
    pub autopilot_following: Option<bool>,
    /// Measured RAW_IMU, ATTITUDE, GPS_RAW_INT, SYS_STATUS rates, Hz.
    pub rates_hz: [Option<f64>; 4],
}

/// Aborts the task it owns when dropped, so no task outlives `run`.
struct TaskGuard<T>(JoinHandle<T>);

impl<T> Drop for TaskGuard<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

pub(crate) type Conn = AsyncConnection<MavMessage>;

pub(crate) async fn connect(url: &str) -> std::io::Result<Conn> {
    let mut c = mavlink::connect_async::<MavMessage>(url).await?;
    // ArduPilot ports may speak v1; we send v2.
    c.set_allow_recv_any_version(true);
    c.set_protocol_version(mavlink::MavlinkVersion::V2);
    Ok(c)
}

const BACKOFF_MIN: Duration = Duration::from_millis(250);
const BACKOFF_MAX: Duration = Duration::from_secs(5);

/// Receives until the transport fails; returns why.
async fn read_loop(
    conn: Arc<Conn>,
    clock: Clock,
    tx: mpsc::Sender<Inbound>,
    signing: Option<Arc<LinkSigning>>,
) -> String {
    if let Some(s) = signing {
        return read_loop_signed(conn, clock, tx, &s).await;
    }
    loop {
        // `try_recv` (not `recv`) so decode errors come back to be counted.
        let item = match conn.try_recv().await {
            Ok((header, msg)) => Inbound::Message {
                recv_us: clock.now_us(),
                header,
                msg,
            },
            Err(MessageReadError::Parse(_)) => Inbound::Malformed,
            Err(MessageReadError::Io(e)) => match e.kind() {
                std::io::ErrorKind::Interrupted
                | std::io::ErrorKind::WouldBlock
                | std::io::ErrorKind::TimedOut => continue,
                _ => return e.to_string(),
            },
        };
        if tx.send(item).await.is_err() {
            return "core stopped".into();
        }
    }
}

/// [`read_loop`] with the signature check: raw packets, checked before they
/// are decoded. (The crate frames raw packets of known ids only, so what the
/// other loop counts as malformed is skipped here without a count.)
async fn read_loop_signed(
    conn: Arc<Conn>,
    clock: Clock,
    tx: mpsc::Sender<Inbound>,
    signing: &LinkSigning,
) -> String {
    loop {
        let raw = match conn.recv_raw().await {
            Ok(raw) => raw,
            Err(MessageReadError::Parse(_)) => continue,
            Err(MessageReadError::Io(e)) => match e.kind() {
                std::io::ErrorKind::Interrupted
                | std::io::ErrorKind::WouldBlock
                | std::io::ErrorKind::TimedOut => continue,
                _ => return e.to_string(),
            },
        };
        let item = match signing.check(&raw) {
            Verdict::Accept => {
                let version = match raw {
                    MAVLinkMessageRaw::V1(_) => mavlink::MavlinkVersion::V1,
                    MAVLinkMessageRaw::V2(_) => mavlink::MavlinkVersion::V2,
                };
                match MavMessage::parse(version, raw.message_id(), raw.payload()) {
                    Ok(msg) => Inbound::Message {
                        recv_us: clock.now_us(),
                        header: MavHeader {
                            system_id: raw.system_id(),
                            component_id: raw.component_id(),
                            sequence: raw.sequence(),
                        },
                        msg,
                    },
                    Err(_) => Inbound::Malformed,
                }
            }
            v => Inbound::Rejected(v),
        };
        if tx.send(item).await.is_err() {
            return "core stopped".into();
        }
    }
}

/// Sends until the transport fails; returns why.
async fn write_loop(
    conn: &Conn,
    rx: &mut mpsc::Receiver<Outgoing>,
    signing: Option<&LinkSigning>,
) -> String {
    while let Some(o) = rx.recv().await {
        let sent = match signing {
            Some(s) => {
                conn.send_raw(&MAVLinkMessageRaw::V2(s.sign(o.header, &o.msg)))
                    .await
            }
            None => conn.send(&o.header, &o.msg).await,
        };
        match sent {
            Ok(_) => {}
            Err(MessageWriteError::Io(e)) => return e.to_string(),
            Err(e) => tracing::warn!("cannot encode {}: {e}", o.msg.message_name()),
        }
    }
    "core stopped".into()
}

/// Owns the connection: serves it until it fails, then reconnects with
/// backoff, forever (it never exits on its own; `run` aborts it).
async fn drive_link(
    url: String,
    first: Conn,
    clock: Clock,
    tx: mpsc::Sender<Inbound>,
    mut rx: mpsc::Receiver<Outgoing>,
    signing: Option<Arc<LinkSigning>>,
) {
    let mut conn = Some(first);
    let mut backoff = BACKOFF_MIN;
    loop {
        let c = match conn.take() {
            Some(c) => c,
            None => {
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(BACKOFF_MAX);
                match connect(&url).await {
                    Ok(c) => {
                        if tx.send(Inbound::Up).await.is_err() {
                            return;
                        }
                        c
                    }
                    Err(e) => {
                        tracing::debug!("{url}: reconnect failed: {e}");
                        continue;
                    }
                }
            }
        };
        let c = Arc::new(c);
        let opened = Instant::now();
        let mut reader = TaskGuard(tokio::spawn(read_loop(
            c.clone(),
            clock,
            tx.clone(),
            signing.clone(),
        )));
        let why = tokio::select! {
            r = &mut reader.0 => r.unwrap_or_else(|e| e.to_string()),
            w = write_loop(&c, &mut rx, signing.as_deref()) => w,
        };
        drop(reader);
        if tx.is_closed() {
            return;
        }
        if opened.elapsed() > BACKOFF_MAX * 2 {
            backoff = BACKOFF_MIN;
        }
        if tx.send(Inbound::Down(why)).await.is_err() {
            return;
        }
    }
}

/// A fault that persists (packets failing the signature check, a state dir
/// that cannot be written) is reported at most this often, seconds.
pub const FAULT_REPORT_EVERY_S: f64 = 60.0;

/// How often the link timeout, command retries and rates are looked at.
const TICK: Duration = Duration::from_millis(100);
/// The status line's period.
pub const STATUS_EVERY: Duration = Duration::from_secs(10);

/// Runs the live bridge on the link `url` until `shutdown` completes.
///
/// # Errors
/// The URL does not parse, the link cannot be opened at the start (a
/// serial device that does not exist, a port in use), or the signing key
/// file cannot be read. Later failures of the
/// link are reconnected, never returned.
pub async fn run(
    cfg: Config,
    url: &str,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, LiveError> {
    let store = cfg
        .state
        .dir
        .as_deref()
        .map(|d| StateStore::new(d, Arc::new(store::SyncWriter)));
    run_with_store(cfg, url, store, shutdown).await
}

/// [`run`] with the state kept by `store` (which `run` makes from
/// `state.dir`): a test passes one whose writer fails like a full disk.
///
/// # Errors
/// As [`run`].
pub async fn run_with_store(
    cfg: Config,
    url: &str,
    store: Option<StateStore>,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, LiveError> {
    ConnectionAddress::parse_address(url).map_err(|reason| LiveError::Address {
        url: url.to_owned(),
        reason,
    })?;
    let signing = LinkSigning::from_settings(&cfg.link.signing)?.map(Arc::new);
    if signing.is_some() {
        tracing::info!(
            "MAVLink 2 signing on (link id {}); unsigned packets {}",
            cfg.link.signing.link_id,
            if cfg.link.signing.require {
                "dropped"
            } else {
                "accepted"
            }
        );
    }
    let first = connect(url).await.map_err(|reason| LiveError::Connect {
        url: url.to_owned(),
        reason,
    })?;
    tracing::info!("{url}: link open");
    let clock = Clock::start();
    let (in_tx, mut in_rx) = mpsc::channel::<Inbound>(1024);
    let (out_tx, out_rx) = mpsc::channel::<Outgoing>(256);
    let _link = TaskGuard(tokio::spawn(drive_link(
        url.to_owned(),
        first,
        clock,
        in_tx,
        out_rx,
        signing,
    )));

    let mut saver = match store {
        Some(store) => {
            // A state dir that cannot be made now is a fault like any later
            // one: heading goes on, and every save tries again.
            if let Err(e) = store.create_dir() {
                tracing::warn!(
                    "cannot create the state dir: {e}: heading output goes on, saving is retried"
                );
            }
            let stale = store.remove_stale_temps();
            if stale > 0 {
                tracing::info!("removed {stale} temporary files of interrupted saves");
            }
            Some(Saver::new(store))
        }
        None => {
            tracing::info!("state.dir not set: what is learned is not kept across runs");
            None
        }
    };
    let (bridge, restored) = load_bridge(&cfg, saver.as_ref().map(|s| &s.store));
    let mut core = LiveCore::with_bridge(&cfg, bridge);
    let save_every = Duration::from_secs_f64(cfg.state.save_every_s);
    let mut save = tokio::time::interval_at(Instant::now() + save_every, save_every);
    save.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut status = tokio::time::interval_at(Instant::now() + STATUS_EVERY, STATUS_EVERY);
    status.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut status_throttle = Throttle::default();
    tokio::pin!(shutdown);

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            item = in_rx.recv() => match item {
                Some(Inbound::Message { recv_us, header, msg }) => {
                    core.on_message(clock.wall_s(), recv_us, &header, &msg);
                }
                Some(Inbound::Malformed) => core.link.malformed += 1,
                Some(Inbound::Rejected(v)) => core.on_rejected(clock.wall_s(), v),
                Some(Inbound::Down(why)) => core.on_link_down(&why),
                Some(Inbound::Up) => core.on_link_up(),
                None => return Err(LiveError::LinkTask),
            },
            _ = heartbeat.tick() => core.heartbeat(),
            _ = tick.tick() => {
                core.on_tick(clock.wall_s());
                if let Some(s) = saver.as_mut() {
                    s.reap().await;
                }
            }
            _ = status.tick() => report_status(&core, &cfg, saver.as_ref(), &mut status_throttle),
            _ = save.tick(), if saver.is_some() => {
                if let Some(s) = saver.as_mut() {
                    s.periodic(core.bridge.snapshot()).await;
                }
            }
        }
        for o in core.out.drain(..) {
            match out_tx.try_send(o) {
                Ok(()) => {}
                // A stale heading is worth nothing: drop rather than queue.
                Err(mpsc::error::TrySendError::Full(_)) => core.link.dropped_out += 1,
                Err(mpsc::error::TrySendError::Closed(_)) => return Err(LiveError::LinkTask),
            }
        }
    }
    tracing::info!("shutting down");
    let mut summary = core.summary();
    summary.restored = restored;
    if let Some(s) = saver.as_mut() {
        s.last(core.bridge.snapshot()).await;
        summary.saves = s.saves;
        summary.failed_saves = s.failed;
        summary.save_fault_reports = s.fault_reports;
    }
    report_status(&core, &cfg, saver.as_ref(), &mut status_throttle);
    Ok(summary)
}

fn report_status(core: &LiveCore, cfg: &Config, saver: Option<&Saver>, throttle: &mut Throttle) {
    let mut s = core.status();
    if let Some(sv) = saver {
        s.saves = sv.saves;
        s.failed_saves = sv.failed;
        s.state_fault = sv.fault.clone();
    }
    tracing::info!(
        "status: link {}, GPS {}, trained {} samples, innovation RMS {}, magnetometer delay {:.0} ms, {}, {} headings sent, {} received ({} malformed, {} unsigned and {} badly signed dropped)",
        s.link,
        s.gps,
        s.training_samples,
        s.innovation_rms_deg
            .map_or("-".to_string(), |v| format!("{v:.2}°")),
        s.mag_delay_ms,
        match &s.not_ready {
            None => "ready".to_string(),
            Some(why) => format!("not ready ({why})"),
        },
        s.sent,
        s.received,
        s.malformed,
        s.unsigned_dropped,
        s.bad_signature_dropped
    );
    if let Some(p) = &cfg.state.status_file {
        // A few hundred bytes every 10 s, one fsync: blocking the runtime
        // for it is cheaper than a thread.
        let r = serde_json::to_string(&s)
            .map_err(std::io::Error::other)
            .and_then(|j| store::write_atomic(p, (j + "\n").as_bytes(), &store::SyncWriter));
        if let Err(e) = r {
            if throttle.ready() {
                tracing::warn!(
                    "{}: cannot write the status file: {e} (reported at most once a minute)",
                    p.display()
                );
            }
        }
    }
}

/// Completes on SIGINT or SIGTERM.
pub async fn signals() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    r = tokio::signal::ctrl_c() => if r.is_err() { std::future::pending::<()>().await },
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                if tokio::signal::ctrl_c().await.is_err() {
                    std::future::pending::<()>().await;
                }
            }
        }
    }
    #[cfg(not(unix))]
    {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}
