//! A magnetic anomaly during a GPS outage: the variance
//! sent inflates, output stops while the field is far off, and resumes
//! after; what the anomaly adds to any heading sent in or near it is
//! within 3σ.

use crate::common;

use std::path::Path;

use magbridge::config::Config;
use magbridge::estimator::angle;
use magbridge::sim::{Anomaly, Scenario, SimOptions};

use common::{play, Recorder};

const OUTAGE: (f64, f64) = (400.0, 600.0);
const ANOMALY: Anomaly = Anomaly {
    start_s: 450.0,
    end_s: 490.0,
    strength_mgauss: 150.0,
};

fn run(model: &str, anomalies: Vec<Anomaly>) -> (Recorder, magbridge::core::bridge::Counters) {
    let opts = SimOptions {
        scenario: Scenario::CarLoop,
        seconds: None,
        seed: 4,
        outages: vec![OUTAGE],
        anomalies,
        ..Default::default()
    };
    let text = format!("[compensator]\nmodel = \"{model}\"\n");
    let cfg = Config::from_toml_str(&text, Path::new("test.toml")).unwrap();
    play(&opts, &cfg)
}

#[test]
fn an_anomaly_in_an_outage_inflates_then_stops_then_resumes_and_never_lies() {
    for model in ["paper", "field"] {
        let (rec, counters) = run(model, vec![ANOMALY]);
        // The same run without the anomaly: the error it would have had.
        let (clean, _) = run(model, vec![]);
        assert!(
            counters.anomaly_inflated > 0 && counters.anomaly_stopped > 0,
            "{model}: {counters:?}"
        );
        let in_window = |lo: f64, hi: f64| {
            rec.sent
                .iter()
                .filter(move |s| s.1 >= lo && s.1 < hi)
                .copied()
        };
        let var_before: Vec<f64> = in_window(420.0, 450.0).map(|s| s.3).collect();
        let typical = var_before.iter().sum::<f64>() / var_before.len() as f64;
        let peak = in_window(ANOMALY.start_s, ANOMALY.end_s + 10.0)
            .map(|s| s.3)
            .fold(0.0, f64::max);
        assert!(peak > 10.0 * typical, "{model}: {peak} vs {typical}");
        // The field is far off around the middle of the window: a gap.
        let mut times = vec![ANOMALY.start_s];
        times.extend(in_window(ANOMALY.start_s, ANOMALY.end_s).map(|s| s.1));
        times.push(ANOMALY.end_s);
        let gap = times.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
        assert!(gap > 5.0, "{model}: longest gap {gap} s");
        // And output resumes.
        assert!(
            in_window(ANOMALY.end_s + 10.0, OUTAGE.1).count() > 500,
            "{model}: no output after the anomaly"
        );
        // The variance outside anomalies is the model's own; on this seed
        // the outage's error already reaches about 3σ before the anomaly.
        // What the anomaly adds must be covered: against the same heading
        // without it, no sent heading in or after it is off by more than 3σ.
        let clean_at = |t: f64| {
            let i = clean.sent.partition_point(|s| s.0 < t - 1e-6);
            clean
                .sent
                .get(i)
                .filter(|s| (s.0 - t).abs() < 1e-6)
                .map(|s| s.2)
        };
        let mut worst: f64 = 0.0;
        let mut compared = 0;
        for (t, _, yaw, var) in in_window(ANOMALY.start_s, ANOMALY.end_s + 15.0) {
            let Some(without) = clean_at(t) else { continue };
            let added = angle::diff(yaw, without).abs();
            let sigma = var.sqrt();
            assert!(
                added <= 3.0 * sigma,
                "{model}: the anomaly moved a sent heading {:.2}° with σ {:.2}°",
                added.to_degrees(),
                sigma.to_degrees()
            );
            worst = worst.max(added / sigma);
            compared += 1;
        }
        assert!(compared > 100, "{model}: {compared} headings compared");
        eprintln!(
            "{model}: {counters:?}; σ peak {:.1}° vs {:.2}° before; the anomaly's worst {worst:.2}σ",
            peak.sqrt().to_degrees(),
            typical.sqrt().to_degrees(),
        );
    }
}
