//! Replay: a recorded log through the bridge core, measured against truth.
//!
//! The core is the live bridge's; this module only reads the log (a tlog, or
//! an onboard `.bin` as the MAVLink messages [`crate::binlog`] makes of it),
//! writes what would have been sent, and evaluates (truth is SIMSTATE, or a
//! .bin's SIM, where the log has it, else ATTITUDE yaw).

pub mod evaluate;
pub mod plot;
pub mod report;

use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::{self, BufWriter, IsTerminal, Read, Write};
use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

use crate::binlog::{self, BinReader};

use crate::config::Config;
use crate::core::bridge::{Bridge, Event, Observer};
use crate::core::session::LiveCore;
use crate::core::state::BridgeState;
use crate::estimator::angle;
use crate::estimator::gps::GpsState;
use crate::replay::plot::{PlotData, PlotPoint};
use crate::replay::report::{
    ErrorStats, HeadingErrors, OutageReport, Report, SentErrors, SourceSetSwitch, TrainOutage,
};
use crate::tlog::{TlogReader, TlogStats, TlogWriter};

/// How often the session's periodic duties run, seconds of log time (as `run`'s tick).
const TICK_S: f64 = 0.1;

/// SIMSTATE's message id (ArduPilot dialect).
const SIMSTATE_ID: u32 = 164;

#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    pub outages: Vec<(f64, f64)>,
    pub report: Option<PathBuf>,
    pub sent: Option<PathBuf>,
    pub csv: Option<PathBuf>,
    pub plot: Option<PathBuf>,
    /// Draw a progress bar on stderr (only when it is a terminal).
    pub progress: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{path}: {source}")]
    Open { path: PathBuf, source: io::Error },
    #[error("{path}: is a directory, expected a .tlog or .bin file")]
    IsDirectory { path: PathBuf },
    #[error("{path}: no MAVLink packet found ({bytes} bytes read): not a telemetry log (.tlog)")]
    NoPackets { path: PathBuf, bytes: u64 },
    #[error(
        "{path}: no DataFlash record found ({bytes} bytes read): not an ArduPilot onboard log (.bin), \
         which starts with the bytes A3 95"
    )]
    NoDataflash { path: PathBuf, bytes: u64 },
    #[error("{path}: read failed: {source}")]
    Read { path: PathBuf, source: io::Error },
    #[error("{path}: write failed: {source}")]
    Write { path: PathBuf, source: io::Error },
}

/// Plays records (UNIX µs, packet) through `bridge`: every packet the
/// dialect decodes, at its record time, the events to `obs`; what the
/// bridge would send is dropped. The loop every test, bench and tool that
/// only watches the core shares.
pub fn play(
    bridge: &mut Bridge,
    records: impl IntoIterator<Item = (u64, crate::tlog::Frame)>,
    obs: &mut dyn Observer,
) {
    let mut out = Vec::new();
    for (t_us, frame) in records {
        if let Ok(msg) = frame.parse() {
            bridge.handle(t_us, &frame.header(), &msg, &mut out, obs);
            out.clear();
        }
    }
}

/// Parses `START:END` (seconds from the log's first record).
///
/// # Errors
/// Not two numbers, or END not after START.
pub fn parse_window(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("{s:?}: expected START:END in seconds, e.g. 300:420"))?;
    let a: f64 = a
        .trim()
        .parse()
        .map_err(|_| format!("{s:?}: START {a:?} is not a number of seconds"))?;
    let b: f64 = b
        .trim()
        .parse()
        .map_err(|_| format!("{s:?}: END {b:?} is not a number of seconds"))?;
    if !(a.is_finite() && b.is_finite() && a >= 0.0 && b > a) {
        return Err(format!("{s:?}: needs 0 <= START < END"));
    }
    Ok((a, b))
}

/// Counts the bytes read through it, for the progress bar.
struct Counting<R> {
    inner: R,
    bytes: u64,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.bytes += n as u64;
        Ok(n)
    }
}

fn open_log(path: &Path) -> Result<File, ReplayError> {
    if path.is_dir() {
        return Err(ReplayError::IsDirectory {
            path: path.to_owned(),
        });
    }
    File::open(path).map_err(|source| ReplayError::Open {
        path: path.to_owned(),
        source,
    })
}

/// Whether the file is a DataFlash log, by its first bytes (a tlog starts
/// with a timestamp that can never begin with them).
fn is_dataflash(path: &Path) -> Result<bool, ReplayError> {
    let mut head = [0u8; 2];
    let mut f = open_log(path)?;
    let mut n = 0;
    while n < head.len() {
        match f.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(source) => {
                return Err(ReplayError::Read {
                    path: path.to_owned(),
                    source,
                })
            }
        }
    }
    Ok(binlog::is_dataflash(&head[..n]))
}

/// Named `.bin`: what its error should say when nothing in it can be read.
fn named_bin(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("bin"))
}

/// The records of a log, whichever its format: one loop replays both.
enum Source {
    Tlog(TlogReader<Counting<File>>),
    Bin(Box<BinReader<io::BufReader<File>>>),
}

impl Source {
    /// Opens `path`, and says whether its truth is SIMSTATE (a .bin's SIM).
    fn open(path: &Path) -> Result<(Source, bool), ReplayError> {
        let read_err = |source| ReplayError::Read {
            path: path.to_owned(),
            source,
        };
        if is_dataflash(path)? {
            let survey = binlog::survey(io::BufReader::new(open_log(path)?)).map_err(read_err)?;
            let reader = BinReader::new(io::BufReader::new(open_log(path)?), survey);
            return Ok((Source::Bin(Box::new(reader)), survey.has_sim));
        }
        let sim = has_simstate(path)?;
        let reader = TlogReader::new(Counting {
            inner: open_log(path)?,
            bytes: 0,
        });
        Ok((Source::Tlog(reader), sim))
    }

    /// The next record: its time, header and message (`None` for a tlog
    /// packet the dialect cannot parse); `None` at the end.
    fn next(&mut self) -> io::Result<Option<(u64, MavHeader, Option<MavMessage>)>> {
        match self {
            Source::Tlog(r) => Ok(r
                .next_record()?
                .map(|rec| (rec.time_usec, rec.frame.header(), rec.frame.parse().ok()))),
            Source::Bin(r) => Ok(r
                .next_message()?
                .map(|(t, msg)| (t, binlog::HEADER, Some(msg)))),
        }
    }

    fn stats(&self) -> TlogStats {
        match self {
            Source::Tlog(r) => r.stats(),
            Source::Bin(r) => r.stats(),
        }
    }

    fn bytes_read(&self) -> u64 {
        match self {
            Source::Tlog(r) => r.get_ref().bytes,
            Source::Bin(r) => r.bytes_read(),
        }
    }

    fn truth_name(&self, sim: bool) -> &'static str {
        match (self, sim) {
            (_, false) => "attitude",
            (Source::Tlog(_), true) => "simstate",
            (Source::Bin(_), true) => "sim",
        }
    }
}

/// Whether the log carries SIMSTATE (looks at its first records only).
fn has_simstate(path: &Path) -> Result<bool, ReplayError> {
    let mut r = TlogReader::new(io::BufReader::new(open_log(path)?));
    for _ in 0..20_000 {
        match r.next_record() {
            Ok(Some(rec)) if rec.frame.msg_id() == SIMSTATE_ID => return Ok(true),
            Ok(Some(_)) => {}
            Ok(None) => break,
            Err(source) => {
                return Err(ReplayError::Read {
                    path: path.to_owned(),
                    source,
                })
            }
        }
    }
    Ok(false)
}

/// A value waiting for the truth at its time.
#[derive(Debug, Clone, Copy)]
enum Pending {
    Mag {
        t_s: f64,
        log_s: f64,
        raw: f64,
        comp: f64,
        /// The model's per-sample standard deviation, rad.
        sigma: f64,
        reference: f64,
        gps: GpsState,
    },
    Sent {
        t_s: f64,
        yaw: f64,
        var: f64,
    },
}

impl Pending {
    fn t_s(&self) -> f64 {
        match self {
            Pending::Mag { t_s, .. } | Pending::Sent { t_s, .. } => *t_s,
        }
    }
}

/// Collects the core's events and scores them against the truth.
struct Evaluator {
    use_simstate: bool,
    log_s: f64,
    /// Recent truth samples (core time, yaw), oldest first.
    truths: VecDeque<(f64, f64)>,
    pending: VecDeque<Pending>,
    raw_train: ErrorStats,
    raw_outage: ErrorStats,
    comp_train: ErrorStats,
    comp_outage: ErrorStats,
    sent: ErrorStats,
    sent_1s: u64,
    sent_2s: u64,
    no_truth: u64,
    outages: Vec<OutageReport>,
    /// GPS is not healthy: headings sent now are scored (with `send =
    /// "auto"` an ArduPilot also gets them while GPS is good, unused on set 1).
    in_outage: bool,
    csv: Option<(PathBuf, BufWriter<File>)>,
    csv_error: Option<ReplayError>,
    plot: Option<PlotData>,
}

impl Evaluator {
    /// Truth samples further apart than this are a gap, not something to interpolate.
    const MAX_TRUTH_GAP_S: f64 = 1.0;

    fn truth(&mut self, t_s: f64, yaw: f64) {
        if let Some(&(last, _)) = self.truths.back() {
            if t_s < last {
                return;
            }
        }
        if self.truths.len() == 256 {
            self.truths.pop_front();
        }
        self.truths.push_back((t_s, yaw));
        while let Some(p) = self.pending.front().copied() {
            if p.t_s() > t_s {
                break;
            }
            self.pending.pop_front();
            let truth = self.truth_at(p.t_s());
            if truth.is_none() {
                self.no_truth += 1;
            }
            self.score(p, truth);
        }
    }

    /// End of the log: what still waits is scored where the truth reaches, and
    /// written to the CSV either way.
    fn finish(&mut self) {
        while let Some(p) = self.pending.pop_front() {
            let truth = self.truth_at(p.t_s());
            if truth.is_none() {
                self.no_truth += 1;
            }
            self.score(p, truth);
        }
    }

    /// Truth interpolated at `t` from the recent history (`t` not after its newest).
    fn truth_at(&self, t: f64) -> Option<f64> {
        let i = self.truths.partition_point(|&(tt, _)| tt < t);
        let (t1, y1) = *self.truths.get(i)?;
        if i == 0 {
            return (t1 - t <= Self::MAX_TRUTH_GAP_S / 2.0).then_some(y1);
        }
        let (t0, y0) = self.truths[i - 1];
        if t1 - t0 > Self::MAX_TRUTH_GAP_S {
            return None;
        }
        let f = if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
        Some(angle::lerp(y0, y1, f))
    }

    /// Scores one value against the truth at its time; without truth
    /// (a gap in the log) the CSV row is still written, with an empty truth.
    fn score(&mut self, p: Pending, truth: Option<f64>) {
        match p {
            Pending::Mag {
                t_s,
                log_s,
                raw,
                comp,
                sigma,
                reference,
                gps,
            } => {
                if let Some(truth) = truth {
                    let (er, ec) = (angle::diff(raw, truth), angle::diff(comp, truth));
                    match gps {
                        GpsState::Healthy => {
                            self.raw_train.add(er);
                            self.comp_train.add(ec);
                        }
                        GpsState::Lost => {
                            self.raw_outage.add(er);
                            self.comp_outage.add(ec);
                        }
                        GpsState::Acquiring => {}
                    }
                }
                if let Some((path, w)) = self.csv.as_mut() {
                    let truth_deg =
                        truth.map_or(String::new(), |t| format!("{:.3}", t.to_degrees()));
                    let r = writeln!(
                        w,
                        "{t_s:.4},{log_s:.3},{:.3},{:.3},{:.3},{truth_deg},{},{:.4}",
                        raw.to_degrees(),
                        comp.to_degrees(),
                        reference.to_degrees(),
                        gps.as_str(),
                        sigma.to_degrees()
                    );
                    if let Err(source) = r {
                        self.csv_error.get_or_insert(ReplayError::Write {
                            path: path.clone(),
                            source,
                        });
                        self.csv = None;
                    }
                }
                if let (Some(plot), Some(truth)) = (self.plot.as_mut(), truth) {
                    plot.push(PlotPoint {
                        log_s,
                        reference_deg: reference.to_degrees(),
                        raw_deg: raw.to_degrees(),
                        compensated_deg: comp.to_degrees(),
                        truth_deg: truth.to_degrees(),
                    });
                }
            }
            Pending::Sent { yaw, var, .. } => {
                let Some(truth) = truth else {
                    return;
                };
                let e = angle::diff(yaw, truth);
                self.sent.add(e);
                let sigma = var.max(0.0).sqrt();
                if e.abs() <= sigma {
                    self.sent_1s += 1;
                }
                if e.abs() <= 2.0 * sigma {
                    self.sent_2s += 1;
                }
            }
        }
    }
}

impl Observer for Evaluator {
    fn event(&mut self, e: &Event) {
        match *e {
            Event::Mag(m) => self.pending.push_back(Pending::Mag {
                t_s: m.t_s,
                log_s: self.log_s,
                raw: m.raw_rad,
                comp: m.compensated.heading_rad,
                sigma: m.compensated.variance_rad2.max(0.0).sqrt(),
                reference: m.reference_rad,
                gps: m.gps,
            }),
            Event::Sent {
                t_s,
                yaw_rad,
                variance_rad2,
            } if self.in_outage => {
                self.pending.push_back(Pending::Sent {
                    t_s,
                    yaw: yaw_rad,
                    var: variance_rad2,
                });
                if let Some(o) = self.outages.last_mut() {
                    o.sent += 1;
                }
            }
            Event::Truth { t_s, yaw_rad, .. } if self.use_simstate => self.truth(t_s, yaw_rad),
            Event::Attitude { t_s, yaw_rad } if !self.use_simstate => self.truth(t_s, yaw_rad),
            Event::Gps { state, ready, .. } => {
                let log_s = self.log_s;
                self.in_outage = state == GpsState::Lost;
                match state {
                    GpsState::Lost => self.outages.push(OutageReport {
                        start_s: log_s,
                        end_s: log_s,
                        ready: ready.is_ok(),
                        not_ready_reason: ready.err().map(|r| r.to_string()),
                        sent: 0,
                    }),
                    GpsState::Healthy => {
                        if let Some(o) = self.outages.last_mut() {
                            o.end_s = log_s;
                        }
                    }
                    GpsState::Acquiring => {}
                }
            }
            _ => {}
        }
        // A bounded backlog: without truth for a long while, give up on the oldest.
        while self.pending.len() > 4096 {
            self.pending.pop_front();
            self.no_truth += 1;
        }
    }
}

fn write_err(path: &Path) -> impl Fn(io::Error) -> ReplayError + '_ {
    move |source| ReplayError::Write {
        path: path.to_owned(),
        source,
    }
}

/// Replays `log` through a fresh bridge configured by `cfg`.
///
/// # Errors
/// The log cannot be opened or read, holds no MAVLink packet, or an output file cannot be written.
pub fn replay(cfg: &Config, log: &Path, opts: &ReplayOptions) -> Result<Report, ReplayError> {
    replay_and_learn(cfg, log, opts).map(|(report, _)| report)
}

/// [`replay`], and what the bridge had learned at the log's end: the state
/// `run` would have saved (for `replay --save-state`, and `params` after it).
///
/// # Errors
/// As [`replay`].
pub fn replay_and_learn(
    cfg: &Config,
    log: &Path,
    opts: &ReplayOptions,
) -> Result<(Report, BridgeState), ReplayError> {
    let total = open_log(log)?.metadata().map(|m| m.len()).unwrap_or(0);
    let (mut reader, use_simstate) = Source::open(log)?;

    let csv = match &opts.csv {
        Some(p) => {
            let mut w = BufWriter::new(File::create(p).map_err(write_err(p))?);
            writeln!(
                w,
                "time_s,log_s,raw_deg,compensated_deg,reference_deg,truth_deg,gps,sigma_deg"
            )
            .map_err(write_err(p))?;
            Some((p.clone(), w))
        }
        None => None,
    };
    let mut sent_writer = match &opts.sent {
        Some(p) => Some(TlogWriter::new(BufWriter::new(
            File::create(p).map_err(write_err(p))?,
        ))),
        None => None,
    };

    let mut core = LiveCore::replaying(cfg);
    core.bridge.set_forced_outages(opts.outages.clone());
    let mut eval = Evaluator {
        use_simstate,
        log_s: 0.0,
        truths: VecDeque::new(),
        pending: VecDeque::new(),
        raw_train: ErrorStats::default(),
        raw_outage: ErrorStats::default(),
        comp_train: ErrorStats::default(),
        comp_outage: ErrorStats::default(),
        sent: ErrorStats::default(),
        sent_1s: 0,
        sent_2s: 0,
        no_truth: 0,
        outages: Vec::new(),
        in_outage: false,
        csv,
        csv_error: None,
        plot: opts
            .plot
            .as_ref()
            .map(|_| PlotData::new(opts.outages.clone())),
    };

    let bar = (opts.progress && io::stderr().is_terminal() && total > 4 << 20).then(|| {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {bytes}/{total_bytes} {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });

    let mut sent_counts: BTreeMap<String, u64> = BTreeMap::new();
    let (mut first_us, mut last_us) = (None, 0u64);
    let mut time_to_ready = None;
    let mut n = 0u64;
    let mut next_tick_s = 0.0;
    loop {
        let (time_usec, header, msg) = match reader.next() {
            Ok(Some(r)) => r,
            Ok(None) => break,
            Err(source) => {
                return Err(ReplayError::Read {
                    path: log.to_owned(),
                    source,
                })
            }
        };
        n += 1;
        let first = *first_us.get_or_insert(time_usec);
        last_us = last_us.max(time_usec);
        eval.log_s = time_usec.saturating_sub(first) as f64 * 1e-6;
        let Some(msg) = msg else {
            continue;
        };
        // The log's time is the session's wall time: its duties (the
        // source-set switch) run as they would have live.
        core.on_message_observed(eval.log_s, time_usec, &header, &msg, &mut eval);
        if eval.log_s >= next_tick_s {
            core.on_tick(eval.log_s);
            next_tick_s = eval.log_s + TICK_S;
        }
        if time_to_ready.is_none() && core.bridge.readiness().is_ok() {
            time_to_ready = Some(eval.log_s);
        }
        for o in core.out.drain(..) {
            *sent_counts
                .entry(o.msg.message_name().to_string())
                .or_default() += 1;
            if let (Some(w), Some(p)) = (sent_writer.as_mut(), opts.sent.as_ref()) {
                w.write_message(time_usec, MavlinkVersion::V2, o.header, &o.msg)
                    .map_err(write_err(p))?;
            }
        }
        if let Some(b) = &bar {
            if n % 4096 == 0 {
                b.set_position(reader.bytes_read());
            }
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    eval.finish();
    let stats = reader.stats();
    if stats.records == 0 {
        let (path, bytes) = (log.to_owned(), reader.bytes_read());
        return Err(match &reader {
            Source::Bin(_) => ReplayError::NoDataflash { path, bytes },
            Source::Tlog(_) if named_bin(log) => ReplayError::NoDataflash { path, bytes },
            Source::Tlog(_) => ReplayError::NoPackets { path, bytes },
        });
    }
    let duration_s = last_us.saturating_sub(first_us.unwrap_or(0)) as f64 * 1e-6;
    if let Some(o) = eval.outages.last_mut() {
        if core.bridge.gps_state() == GpsState::Lost {
            o.end_s = duration_s;
        }
    }
    if let Some(e) = eval.csv_error.take() {
        return Err(e);
    }
    if let Some((p, mut w)) = eval.csv.take() {
        w.flush().map_err(write_err(&p))?;
    }
    if let (Some(w), Some(p)) = (sent_writer, opts.sent.as_ref()) {
        w.finish().map_err(write_err(p))?;
    }
    if let (Some(plot), Some(p)) = (eval.plot.take(), opts.plot.as_ref()) {
        let mut plot = plot;
        plot.outages = eval.outages.iter().map(|o| (o.start_s, o.end_s)).collect();
        plot.write_svg(p, &log.display().to_string())
            .map_err(|e| ReplayError::Write {
                path: p.clone(),
                source: io::Error::other(e.to_string()),
            })?;
    }

    let counters = core.bridge.counters();
    let share = |k: u64| (eval.sent.n() > 0).then(|| k as f64 / eval.sent.n() as f64);
    let report = Report {
        log: log.display().to_string(),
        model: core.bridge.model_name().to_string(),
        messages: stats.records,
        skipped_bytes: stats.skipped_bytes,
        crc_errors: stats.crc_errors,
        duration_s,
        mag_samples: counters.mag_samples,
        training_samples: counters.training_samples,
        mag_delay_ms: core.bridge.mag_delay_ms(),
        mag_delay: describe_delay(core.bridge.mag_delay()),
        outages: eval.outages.clone(),
        source_sets: core
            .source
            .history
            .iter()
            .map(|&(log_s, set, _)| SourceSetSwitch { log_s, set })
            .collect(),
        truth: reader.truth_name(use_simstate).to_string(),
        heading_error_deg: HeadingErrors {
            raw: TrainOutage {
                train: eval.raw_train.summary(),
                outage: eval.raw_outage.summary(),
            },
            compensated: TrainOutage {
                train: eval.comp_train.summary(),
                outage: eval.comp_outage.summary(),
            },
        },
        sent_heading_error_deg: SentErrors {
            summary: eval.sent.summary(),
            within_1sigma: share(eval.sent_1s),
            within_2sigma: share(eval.sent_2s),
        },
        sent: sent_counts,
        time_to_ready_s: time_to_ready,
        unscored: eval.no_truth,
        tlog: stats,
        counters,
    };
    Ok((report, core.bridge.snapshot()))
}

/// How the magnetometer delay is known, for the report.
fn describe_delay(d: crate::estimator::mag_timing::DelayEstimate) -> String {
    use crate::estimator::mag_timing::{DelayEstimate, Unknown};
    match d {
        DelayEstimate::Fixed { .. } => "configured".into(),
        DelayEstimate::Estimated { sigma_s, .. } => {
            format!("estimated, ±{:.0} ms", sigma_s * 1e3)
        }
        DelayEstimate::Provisional { sigma_s, .. } => {
            format!("provisional, ±{:.0} ms", sigma_s * 1e3)
        }
        DelayEstimate::Unknown(Unknown::NotEnoughTurning { .. }) => {
            "not known: not enough turning yet".into()
        }
        DelayEstimate::Unknown(Unknown::Flat { .. }) => {
            "not known: the turns did not single out a lag".into()
        }
        DelayEstimate::Unknown(Unknown::AtLimit) => "not known: longer than 250 ms".into(),
    }
}

/// Writes the report as pretty JSON.
///
/// # Errors
/// The file cannot be written.
pub fn write_report(report: &Report, path: &Path) -> Result<(), ReplayError> {
    let json = serde_json::to_string_pretty(report).map_err(|e| ReplayError::Write {
        path: path.to_owned(),
        source: io::Error::other(e),
    })?;
    std::fs::write(path, json + "\n").map_err(write_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_parse_and_reject_nonsense() {
        assert_eq!(parse_window("300:420"), Ok((300.0, 420.0)));
        assert_eq!(parse_window(" 1.5 : 2 "), Ok((1.5, 2.0)));
        assert!(parse_window("300").is_err());
        assert!(parse_window("a:3").is_err());
        assert!(parse_window("5:3").is_err());
        assert!(parse_window("-1:3").is_err());
    }
}
