//! Error statistics and the replay report (the `--report` JSON).

use std::collections::BTreeMap;

use serde::Serialize;

use crate::core::bridge::Counters;
use crate::tlog::TlogStats;

/// Running statistics of heading errors, kept in radians, reported in degrees.
#[derive(Debug, Clone, Copy, Default)]
pub struct ErrorStats {
    n: u64,
    sum: f64,
    sum_sq: f64,
    max_abs: f64,
}

impl ErrorStats {
    pub fn add(&mut self, err_rad: f64) {
        if !err_rad.is_finite() {
            return;
        }
        self.n += 1;
        self.sum += err_rad;
        self.sum_sq += err_rad * err_rad;
        self.max_abs = self.max_abs.max(err_rad.abs());
    }

    pub fn n(&self) -> u64 {
        self.n
    }

    pub fn rms_deg(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            (self.sum_sq / self.n as f64).sqrt().to_degrees()
        }
    }

    pub fn summary(&self) -> Summary {
        let n = self.n as f64;
        let (mean, rms) = if self.n == 0 {
            (None, None)
        } else {
            (
                Some((self.sum / n).to_degrees()),
                Some((self.sum_sq / n).sqrt().to_degrees()),
            )
        };
        Summary {
            n: self.n,
            mean,
            rms,
            max_abs: (self.n > 0).then(|| self.max_abs.to_degrees()),
        }
    }
}

/// `{n, mean, rms, max_abs}` in degrees; `null` where there were no samples.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Summary {
    pub n: u64,
    pub mean: Option<f64>,
    pub rms: Option<f64>,
    pub max_abs: Option<f64>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct TrainOutage {
    pub train: Summary,
    pub outage: Summary,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct HeadingErrors {
    pub raw: TrainOutage,
    pub compensated: TrainOutage,
}

/// The error of what was sent in outages (GPS lost), against the truth at
/// the moment of sending.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SentErrors {
    #[serde(flatten)]
    pub summary: Summary,
    /// Share of sent headings whose error is within 1σ and 2σ of the variance sent.
    pub within_1sigma: Option<f64>,
    pub within_2sigma: Option<f64>,
}

/// One outage, seconds from the log's first record.
#[derive(Debug, Clone, Serialize)]
pub struct OutageReport {
    pub start_s: f64,
    pub end_s: f64,
    /// Whether the model was ready when the outage started.
    pub ready: bool,
    /// Why no heading was sent, when it was not ready.
    pub not_ready_reason: Option<String>,
    /// Headings sent during this outage.
    pub sent: u64,
}

/// An EKF source-set switch the bridge commanded (`output.switch_source_set`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SourceSetSwitch {
    /// Seconds from the log's first record.
    pub log_s: f64,
    pub set: u8,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub log: String,
    pub model: String,
    pub messages: u64,
    pub skipped_bytes: u64,
    pub crc_errors: u64,
    pub duration_s: f64,
    pub mag_samples: u64,
    pub training_samples: u64,
    /// The magnetometer's delay behind its stamp in use at the end, ms
    /// (configured, or estimated; 0 while unknown).
    pub mag_delay_ms: f64,
    /// Whether `mag_delay_ms` was configured, estimated, or is not known yet.
    pub mag_delay: String,
    pub outages: Vec<OutageReport>,
    /// The source-set switches commanded, as a live run would have (a
    /// replay takes each as accepted: nobody answers).
    pub source_sets: Vec<SourceSetSwitch>,
    /// `"simstate"` (a tlog's SIMSTATE), `"sim"` (a .bin's SIM) or `"attitude"`.
    pub truth: String,
    pub heading_error_deg: HeadingErrors,
    pub sent_heading_error_deg: SentErrors,
    /// Count per message name of what the bridge would send.
    pub sent: BTreeMap<String, u64>,
    /// Seconds from the first record until the model was first ready.
    pub time_to_ready_s: Option<f64>,
    /// Samples and sent headings with no truth near their time (gaps in the log).
    pub unscored: u64,
    pub tlog: TlogStats,
    pub counters: Counters,
}

impl Report {
    /// The short human summary printed on stdout.
    pub fn human(&self) -> String {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}°"));
        let e = &self.heading_error_deg;
        let mut s = format!(
            "{}: {} messages over {:.1} s ({} bytes skipped, {} CRC errors), model {}\n",
            self.log,
            self.messages,
            self.duration_s,
            self.skipped_bytes,
            self.crc_errors,
            self.model
        );
        s += &format!(
            "  magnetometer samples {}, trained on {}, ready after {}\n",
            self.mag_samples,
            self.training_samples,
            self.time_to_ready_s
                .map_or("never".to_string(), |t| format!("{t:.1} s"))
        );
        let c = &self.counters;
        s += &format!(
            "  magnetometer delay {:.0} ms ({}), {} repeated vectors dropped, {} samples refused for an uncertain reference\n",
            self.mag_delay_ms, self.mag_delay, c.mag_repeated, c.training_skipped_reference_sigma
        );
        let refused = c.attitude_jumps
            + c.mag_skipped_implausible_field
            + c.gps_position_jumps
            + c.reference_steps_followed
            + c.reference_steps_ignored;
        if refused > 0 {
            s += &format!(
                "  training gate: {} attitude jumps ({} samples not trained on, lasting steps followed {} / taken out {}), \
                 {} implausible fields, {} GPS position jumps ({} samples not trained on)\n",
                c.attitude_jumps,
                c.training_skipped_attitude_jump,
                c.reference_steps_followed,
                c.reference_steps_ignored,
                c.mag_skipped_implausible_field,
                c.gps_position_jumps,
                c.training_skipped_gps_jump,
            );
        }
        s += &format!("  heading error against {} (RMS / max):\n", self.truth);
        s += &format!(
            "    with GPS     raw {} / {}   compensated {} / {}   (n = {})\n",
            f(e.raw.train.rms),
            f(e.raw.train.max_abs),
            f(e.compensated.train.rms),
            f(e.compensated.train.max_abs),
            e.raw.train.n
        );
        s += &format!(
            "    GPS outage   raw {} / {}   compensated {} / {}   (n = {})\n",
            f(e.raw.outage.rms),
            f(e.raw.outage.max_abs),
            f(e.compensated.outage.rms),
            f(e.compensated.outage.max_abs),
            e.raw.outage.n
        );
        let se = &self.sent_heading_error_deg;
        s += &format!(
            "    sent         {} / {}   (n = {}, within 1σ {}, 2σ {})\n",
            f(se.summary.rms),
            f(se.summary.max_abs),
            se.summary.n,
            se.within_1sigma
                .map_or("-".into(), |v| format!("{:.0} %", v * 100.0)),
            se.within_2sigma
                .map_or("-".into(), |v| format!("{:.0} %", v * 100.0)),
        );
        if self.outages.is_empty() {
            s += "  outages: none (try --outage START:END)\n";
        }
        for o in &self.outages {
            s += &format!(
                "  outage {:.1}–{:.1} s: {}\n",
                o.start_s,
                o.end_s,
                match &o.not_ready_reason {
                    None => format!("{} headings sent", o.sent),
                    Some(r) => format!("no heading sent: model not ready ({r})"),
                }
            );
        }
        if !self.source_sets.is_empty() {
            let sets: Vec<String> = self
                .source_sets
                .iter()
                .map(|x| format!("set {} at {:.1} s", x.set, x.log_s))
                .collect();
            s += &format!("  EKF source {}\n", sets.join(", "));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_in_degrees() {
        let mut s = ErrorStats::default();
        for d in [1.0f64, -1.0, 3.0, -3.0] {
            s.add(d.to_radians());
        }
        let m = s.summary();
        assert_eq!(m.n, 4);
        assert!(m.mean.unwrap().abs() < 1e-12);
        assert!((m.rms.unwrap() - 5f64.sqrt()).abs() < 1e-9);
        assert!((m.max_abs.unwrap() - 3.0).abs() < 1e-9);
        assert_eq!(ErrorStats::default().summary().rms, None);
    }
}
