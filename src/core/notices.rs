//! Telling the ground station, sans-I/O: STATUSTEXT when something a pilot
//! should know happens (at most one every [`MIN_GAP_S`], queued, duplicates
//! dropped), and NAMED_VALUE_FLOAT values once a second. ArduPilot logs both
//! (MSG "SRC=sys/comp:...", NVAL) and forwards them to its other links.
//!
//! [`Narrator::observe`] is given the bridge's state after every message and
//! turns its changes into notices; time is the core's (message time).

use std::collections::VecDeque;

use mavlink::dialects::ardupilotmega::{
    MavMessage, MavSeverity, NAMED_VALUE_FLOAT_DATA, STATUSTEXT_DATA,
};

use crate::estimator::gps::GpsState;
use crate::estimator::readiness::NotReady;

/// Seconds between two STATUSTEXTs: a pilot reads them on a small screen.
pub const MIN_GAP_S: f64 = 3.0;
/// Notices waiting beyond this are dropped, the least severe and oldest first.
pub const MAX_QUEUED: usize = 8;
/// A notice identical to the last one sent is dropped for this long.
pub const REPEAT_AFTER_S: f64 = 60.0;
/// NAMED_VALUE_FLOAT period, seconds.
pub const VALUES_EVERY_S: f64 = 1.0;
/// STATUSTEXT's text field; longer texts are cut at a character boundary.
pub const TEXT_LEN: usize = 50;

const PREFIX: &str = "magbridge: ";

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Severity {
    Info,
    Notice,
    Warning,
}

impl Severity {
    fn mav(self) -> MavSeverity {
        match self {
            Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
            Severity::Notice => MavSeverity::MAV_SEVERITY_NOTICE,
            Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Notice {
    pub severity: Severity,
    /// Without the "magbridge: " prefix.
    pub text: String,
}

impl Notice {
    pub fn new(severity: Severity, text: impl Into<String>) -> Self {
        Notice {
            severity,
            text: text.into(),
        }
    }

    /// The text as sent: prefixed, at most [`TEXT_LEN`] bytes.
    pub fn wire_text(&self) -> String {
        cut_to_field(format!("{PREFIX}{}", self.text))
    }

    pub fn statustext(&self) -> MavMessage {
        self.statustext_of(self.wire_text())
    }

    /// The STATUSTEXT without our prefix: for an answer whose text names
    /// us already (a parameter's `MB_` name), so the reason fits.
    pub fn unprefixed_statustext(&self) -> MavMessage {
        self.statustext_of(cut_to_field(self.text.clone()))
    }

    fn statustext_of(&self, text: String) -> MavMessage {
        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity: self.severity.mav(),
            text: text.as_str().into(),
            id: 0,
            chunk_seq: 0,
        })
    }
}

fn cut_to_field(mut s: String) -> String {
    if s.len() > TEXT_LEN {
        let mut cut = TEXT_LEN;
        while !s.is_char_boundary(cut) {
            cut -= 1;
        }
        s.truncate(cut);
    }
    s
}

/// The rate-limited queue.
#[derive(Debug, Clone, Default)]
pub struct NoticeQueue {
    queue: VecDeque<Notice>,
    last_sent: Option<(f64, Notice)>,
    /// Notices dropped as duplicates or for a full queue.
    pub dropped: u64,
}

impl NoticeQueue {
    /// Queues `n` unless the same text is waiting already, or was the last
    /// sent less than [`REPEAT_AFTER_S`] before `now_s`.
    pub fn push(&mut self, now_s: f64, n: Notice) {
        let waiting = self.queue.iter().any(|q| q.text == n.text);
        let repeated = self
            .last_sent
            .as_ref()
            .is_some_and(|(t, last)| last.text == n.text && now_s - t < REPEAT_AFTER_S);
        if waiting || repeated {
            self.dropped += 1;
            return;
        }
        if self.queue.len() >= MAX_QUEUED {
            // The least severe, oldest first: a warning outlives an info.
            let least = self.queue.iter().map(|q| q.severity).min();
            match least.and_then(|l| self.queue.iter().position(|q| q.severity == l)) {
                Some(k) if least.is_some_and(|l| l <= n.severity) => {
                    self.queue.remove(k);
                }
                _ => {
                    self.dropped += 1;
                    return;
                }
            }
            self.dropped += 1;
        }
        self.queue.push_back(n);
    }

    /// The next notice to send at `now_s`, if one is waiting and the gap allows.
    pub fn pop_due(&mut self, now_s: f64) -> Option<Notice> {
        if self
            .last_sent
            .as_ref()
            .is_some_and(|(t, _)| now_s - t < MIN_GAP_S)
        {
            return None;
        }
        let n = self.queue.pop_front()?;
        self.last_sent = Some((now_s, n.clone()));
        Some(n)
    }

    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}

/// The bridge's state as the narrator sees it after each message.
#[derive(Debug, Clone, PartialEq)]
pub struct Facts {
    pub ready: Result<(), NotReady>,
    pub gps: GpsState,
    /// A heading went out with this message while GPS is not healthy.
    pub heading_sent_in_outage: bool,
    /// σ of the last heading sent, degrees.
    pub sigma_deg: Option<f64>,
    pub innovation_rms_deg: Option<f64>,
    /// A magnetic anomaly withholds the heading.
    pub anomaly_stop: bool,
    /// Whether ATTITUDE follows what we send (after the switch), if judged.
    pub following: Option<bool>,
    /// The magnetometer's delay behind its time stamp, once estimated, ms.
    pub mag_delay_ms: Option<f64>,
}

/// `MB_STATE` values.
pub const STATE_LEARNING: f32 = 0.0;
pub const STATE_READY: f32 = 1.0;
pub const STATE_SENDING_IN_OUTAGE: f32 = 2.0;

/// Turns changes of [`Facts`] into notices and sends the values at 1 Hz.
#[derive(Debug, Clone)]
pub struct Narrator {
    queue: NoticeQueue,
    prev: Option<Facts>,
    /// The outage's first heading was announced.
    heading_announced: bool,
    /// When a heading was last sent in an outage (for `MB_STATE`).
    last_outage_heading_s: Option<f64>,
    next_values_s: f64,
}

impl Default for Narrator {
    fn default() -> Self {
        Narrator {
            queue: NoticeQueue::default(),
            prev: None,
            heading_announced: false,
            last_outage_heading_s: None,
            next_values_s: f64::NEG_INFINITY,
        }
    }
}

/// A reason not to be ready, short enough for a STATUSTEXT.
pub fn short_reason(r: &NotReady) -> String {
    match r {
        NotReady::Samples { have, need } => format!("{have}/{need} samples"),
        NotReady::Sectors { have, need } => format!("{have}/{need} sectors"),
        NotReady::Innovation { rms_deg, max_deg } => {
            format!("innov {rms_deg:.1}>{max_deg:.1} deg")
        }
        NotReady::Uncertain { sigma_deg, max_deg } => {
            format!("sigma {sigma_deg:.1}>{max_deg:.1} deg here")
        }
        NotReady::SectorInnovation { rms_deg, max_deg } => {
            format!("innov {rms_deg:.1}>{max_deg:.1} deg here")
        }
        NotReady::Resuming { have, need } => format!("resuming {have}/{need}"),
    }
}

impl Narrator {
    /// Queues a notice from outside the core's own state (source set, check).
    pub fn tell(&mut self, now_s: f64, n: Notice) {
        self.queue.push(now_s, n);
    }

    /// The EKF source set was commanded: acknowledged or given up on.
    pub fn source_set(&mut self, now_s: f64, set: u8, acknowledged: bool) {
        let n = if acknowledged {
            Notice::new(Severity::Notice, format!("EKF source set {set} active"))
        } else {
            Notice::new(
                Severity::Warning,
                format!("EKF source set {set} not acknowledged"),
            )
        };
        self.tell(now_s, n);
    }

    /// Compares `f` with the previous facts and queues what changed.
    pub fn observe(&mut self, now_s: f64, f: &Facts) {
        if f.heading_sent_in_outage {
            self.last_outage_heading_s = Some(now_s);
        }
        let Some(prev) = self.prev.replace(f.clone()) else {
            return;
        };
        use Severity::{Info, Warning};
        if prev.ready.is_err() && f.ready.is_ok() {
            let innov = f
                .innovation_rms_deg
                .map_or(String::new(), |v| format!(", innov {v:.1} deg"));
            self.tell(now_s, Notice::new(Info, format!("ready{innov}")));
        }
        let lost = prev.gps == GpsState::Healthy && f.gps != GpsState::Healthy;
        if lost {
            self.heading_announced = false;
            if let Err(why) = &f.ready {
                self.tell(
                    now_s,
                    Notice::new(
                        Warning,
                        format!("GPS lost, no heading: {}", short_reason(why)),
                    ),
                );
            }
        }
        if f.heading_sent_in_outage && !self.heading_announced {
            self.heading_announced = true;
            let sigma = f
                .sigma_deg
                .map_or(String::new(), |s| format!(", sigma {s:.1} deg"));
            self.tell(
                now_s,
                Notice::new(Severity::Notice, format!("heading active{sigma}")),
            );
        }
        if prev.gps == GpsState::Lost && f.gps == GpsState::Healthy {
            self.tell(now_s, Notice::new(Info, "GPS back, training again"));
        }
        if !prev.anomaly_stop && f.anomaly_stop {
            self.tell(
                now_s,
                Notice::new(Warning, "magnetic anomaly: heading withheld"),
            );
        }
        if prev.anomaly_stop && !f.anomaly_stop {
            self.tell(now_s, Notice::new(Info, "field normal again"));
        }
        if prev.following != f.following {
            match f.following {
                Some(false) => self.tell(
                    now_s,
                    Notice::new(Warning, "autopilot yaw not following ours"),
                ),
                Some(true) => self.tell(now_s, Notice::new(Info, "autopilot yaw follows ours")),
                None => {}
            }
        }
    }

    /// What is due at `now_s` for the autopilot: a STATUSTEXT and, once a
    /// second, the values of `f` (`time_boot_ms` of the autopilot's clock).
    pub fn poll(&mut self, now_s: f64, time_boot_ms: u32, f: &Facts, out: &mut Vec<MavMessage>) {
        if let Some(n) = self.queue.pop_due(now_s) {
            out.push(n.statustext());
        }
        if now_s < self.next_values_s {
            return;
        }
        self.next_values_s = if now_s - self.next_values_s > VALUES_EVERY_S {
            now_s + VALUES_EVERY_S
        } else {
            self.next_values_s + VALUES_EVERY_S
        };
        let nan = |v: Option<f64>| v.map_or(f32::NAN, |v| v as f32);
        let state = match f.ready {
            Err(_) => STATE_LEARNING,
            Ok(())
                if f.gps != GpsState::Healthy
                    && self
                        .last_outage_heading_s
                        .is_some_and(|t| now_s - t <= VALUES_EVERY_S) =>
            {
                STATE_SENDING_IN_OUTAGE
            }
            Ok(()) => STATE_READY,
        };
        let follow = match f.following {
            Some(true) => 1.0,
            Some(false) => 0.0,
            None => -1.0,
        };
        for (name, value) in [
            ("MB_SIGMA", nan(f.sigma_deg)),
            ("MB_INNOV", nan(f.innovation_rms_deg)),
            ("MB_STATE", state),
            ("MB_MDELAY", nan(f.mag_delay_ms)),
            ("MB_FOLLOW", follow),
        ] {
            out.push(named_value(time_boot_ms, name, value));
        }
    }

    /// Notices waiting.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }
}

/// NAMED_VALUE_FLOAT; `name` at most 10 characters (ArduPilot's NVAL keeps 10).
pub fn named_value(time_boot_ms: u32, name: &str, value: f32) -> MavMessage {
    MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
        time_boot_ms,
        value,
        name: name.into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts() -> Facts {
        Facts {
            ready: Err(NotReady::Samples {
                have: 10,
                need: 300,
            }),
            gps: GpsState::Healthy,
            heading_sent_in_outage: false,
            sigma_deg: None,
            innovation_rms_deg: None,
            anomaly_stop: false,
            following: None,
            mag_delay_ms: None,
        }
    }

    fn texts(out: &[MavMessage]) -> Vec<(MavSeverity, String)> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(s) => {
                    Some((s.severity, s.text.to_str().unwrap_or("").to_string()))
                }
                _ => None,
            })
            .collect()
    }

    fn values(out: &[MavMessage]) -> Vec<(String, f32)> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::NAMED_VALUE_FLOAT(v) => {
                    Some((v.name.to_str().unwrap_or("").to_string(), v.value))
                }
                _ => None,
            })
            .collect()
    }

    /// Plays `steps` (time, facts) at 10 Hz between them; returns every message.
    fn play(steps: &[(f64, Facts)], until_s: f64) -> Vec<(f64, MavMessage)> {
        let mut n = Narrator::default();
        let mut all = Vec::new();
        let mut k = 0;
        let mut t = 0.0;
        let mut f = facts();
        while t <= until_s {
            while k < steps.len() && steps[k].0 <= t {
                f = steps[k].1.clone();
                k += 1;
            }
            n.observe(t, &f);
            let mut out = Vec::new();
            n.poll(t, (t * 1000.0) as u32, &f, &mut out);
            all.extend(out.into_iter().map(|m| (t, m)));
            // A heading goes out once per step that says so.
            f.heading_sent_in_outage = false;
            t += 0.1;
        }
        all
    }

    #[test]
    fn given_a_flight_when_state_changes_then_the_pilot_reads_each_change_once() {
        let ready = Facts {
            ready: Ok(()),
            innovation_rms_deg: Some(0.84),
            ..facts()
        };
        let sending = Facts {
            gps: GpsState::Lost,
            heading_sent_in_outage: true,
            sigma_deg: Some(2.26),
            ..ready.clone()
        };
        let back = Facts {
            gps: GpsState::Healthy,
            ..ready.clone()
        };
        let all = play(&[(5.0, ready.clone()), (20.0, sending), (40.0, back)], 60.0);
        let msgs: Vec<MavMessage> = all.iter().map(|(_, m)| m.clone()).collect();
        let t = texts(&msgs);
        assert_eq!(
            t,
            vec![
                (
                    MavSeverity::MAV_SEVERITY_INFO,
                    "magbridge: ready, innov 0.8 deg".to_string()
                ),
                (
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    "magbridge: heading active, sigma 2.3 deg".to_string()
                ),
                (
                    MavSeverity::MAV_SEVERITY_INFO,
                    "magbridge: GPS back, training again".to_string()
                ),
            ]
        );
    }

    #[test]
    fn given_an_outage_before_readiness_then_a_warning_says_why() {
        let lost = Facts {
            gps: GpsState::Lost,
            ..facts()
        };
        let all = play(&[(2.0, lost)], 5.0);
        let msgs: Vec<MavMessage> = all.into_iter().map(|(_, m)| m).collect();
        assert_eq!(
            texts(&msgs),
            vec![(
                MavSeverity::MAV_SEVERITY_WARNING,
                "magbridge: GPS lost, no heading: 10/300 samples".to_string()
            )]
        );
    }

    #[test]
    fn given_a_burst_of_notices_when_polled_then_one_every_3_s_and_duplicates_dropped() {
        let mut q = NoticeQueue::default();
        for k in 0..4 {
            q.push(0.0, Notice::new(Severity::Info, format!("n{k}")));
        }
        q.push(0.0, Notice::new(Severity::Info, "n1"));
        assert_eq!((q.len(), q.dropped), (4, 1));
        let mut sent = Vec::new();
        for k in 0..120u32 {
            if let Some(n) = q.pop_due(f64::from(k) * 0.1) {
                sent.push((k, n.text));
            }
        }
        let ticks: Vec<u32> = sent.iter().map(|s| s.0).collect();
        assert_eq!(ticks, vec![0, 30, 60, 90], "{sent:?}");
        // The last sent again within a minute: dropped; later: sent.
        q.push(10.0, Notice::new(Severity::Info, "n3"));
        assert!(q.is_empty());
        q.push(70.0, Notice::new(Severity::Info, "n3"));
        assert_eq!(q.len(), 1);
    }

    #[test]
    fn given_a_full_queue_then_a_warning_displaces_the_oldest_info() {
        let mut q = NoticeQueue::default();
        for k in 0..MAX_QUEUED {
            q.push(0.0, Notice::new(Severity::Info, format!("i{k}")));
        }
        q.push(0.0, Notice::new(Severity::Warning, "w"));
        assert_eq!(q.len(), MAX_QUEUED);
        let first = q.pop_due(0.0).map(|n| n.text);
        assert_eq!(first.as_deref(), Some("i1"), "i0 was displaced");
        // An info does not displace a queue of warnings.
        let mut w = NoticeQueue::default();
        for k in 0..MAX_QUEUED {
            w.push(0.0, Notice::new(Severity::Warning, format!("w{k}")));
        }
        w.push(0.0, Notice::new(Severity::Info, "late"));
        assert_eq!(w.len(), MAX_QUEUED);
        assert_eq!(w.pop_due(0.0).map(|n| n.text).as_deref(), Some("w0"));
    }

    #[test]
    fn given_values_then_five_named_floats_once_a_second_with_nan_for_unknown() {
        let f = Facts {
            ready: Ok(()),
            gps: GpsState::Lost,
            sigma_deg: Some(2.5),
            innovation_rms_deg: Some(0.9),
            following: Some(false),
            ..facts()
        };
        let mut n = Narrator::default();
        let mut out = Vec::new();
        let mut t = 0.0;
        while t < 3.05 {
            n.poll(t, 0, &f, &mut out);
            t += 0.1;
        }
        let v = values(&out);
        assert_eq!(v.len(), 4 * 5, "at 0, 1, 2 and 3 s");
        let first: Vec<_> = v[..5].iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(
            first,
            ["MB_SIGMA", "MB_INNOV", "MB_STATE", "MB_MDELAY", "MB_FOLLOW"]
        );
        assert!(first.iter().all(|k| k.len() <= 10));
        assert_eq!(v[0].1, 2.5);
        // Ready but nothing sent in the outage yet: state 1; delay unknown: NaN.
        assert_eq!(v[2].1, STATE_READY);
        assert!(v[3].1.is_nan());
        assert_eq!(v[4].1, 0.0);
    }

    #[test]
    fn given_headings_in_an_outage_then_the_state_value_is_2_and_following_is_told() {
        let mut f = Facts {
            ready: Ok(()),
            gps: GpsState::Lost,
            ..facts()
        };
        let mut n = Narrator::default();
        n.observe(0.0, &f);
        f.heading_sent_in_outage = true;
        n.observe(0.5, &f);
        f.following = Some(false);
        n.observe(0.6, &f);
        let mut out = Vec::new();
        n.poll(1.0, 1000, &f, &mut out);
        let v = values(&out);
        assert_eq!(v[2], ("MB_STATE".to_string(), STATE_SENDING_IN_OUTAGE));
        assert_eq!(n.queued(), 1, "the heading notice waits for the gap");
        let mut later = Vec::new();
        n.poll(4.0, 4000, &f, &mut later);
        let t = texts(&out.into_iter().chain(later).collect::<Vec<_>>());
        assert_eq!(t.len(), 2);
        assert!(t[0].1.contains("heading active"), "{t:?}");
        assert_eq!(t[1].0, MavSeverity::MAV_SEVERITY_WARNING);
        assert_eq!(t[1].1, "magbridge: autopilot yaw not following ours");
    }

    #[test]
    fn a_long_text_is_cut_to_the_field_at_a_character_boundary() {
        let n = Notice::new(Severity::Info, "é".repeat(40));
        let w = n.wire_text();
        assert!(
            w.len() <= TEXT_LEN && w.len() >= TEXT_LEN - 1,
            "{}",
            w.len()
        );
        assert!(w.starts_with(PREFIX));
        let MavMessage::STATUSTEXT(s) = n.statustext() else {
            panic!()
        };
        assert_eq!(s.id, 0);
    }
}
