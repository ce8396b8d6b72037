//! `magbridge evaluate`: every log with every model, in one table. Logs run
//! in parallel over the cores; a log without an outage of its own gets its
//! tail masked as one.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use serde::Serialize;

use crate::config::{Config, ModelKind};
use crate::replay::{replay, ReplayError, ReplayOptions};

/// One log replayed with one model.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRow {
    pub log: String,
    pub model: String,
    /// The outage windows scored: the log's own, or the masked tail.
    pub outages: Vec<(f64, f64)>,
    pub masked_tail: bool,
    /// Raw heading error in the outages, degrees.
    pub raw_rms: Option<f64>,
    /// The model's per-sample prediction in the outages, degrees.
    pub outage_rms: Option<f64>,
    pub outage_max: Option<f64>,
    /// What was sent (VISION_POSITION_ESTIMATE yaw), degrees.
    pub sent_rms: Option<f64>,
    pub sent_max: Option<f64>,
    pub sent: u64,
    pub within_1sigma: Option<f64>,
    pub within_2sigma: Option<f64>,
    pub time_to_ready_s: Option<f64>,
}

/// Parses `raw,paper,field`.
///
/// # Errors
/// A name that is not a model, with the accepted names.
pub fn parse_models(s: &str) -> Result<Vec<ModelKind>, String> {
    s.split(',')
        .map(str::trim)
        .filter(|n| !n.is_empty())
        .map(|n| {
            serde_json::from_value(serde_json::Value::String(n.to_string())).map_err(|_| {
                let names: Vec<&str> = ModelKind::ALL.iter().map(|m| m.name()).collect();
                format!("{n:?} is not a model: expected some of {}", names.join(","))
            })
        })
        .collect()
}

fn one(
    cfg: &Config,
    log: &Path,
    model: ModelKind,
    outages: &[(f64, f64)],
    masked: bool,
) -> Result<EvalRow, ReplayError> {
    let mut cfg = cfg.clone();
    cfg.compensator.model = model;
    let opts = ReplayOptions {
        outages: if masked { outages.to_vec() } else { Vec::new() },
        ..Default::default()
    };
    let r = replay(&cfg, log, &opts)?;
    let e = &r.heading_error_deg;
    let s = &r.sent_heading_error_deg;
    Ok(EvalRow {
        log: log.display().to_string(),
        model: model.name().to_string(),
        outages: r.outages.iter().map(|o| (o.start_s, o.end_s)).collect(),
        masked_tail: masked,
        raw_rms: e.raw.outage.rms,
        outage_rms: e.compensated.outage.rms,
        outage_max: e.compensated.outage.max_abs,
        sent_rms: s.summary.rms,
        sent_max: s.summary.max_abs,
        sent: r.sent.get("VISION_POSITION_ESTIMATE").copied().unwrap_or(0),
        within_1sigma: s.within_1sigma,
        within_2sigma: s.within_2sigma,
        time_to_ready_s: r.time_to_ready_s,
    })
}

/// Replays each log with each model. Rows come log by log, in the order given.
///
/// # Errors
/// The first log that cannot be replayed.
pub fn evaluate(
    cfg: &Config,
    logs: &[PathBuf],
    models: &[ModelKind],
    mask_tail: f64,
) -> Result<Vec<EvalRow>, ReplayError> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, Result<Vec<EvalRow>, ReplayError>)>> = Mutex::new(Vec::new());
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(logs.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(log) = logs.get(i) else { break };
                let rows = evaluate_log(cfg, log, models, mask_tail);
                if let Ok(mut r) = results.lock() {
                    r.push((i, rows));
                }
            });
        }
    });
    let mut results = results.into_inner().unwrap_or_default();
    results.sort_by_key(|(i, _)| *i);
    let mut rows = Vec::new();
    for (_, r) in results {
        rows.extend(r?);
    }
    Ok(rows)
}

fn evaluate_log(
    cfg: &Config,
    log: &Path,
    models: &[ModelKind],
    mask_tail: f64,
) -> Result<Vec<EvalRow>, ReplayError> {
    // A first pass says whether the log has an outage of its own, and how long it is.
    let mut probe = cfg.clone();
    probe.compensator.model = ModelKind::Raw;
    let r = replay(&probe, log, &ReplayOptions::default())?;
    let masked = r.outages.is_empty();
    let window = vec![(r.duration_s * (1.0 - mask_tail), r.duration_s + 1.0)];
    models
        .iter()
        .map(|&m| one(cfg, log, m, &window, masked))
        .collect()
}

/// The table, one row per log and model, as Markdown.
pub fn table(rows: &[EvalRow]) -> String {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
    let p = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.0} %", x * 100.0));
    let mut s = String::from(
        "| log | model | outage (s) | raw RMS | outage RMS | outage max | sent RMS / max | sent | within 1σ / 2σ | ready after (s) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let name = Path::new(&r.log)
            .file_name()
            .map_or(r.log.clone(), |n| n.to_string_lossy().into_owned());
        let windows: Vec<String> = r
            .outages
            .iter()
            .map(|(a, b)| format!("{a:.0}–{b:.0}{}", if r.masked_tail { "*" } else { "" }))
            .collect();
        s += &format!(
            "| {name} | {} | {} | {} | {} | {} | {} / {} | {} | {} / {} | {} |\n",
            r.model,
            if windows.is_empty() {
                "-".into()
            } else {
                windows.join(", ")
            },
            f(r.raw_rms),
            f(r.outage_rms),
            f(r.outage_max),
            f(r.sent_rms),
            f(r.sent_max),
            r.sent,
            p(r.within_1sigma),
            p(r.within_2sigma),
            f(r.time_to_ready_s),
        );
    }
    s += "\n(* = tail masked as an outage: the log has none of its own)\n";
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_lists_parse_and_name_what_is_accepted() {
        assert_eq!(
            parse_models("raw, paper,field"),
            Ok(vec![ModelKind::Raw, ModelKind::Paper, ModelKind::Field])
        );
        let e = parse_models("raw,magic").unwrap_err();
        assert!(e.contains("magic") && e.contains("deviation5"), "{e}");
    }
}
