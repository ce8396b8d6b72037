//! The compensators against each other on seeded simulated logs: each meets
//! an outage bound, and the field calibration recovers the simulator's iron.

use std::path::{Path, PathBuf};

use magbridge::config::Config;
use magbridge::core::bridge::{Bridge, NoObserver};
use magbridge::replay::{replay, ReplayOptions};
use magbridge::sim::{simulate, Scenario, SimOptions};
use magbridge::tlog::{TlogReader, TlogWriter};
use nalgebra::Matrix3;

fn log(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl-logs")
        .join(name)
}

fn config(model: &str) -> Config {
    let text = format!("[compensator]\nmodel = \"{model}\"\n");
    match Config::from_toml_str(&text, Path::new("test.toml")) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    }
}

/// Outage RMS (degrees) of the compensated heading, last 200 s of the 600 s log masked.
fn outage_rms(model: &str, name: &str) -> f64 {
    let opts = ReplayOptions {
        outages: vec![(400.0, 601.0)],
        ..Default::default()
    };
    let r = replay(&config(model), &log(name), &opts).unwrap();
    r.heading_error_deg.compensated.outage.rms.unwrap()
}

#[test]
fn each_model_meets_its_outage_bound_on_the_simulated_logs() {
    // (model, car-loop, copter-survey, plane-orbit): bounds about 1.3–1.5×
    // what each reaches (raw 7.0 / 11.0 / 7.6°).
    let bounds = [
        ("raw", 7.5, 11.5, 8.0),
        ("paper", 1.2, 4.0, 8.0),
        ("deviation5", 1.1, 4.2, 6.0),
        ("field", 0.9, 1.3, 1.1),
        ("hybrid", 1.2, 1.3, 1.0),
        ("residual", 1.1, 1.0, 0.9),
    ];
    for (model, car, copter, plane) in bounds {
        for (name, bound) in [
            ("car-loop_seed1.tlog", car),
            ("copter-survey_seed1.tlog", copter),
            ("plane-orbit_seed1.tlog", plane),
        ] {
            let rms = outage_rms(model, name);
            assert!(rms <= bound, "{model} on {name}: {rms:.2}° > {bound}°");
        }
    }
}

#[test]
fn field_calibration_recovers_the_simulators_hard_and_soft_iron() {
    let opts = SimOptions {
        scenario: Scenario::CopterSurvey,
        seconds: None,
        seed: 3,
        outages: vec![],
        anomalies: Vec::new(),
        ..Default::default()
    };
    let mut w = TlogWriter::new(Vec::new());
    let truth = simulate(&opts, &mut w).unwrap();
    let bytes = w.finish().unwrap();
    let mut bridge = Bridge::new(&config("field"));
    let records = TlogReader::new(&bytes[..]).map(|r| {
        let r = r.unwrap();
        (r.time_usec, r.frame)
    });
    magbridge::replay::play(&mut bridge, records, &mut NoObserver);
    let cal = bridge.calibration().unwrap();
    let s = Matrix3::from_fn(|r, c| cal.soft_iron[r][c]);
    let s_true = Matrix3::from_fn(|r, c| truth.soft_iron[r][c]);
    let sst = s * s.transpose() - s_true * s_true.transpose();
    let hard_err: Vec<f64> = (0..3)
        .map(|r| cal.hard_iron_mgauss[r] - truth.hard_iron_mgauss[r])
        .collect();
    eprintln!(
        "hard {:?} vs {:?} (drift max {:?}); S·Sᵀ error max {:.4}; S error max {:.4}; current {:?} vs {:?}",
        cal.hard_iron_mgauss,
        truth.hard_iron_mgauss,
        truth.mag_drift_max_mgauss,
        sst.abs().max(),
        (s - s_true).abs().max(),
        cal.current_mgauss_per_a,
        truth.current_mgauss_per_a
    );
    assert!(
        hard_err.iter().all(|e| e.abs() < HARD_TOL_MG),
        "{hard_err:?}"
    );
    assert!(sst.abs().max() < SST_TOL, "{sst}");
    // Against the reference heading the rotation is observed too: S itself.
    assert!((s - s_true).abs().max() < S_TOL, "{s} vs {s_true}");
}

/// Chosen from what the fit reaches on this seed (hard iron within 13 mG,
/// S·Sᵀ within 0.051, S within 0.025) with some margin. The simulator's
/// drift (≤ 4.5 mG here) does not explain the rest; the error of the
/// reference attitude (ATTITUDE, not the truth) and the confounding of hard
/// iron with the vertical columns of S at 10–25° of tilt are the likely
/// remainder, not separated yet.
const HARD_TOL_MG: f64 = 20.0;
const SST_TOL: f64 = 0.08;
const S_TOL: f64 = 0.04;
