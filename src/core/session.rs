//! The sans-I/O live core: [`LiveCore`] between the link and the bridge,
//! the citizen duties around it, and the [`Status`] it reports.

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage};
use mavlink::{MavHeader, Message};

use crate::config::overrides::{Applies, Overrides};
use crate::config::{CompassSource, Config};
use crate::core::bridge::{Bridge, Event, NoObserver, Observer, Outgoing};
use crate::core::check::{self as setup, ParamReader, Vehicle};
use crate::core::citizen::{self, RateMonitor, SourceSwitch, StreamRequests};
use crate::core::notices::{Notice, Severity};
use crate::core::output::Firmware;
use crate::core::param_server::{Accepted, ParamServer};
use crate::estimator::gps::GpsState;
use crate::estimator::samples::CompassId;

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

/// A fault that persists (packets failing the signature check, a state dir
/// that cannot be written) is reported at most this often, seconds.
pub const FAULT_REPORT_EVERY_S: f64 = 60.0;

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

/// What happens to a packet that arrived (the link's signature check).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Signed with our key, or unsigned while signing is not required.
    Accept,
    /// Unsigned (MAVLink 1, or 2 without a signature) while signing is required.
    Unsigned,
    /// Signed, but not with our key, or with a timestamp already seen (a replay).
    BadSignature,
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
    /// Our settings as MAVLink parameters.
    settings: ParamServer,
    /// A recorded log, not a live autopilot: nothing answers, so nothing is
    /// asked (streams, parameters) and nothing in the log is answered (a
    /// ground station's parameter requests); a source-set command counts
    /// as accepted, as ArduPilot accepts a set it has.
    recorded: bool,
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
            settings: ParamServer::new(cfg.clone(), Overrides::default()),
            recorded: false,
        }
    }

    /// For a recorded log (`replay`): the same duties where they decide
    /// what is sent (the heading, the source sets), none that wait for an
    /// autopilot to answer.
    pub fn replaying(cfg: &Config) -> Self {
        let mut core = Self::new(cfg);
        core.recorded = true;
        core.checked = true;
        core
    }

    /// With the overrides `cfg` was started with (already laid over it),
    /// so a parameter set later keeps them.
    pub fn with_overrides(mut self, overrides: Overrides) -> Self {
        self.settings = ParamServer::new(self.cfg.clone(), overrides);
        self
    }

    /// The overrides' file text after a parameter was set, once.
    pub fn take_unsaved_settings(&mut self) -> Option<String> {
        self.settings.take_unsaved()
    }

    fn on_setting(&mut self, a: Accepted) {
        let name = a.setting.name;
        match a.setting.applies {
            Applies::Live => match a.setting.with(&self.cfg, a.value) {
                Ok(cfg) => {
                    self.cfg = cfg;
                    self.bridge.reconfigure(&self.cfg);
                    tracing::info!("{name} = {} ({}): applied", a.value, a.setting.key);
                }
                Err(e) => tracing::warn!("{name} = {}: kept for the next start: {e}", a.value),
            },
            Applies::AtStart => {
                tracing::info!(
                    "{name} = {} ({}): kept, it takes effect at the next start",
                    a.value,
                    a.setting.key
                );
                self.push(
                    Notice::new(Severity::Info, format!("{name} applies at the next start"))
                        .unprefixed_statustext(),
                );
            }
        }
        if self.cfg.state.dir.is_none() {
            self.push(
                Notice::new(Severity::Warning, format!("{name} not kept: no state dir"))
                    .unprefixed_statustext(),
            );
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
        let mut answers = Vec::new();
        let ours = (self.our_system_id(), self.cfg.output.component_id);
        let firmware = self.bridge.firmware().unwrap_or(Firmware::ArduPilot);
        let accepted = if self.recorded {
            None
        } else {
            self.settings.on_message(msg, ours, firmware, &mut answers)
        };
        for m in answers {
            self.push(m);
        }
        if let Some(a) = accepted {
            self.on_setting(a);
        }
        if !self.from_autopilot(header) {
            return;
        }
        if !known_before && !self.recorded {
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
        if self.recorded && !cmds.is_empty() {
            self.source.on_ack(
                wall_s,
                mavlink::dialects::ardupilotmega::MavResult::MAV_RESULT_ACCEPTED,
            );
        }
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
            let mut names = setup::wanted(firmware, vehicle, cfg);
            // The compass calibration already in RAW_IMU's field, kept with
            // the state for `magbridge params`.
            if firmware == Firmware::ArduPilot {
                names.extend(crate::core::compass_cal::wanted(configured_compass(cfg)));
            }
            ParamReader::new(firmware, names)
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

/// The ArduPilot compass whose calibration is read at connect: the
/// configured one, compass 1 (RAW_IMU) unless another is chosen.
fn configured_compass(cfg: &Config) -> CompassId {
    match cfg.input.compass {
        CompassSource::ScaledImu2 => CompassId::ScaledImu2,
        CompassSource::ScaledImu3 => CompassId::ScaledImu3,
        _ => CompassId::RawImu,
    }
}
