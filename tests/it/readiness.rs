//! Readiness from the model's own predicted uncertainty, through replay: a
//! fixed wing that has seen its field at several bank angles sends long
//! before it has flown every heading, and the time to ready is reported.

use magbridge::config::Config;
use magbridge::replay::{replay, ReplayOptions};
use magbridge::sim::{simulate, Scenario, SimOptions};
use magbridge::tlog::TlogWriter;

/// A 180 s fixed-wing log (a straight leg of 15–25 s, then orbits of 13–22
/// s each), its last 30 % masked as an outage, replayed with the default model.
fn plane_orbit(seed: u64) -> magbridge::replay::report::Report {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("plane.tlog");
    let opts = SimOptions {
        scenario: Scenario::PlaneOrbit,
        seconds: Some(180.0),
        seed,
        outages: vec![],
        anomalies: vec![],
        ..Default::default()
    };
    let mut w = TlogWriter::new(std::fs::File::create(&path).unwrap());
    simulate(&opts, &mut w).unwrap();
    w.finish().unwrap();
    let replay_opts = ReplayOptions {
        outages: vec![(126.0, 181.0)],
        ..Default::default()
    };
    replay(&Config::default(), &path, &replay_opts).unwrap()
}

#[test]
fn given_a_short_plane_orbit_log_when_gps_is_masked_then_heading_is_sent_within_half_the_raw_error()
{
    for seed in [5, 6, 7] {
        let r = plane_orbit(seed);
        let ready = r.time_to_ready_s.unwrap();
        // The first straight leg and one orbit: 25 s + 22 s at most.
        assert!(ready < 47.0, "seed {seed}: ready after {ready} s");
        let raw = r.heading_error_deg.raw.outage.rms.unwrap();
        let sent = r.sent_heading_error_deg.summary.rms.unwrap();
        let n = r.sent.get("VISION_POSITION_ESTIMATE").copied().unwrap_or(0);
        eprintln!("seed {seed}: ready {ready:.1} s, raw {raw:.2}°, sent {sent:.2}° ({n})");
        assert!(n > 500, "seed {seed}: {n} headings sent in 54 s");
        assert!(
            sent < 0.5 * raw,
            "seed {seed}: sent {sent:.2}° vs raw {raw:.2}°"
        );
    }
}
