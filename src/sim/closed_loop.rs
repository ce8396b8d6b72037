//! The closed loop, sans-I/O: the simulator's records go to the project's
//! real core ([`LiveCore`], with its heartbeat, stream and source-set
//! duties), what the core sends goes back to the simulator's autopilot
//! model, and the ATTITUDE the core gets next is the model's answer to it.
//! Log time is the core's wall time, so a run is deterministic.
//!
//! Scored: the AUTOPILOT's yaw against the truth (what flies), the heading
//! the core sent, arming, source-set switches, the notices the core sent,
//! and what the model did with each heading.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use mavlink::dialects::ardupilotmega::MavMessage;
use serde::Serialize;

use super::autopilot::VpeCounts;
use super::{SimError, SimOptions, Simulator};
use crate::config::Config;
use crate::core::bridge::{Event, Observer};
use crate::estimator::angle;
use crate::estimator::tilt::{TiltChoice, TiltSource};
use crate::live::LiveCore;
use crate::replay::report::{ErrorStats, Summary};

/// What the test (or the pilot) does besides driving.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopOptions {
    /// Ask the autopilot to arm at this log time, s; `None`: never.
    pub arm_after_s: Option<f64>,
    /// Ask again this often until it arms, s.
    pub arm_retry_s: f64,
}

impl Default for ClosedLoopOptions {
    fn default() -> Self {
        ClosedLoopOptions {
            arm_after_s: Some(30.0),
            arm_retry_s: 10.0,
        }
    }
}

/// Yaw error statistics over the windows around the (first) outage,
/// degrees.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Windows {
    /// The 5 minutes before the outage.
    pub with_gps_last_5_min: Summary,
    pub outage: Summary,
    pub outage_first_60_s: Summary,
    pub outage_last_60_s: Summary,
    /// The 60 s after GPS came back.
    pub after_60_s: Summary,
}

#[derive(Debug, Clone, Copy, Default)]
struct WindowStats([ErrorStats; 5]);

impl WindowStats {
    fn add(&mut self, outage: Option<(f64, f64)>, t_s: f64, err_rad: f64) {
        let Some((a, b)) = outage else {
            return;
        };
        let inside = [
            t_s >= a - 300.0 && t_s < a,
            t_s >= a && t_s < b,
            t_s >= a && t_s < (a + 60.0).min(b),
            t_s >= (b - 60.0).max(a) && t_s < b,
            t_s >= b && t_s < b + 60.0,
        ];
        for (s, hit) in self.0.iter_mut().zip(inside) {
            if hit {
                s.add(err_rad);
            }
        }
    }

    fn summary(&self) -> Windows {
        let [g, o, f, l, a] = self.0.map(|s| s.summary());
        Windows {
            with_gps_last_5_min: g,
            outage: o,
            outage_first_60_s: f,
            outage_last_60_s: l,
            after_60_s: a,
        }
    }
}

/// One arm request and its answer.
#[derive(Debug, Clone, Serialize)]
pub struct ArmAttempt {
    pub t_s: f64,
    pub accepted: bool,
    /// ArduPilot's refusal text.
    pub refusal: Option<&'static str>,
}

/// A STATUSTEXT the bridge sent.
#[derive(Debug, Clone, Serialize)]
pub struct Notice {
    pub t_s: f64,
    pub severity: u8,
    pub text: String,
}

/// What a closed-loop run showed.
#[derive(Debug, Clone, Serialize)]
pub struct ClosedLoopReport {
    pub duration_s: f64,
    /// The outage the windows are around (the first of the options').
    pub outage: Option<(f64, f64)>,
    /// The autopilot's ATTITUDE yaw against the truth.
    pub autopilot_yaw: Windows,
    /// The headings the bridge sent (VPE yaw) against the truth at their
    /// `usec` (autopilot boot time), by the time they were sent.
    pub sent_yaw: Windows,
    /// The model's compensated magnetometer heading, each sample before it
    /// learned from it, against the truth at the sample's time.
    pub compensated_yaw: Windows,
    /// The tilt the field was levelled with: the larger of its roll and
    /// pitch errors against the truth.
    pub tilt: Windows,
    /// Of the magnetometer samples in the outage, the share levelled with
    /// our own tilt (not the autopilot's).
    pub own_tilt_share_in_outage: Option<f64>,
    /// Over the whole run, while GPS was healthy.
    pub autopilot_yaw_with_gps: Summary,
    pub arming: Vec<ArmAttempt>,
    pub armed_at_s: Option<f64>,
    /// Source sets the bridge commanded: (log s, set, acknowledged).
    pub source_sets: Vec<(f64, u8, bool)>,
    /// Yaw resets the model made at source changes.
    pub yaw_resets: u32,
    /// The source set active at the end.
    pub final_source_set: u8,
    pub notices: Vec<Notice>,
    /// The magnetometer delay the core used at the end, ms, and what it
    /// knew of it.
    pub mag_delay_ms: Option<f64>,
    pub mag_delay: String,
    /// Messages the bridge sent, by name.
    pub sent: BTreeMap<String, u64>,
    /// What the model did with VISION_POSITION_ESTIMATE and ODOMETRY.
    pub vpe: VpeCountsReport,
}

/// [`VpeCounts`], serialisable.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct VpeCountsReport {
    pub fused: u64,
    pub aligned: u64,
    pub rejected: u64,
    pub ignored: u64,
    pub below_quality_min: u64,
    pub too_soon: u64,
    pub other: u64,
}

impl From<VpeCounts> for VpeCountsReport {
    fn from(c: VpeCounts) -> Self {
        VpeCountsReport {
            fused: c.fused,
            aligned: c.aligned,
            rejected: c.rejected,
            ignored: c.ignored,
            below_quality_min: c.below_quality_min,
            too_soon: c.too_soon,
            other: c.disabled + c.wrong_frame + c.dropped_nan + c.no_yaw,
        }
    }
}

fn fmt_summary(s: &Summary) -> String {
    match (s.rms, s.max_abs) {
        (Some(r), Some(m)) => format!("{r:5.2} / {m:5.2}"),
        _ => "    -        ".into(),
    }
}

impl ClosedLoopReport {
    /// A few lines for a person.
    pub fn human(&self) -> String {
        let mut o = String::new();
        let row = |o: &mut String, name: &str, w: &Windows| {
            let _ = writeln!(
                o,
                "  {name:<16} {}   {}   {}   {}   {}",
                fmt_summary(&w.with_gps_last_5_min),
                fmt_summary(&w.outage),
                fmt_summary(&w.outage_first_60_s),
                fmt_summary(&w.outage_last_60_s),
                fmt_summary(&w.after_60_s)
            );
        };
        let _ = writeln!(
            o,
            "  yaw error, deg RMS / max: last 5 min with GPS | outage | first 60 s | last 60 s | 60 s after"
        );
        row(&mut o, "autopilot", &self.autopilot_yaw);
        row(&mut o, "sent", &self.sent_yaw);
        row(&mut o, "compensated", &self.compensated_yaw);
        row(&mut o, "tilt", &self.tilt);
        if let Some(s) = self.own_tilt_share_in_outage {
            let _ = writeln!(
                o,
                "  own tilt used for {:.0} % of the outage's samples",
                100.0 * s
            );
        }
        let arming = match (self.armed_at_s, self.arming.first()) {
            (Some(t), _) => format!(
                "armed at {t:.1} s after {} refusals",
                self.arming.iter().filter(|a| !a.accepted).count()
            ),
            (None, Some(a)) => format!(
                "refused {} times from {:.1} s ({})",
                self.arming.len(),
                a.t_s,
                a.refusal.unwrap_or("-")
            ),
            (None, None) => "not asked".into(),
        };
        let _ = writeln!(o, "  arming: {arming}");
        let sets: Vec<String> = self
            .source_sets
            .iter()
            .map(|(t, s, ack)| {
                format!("set {s} at {t:.1} s{}", if *ack { "" } else { " (no ack)" })
            })
            .collect();
        let _ = writeln!(
            o,
            "  source sets: {}; {} yaw resets; on set {} at the end",
            if sets.is_empty() {
                "never switched".to_string()
            } else {
                sets.join(", ")
            },
            self.yaw_resets,
            self.final_source_set
        );
        let v = self.vpe;
        let _ = writeln!(
            o,
            "  headings at the autopilot: {} fused, {} aligned, {} rejected by the gate, {} ignored (set 1), {} below VISO_QUAL_MIN, {} too soon, {} other",
            v.fused, v.aligned, v.rejected, v.ignored, v.below_quality_min, v.too_soon, v.other
        );
        let _ = writeln!(o, "  STATUSTEXT from the bridge: {}", self.notices.len());
        if let Some(d) = self.mag_delay_ms {
            let _ = writeln!(o, "  magnetometer delay {d:.0} ms ({})", self.mag_delay);
        }
        o
    }
}

/// Runs `sim` through a [`LiveCore`] built from `cfg` (`None`: nobody on
/// the link, the autopilot alone) and scores it.
///
/// # Errors
/// The simulator's options are out of range.
pub fn run(
    sim: &SimOptions,
    cfg: Option<&Config>,
    opts: &ClosedLoopOptions,
) -> Result<ClosedLoopReport, SimError> {
    let mut stepper = Simulator::new(sim)?;
    let mut core = cfg.map(LiveCore::new);
    let outage = sim.outages.first().copied();
    let t0 = stepper.start_unix_us();
    let (mut auto_w, mut sent_w, mut with_gps) = (
        WindowStats::default(),
        WindowStats::default(),
        ErrorStats::default(),
    );
    let mut truth: Vec<(f64, f64)> = Vec::new();
    // (log s, usec as boot s, yaw) of each heading sent.
    let mut headings: Vec<(f64, f64, f64)> = Vec::new();
    let mut last_attitude: Option<(f64, f64)> = None;
    let mut arming = Vec::new();
    let mut armed_at_s = None;
    let mut next_arm_s = opts.arm_after_s;
    let mut notices = Vec::new();
    let mut sent = BTreeMap::new();
    let (mut next_heartbeat_s, mut next_tick_s) = (0.0, 0.0);
    let mut batch = Vec::new();
    let mut log_s = 0.0;
    let mut seen = Seen::default();

    while stepper.step(&mut batch) {
        let now = stepper.now();
        for (t_us, frame) in batch.drain(..) {
            let Ok(msg) = frame.parse() else { continue };
            log_s = t_us.saturating_sub(t0) as f64 * 1e-6;
            match &msg {
                MavMessage::ATTITUDE(a) => {
                    last_attitude = Some((f64::from(a.time_boot_ms) * 1e-3, f64::from(a.yaw)));
                }
                MavMessage::SIMSTATE(s) => {
                    if let Some((boot_s, yaw)) = last_attitude.take() {
                        let e = angle::diff(yaw, f64::from(s.yaw));
                        auto_w.add(outage, now.t_s, e);
                        if !now.gps_out {
                            with_gps.add(e);
                        }
                        truth.push((boot_s, f64::from(s.yaw)));
                    }
                }
                _ => {}
            }
            if let Some(c) = core.as_mut() {
                seen.sim_t_s = now.t_s;
                c.on_message_observed(log_s, t_us, &frame.header(), &msg, &mut seen);
            }
        }
        if let Some(c) = core.as_mut() {
            if log_s >= next_heartbeat_s {
                c.heartbeat();
                next_heartbeat_s += 1.0;
            }
            if log_s >= next_tick_s {
                c.on_tick(log_s);
                next_tick_s += 0.1;
            }
            for o in std::mem::take(&mut c.out) {
                *sent.entry(message_name(&o.msg)).or_insert(0u64) += 1;
                match &o.msg {
                    MavMessage::VISION_POSITION_ESTIMATE(v) => {
                        headings.push((log_s, v.usec as f64 * 1e-6, f64::from(v.yaw)));
                    }
                    MavMessage::STATUSTEXT(s) => notices.push(Notice {
                        t_s: log_s,
                        severity: s.severity as u8,
                        text: s.text.to_str().unwrap_or("").trim_end_matches('\0').into(),
                    }),
                    _ => {}
                }
                stepper.on_message(&o.header, &o.msg);
            }
        }
        if next_arm_s.is_some_and(|t| now.t_s >= t) && armed_at_s.is_none() {
            let r = stepper.arm_request();
            arming.push(ArmAttempt {
                t_s: now.t_s,
                accepted: r.is_ok(),
                refusal: r.err().map(|why| why.text()),
            });
            if r.is_ok() {
                armed_at_s = Some(now.t_s);
                next_arm_s = None;
            } else {
                next_arm_s = next_arm_s.map(|t| t + opts.arm_retry_s.max(0.1));
            }
        }
    }

    for &(at_s, boot_s, yaw) in &headings {
        if let Some(t) = truth_at(&truth, boot_s) {
            sent_w.add(outage, at_s, angle::diff(yaw, t));
        }
    }
    let (mut comp_w, mut tilt_w) = (WindowStats::default(), WindowStats::default());
    let (mut own, mut in_outage) = (0u32, 0u32);
    let truth_yaw: Vec<(f64, f64)> = seen.truth.iter().map(|t| (t.0, t.3)).collect();
    for m in &seen.mags {
        if let Some(t) = truth_at(&truth_yaw, m.core_t_s) {
            comp_w.add(outage, m.sim_t_s, angle::diff(m.yaw_rad, t));
        }
        let i = seen.truth.partition_point(|t| t.0 <= m.core_t_s);
        if let Some(&(_, roll, pitch, _)) = seen.truth.get(i.saturating_sub(1)) {
            let e = angle::diff(m.tilt.roll_rad, roll)
                .abs()
                .max(angle::diff(m.tilt.pitch_rad, pitch).abs());
            tilt_w.add(outage, m.sim_t_s, e);
        }
        if outage.is_some_and(|(a, b)| (a..b).contains(&m.sim_t_s)) {
            in_outage += 1;
            own += u32::from(m.tilt.source == TiltSource::Own);
        }
    }
    let status = stepper.autopilot_status();
    Ok(ClosedLoopReport {
        duration_s: stepper.now().t_s,
        outage,
        autopilot_yaw: auto_w.summary(),
        sent_yaw: sent_w.summary(),
        compensated_yaw: comp_w.summary(),
        tilt: tilt_w.summary(),
        own_tilt_share_in_outage: (in_outage > 0).then(|| f64::from(own) / f64::from(in_outage)),
        autopilot_yaw_with_gps: with_gps.summary(),
        arming,
        armed_at_s,
        source_sets: core
            .as_ref()
            .map(|c| c.source.history.clone())
            .unwrap_or_default(),
        yaw_resets: status.map_or(0, |s| s.yaw_resets),
        final_source_set: status.map_or(1, |s| s.source_set),
        notices,
        mag_delay_ms: core.as_ref().map(|c| c.bridge.mag_delay_ms()),
        mag_delay: core
            .as_ref()
            .map(|c| format!("{:?}", c.bridge.mag_delay()))
            .unwrap_or_default(),
        sent,
        vpe: status.map(|s| s.vpe_counts.into()).unwrap_or_default(),
    })
}

/// The core's compensated headings and the truth, both on the core's clock.
#[derive(Default)]
struct Seen {
    sim_t_s: f64,
    mags: Vec<SeenMag>,
    /// (core s, true roll, pitch, yaw).
    truth: Vec<(f64, f64, f64, f64)>,
}

struct SeenMag {
    sim_t_s: f64,
    core_t_s: f64,
    /// Compensated heading.
    yaw_rad: f64,
    tilt: TiltChoice,
}

impl Observer for Seen {
    fn event(&mut self, e: &Event) {
        match *e {
            Event::Mag(m) => self.mags.push(SeenMag {
                sim_t_s: self.sim_t_s,
                core_t_s: m.t_s,
                yaw_rad: m.compensated.heading_rad,
                tilt: m.tilt,
            }),
            Event::Truth {
                t_s,
                roll_rad,
                pitch_rad,
                yaw_rad,
            } => self.truth.push((t_s, roll_rad, pitch_rad, yaw_rad)),
            _ => {}
        }
    }
}

/// The true yaw at `boot_s`, interpolated on the circle between the truth
/// samples around it (none further apart than 1 s).
fn truth_at(truth: &[(f64, f64)], boot_s: f64) -> Option<f64> {
    let i = truth.partition_point(|&(t, _)| t <= boot_s);
    let (&(ta, ya), &(tb, yb)) = (truth.get(i.checked_sub(1)?)?, truth.get(i)?);
    (tb > ta && tb - ta < 1.0).then(|| angle::lerp(ya, yb, (boot_s - ta) / (tb - ta)))
}

fn message_name(msg: &MavMessage) -> String {
    use mavlink::Message;
    msg.message_name().to_string()
}
