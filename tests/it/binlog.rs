//! Onboard logs (DataFlash `.bin`): the bundled one replays with exact counts,
//! agrees with the tlog of the same simulated run, a truncated copy reads to
//! where it ends, bad files fail with one line, `evaluate` takes both kinds,
//! and no byte sequence makes the reader panic.

use std::path::{Path, PathBuf};

use magbridge::config::Config;
use magbridge::replay::{replay, report::Report, ReplayOptions};
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::TlogWriter;
use proptest::prelude::*;

use crate::common::{assert_exit2_naming, magbridge, random_bytes};
use crate::harness;

/// `magbridge simulate --scenario car-loop --seed 1 --seconds 300 --outage 240:300 --format bin`
const FIXTURE: &str = "car-loop_seed1_gpsloss.bin";

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl-logs")
        .join(FIXTURE)
}

fn fixture_options() -> SimOptions {
    SimOptions {
        scenario: Scenario::CarLoop,
        seconds: Some(300.0),
        seed: 1,
        outages: vec![(240.0, 300.0)],
        ..Default::default()
    }
}

fn run(path: &Path) -> Report {
    replay(&Config::embedded(), path, &ReplayOptions::default()).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn the_bundled_bin_replays_with_exact_counts_and_meets_the_bounds() {
    let r = run(&fixture());
    let sent = r.sent.get("VISION_POSITION_ESTIMATE").copied();
    assert_eq!(
        (
            r.messages,
            r.skipped_bytes,
            r.mag_samples,
            r.training_samples,
            sent
        ),
        (15012, 0, 3000, 2300, Some(2751))
    );
    assert_eq!(r.truth, "sim");
    // The GPS loss in the log (Status 1 from 240 s) is found from GPS itself.
    assert_eq!(r.outages.len(), 1);
    let o = &r.outages[0];
    assert!(
        (o.start_s - 240.0).abs() < 0.3 && o.ready && o.sent == 599,
        "{o:?}"
    );
    let e = &r.heading_error_deg;
    assert!(e.raw.outage.rms.unwrap() >= 4.0, "{:?}", e.raw.outage);
    assert!(
        e.compensated.outage.rms.unwrap() <= 1.5,
        "{:?}",
        e.compensated.outage
    );
    let s = r.sent_heading_error_deg.summary;
    assert!(s.rms.unwrap() <= 0.5 && s.max_abs.unwrap() <= 1.0, "{s:?}");
}

/// The fixture is what the simulator writes today: a change to the writer
/// must come with a new fixture (and this test says so), not drift apart.
#[test]
fn the_fixture_is_what_the_simulator_writes() {
    let (_, bytes) = sim::simulate_bin(&fixture_options(), Vec::new()).unwrap();
    let shipped = std::fs::read(fixture()).unwrap();
    assert!(
        bytes == shipped,
        "sitl-logs/{FIXTURE} differs from the simulator's output: remake it with the command in sitl-logs/README.md"
    );
}

/// The same run as a tlog and as a .bin scores within a few hundredths of a
/// degree. They differ, a little, because the .bin has ArduPilot's precision
/// (ATT and SIM in centidegrees, GPS accuracy in centimetres), ATTITUDE's
/// body rates come from the IMU logged with the compass rather than from the
/// attitude's own instant, the record times have no transport jitter, and
/// there is no GLOBAL_POSITION_INT.
#[test]
fn the_bin_and_the_tlog_of_one_run_agree() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = TlogWriter::new(Vec::new());
    sim::simulate(&fixture_options(), &mut w).unwrap();
    let tlog = dir.path().join("run.tlog");
    std::fs::write(&tlog, w.finish().unwrap()).unwrap();
    let (t, b) = (run(&tlog), run(&fixture()));
    assert_eq!(t.truth, "simstate");
    assert_eq!(
        (t.mag_samples, t.training_samples, t.outages.len()),
        (b.mag_samples, b.training_samples, b.outages.len())
    );
    assert!((t.duration_s - b.duration_s).abs() < 0.01);
    assert!((t.outages[0].start_s - b.outages[0].start_s).abs() < 0.01);
    assert_eq!(t.outages[0].sent, b.outages[0].sent);
    let pairs = [
        (
            t.heading_error_deg.raw.outage,
            b.heading_error_deg.raw.outage,
        ),
        (
            t.heading_error_deg.compensated.train,
            b.heading_error_deg.compensated.train,
        ),
        (
            t.heading_error_deg.compensated.outage,
            b.heading_error_deg.compensated.outage,
        ),
        (
            t.sent_heading_error_deg.summary,
            b.sent_heading_error_deg.summary,
        ),
    ];
    for (a, c) in pairs {
        assert_eq!(a.n, c.n);
        let (ra, rc) = (a.rms.unwrap(), c.rms.unwrap());
        assert!((ra - rc).abs() < 0.01, "RMS {ra} (tlog) vs {rc} (bin)");
        let (ma, mc) = (a.max_abs.unwrap(), c.max_abs.unwrap());
        assert!((ma - mc).abs() < 0.05, "max {ma} (tlog) vs {mc} (bin)");
    }
}

#[test]
fn a_bin_cut_mid_record_replays_to_where_it_ends() {
    let bytes = std::fs::read(fixture()).unwrap();
    let full = run(&fixture());
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.bin");
    // 300 001 bytes end 23 bytes into a record, half way through the log.
    std::fs::write(&cut, &bytes[..300_001]).unwrap();
    let r = run(&cut);
    assert_eq!(
        (r.messages, r.skipped_bytes, r.mag_samples),
        (7376, 23, 1473)
    );
    assert!(r.messages < full.messages && r.skipped_bytes < 89);
    assert!((r.duration_s - 147.2).abs() < 0.1, "{}", r.duration_s);
    // What was read is what the whole log has up to there.
    assert!(r.training_samples > 1300, "{}", r.training_samples);
    assert_eq!(r.tlog.records, r.messages);
}

#[test]
fn bad_bins_exit_2_with_one_line_naming_the_file() {
    let d = tempfile::tempdir().unwrap();
    let random = random_bytes(0x0bad_b105, 20_000);
    let mut magic_then_garbage = vec![0xA3, 0x95];
    magic_then_garbage.extend_from_slice(&random[..5000]);
    let cases: [(&str, Vec<u8>); 4] = [
        ("empty.bin", Vec::new()),
        ("random.bin", random),
        ("magic-then-garbage.bin", magic_then_garbage),
        ("text.BIN", b"not an onboard log\n".repeat(50)),
    ];
    for (name, bytes) in cases {
        let p = d.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let o = magbridge(&["replay", p.to_str().unwrap()]);
        assert_exit2_naming(&o, name);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains("no DataFlash record") && e.contains("A3 95"),
            "{e}"
        );
    }
}

#[test]
fn evaluate_takes_a_tlog_and_a_bin_together() {
    let tlog = Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl-logs/car-loop_seed1.tlog");
    let bin = fixture();
    let o = magbridge(&[
        "evaluate",
        tlog.to_str().unwrap(),
        bin.to_str().unwrap(),
        "--models",
        "raw,field",
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with("| car-loop"))
        .collect();
    assert_eq!(rows.len(), 4, "{out}");
    assert!(
        rows[0].starts_with("| car-loop_seed1.tlog | raw |"),
        "{out}"
    );
    assert!(
        rows[3].starts_with(&format!("| {FIXTURE} | field |")),
        "{out}"
    );
    // The .bin's own GPS loss is its outage, not a masked tail.
    assert!(rows[3].contains("| 240–300 |"), "{}", rows[3]);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn random_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..4096)) {
        harness::binlog(&data);
    }

    #[test]
    fn random_bytes_after_real_fmts_never_panic(tail in proptest::collection::vec(any::<u8>(), 0..4096)) {
        let mut data = std::fs::read(fixture()).unwrap()[..1000].to_vec();
        data.extend_from_slice(&tail);
        harness::binlog(&data);
    }

    #[test]
    fn a_log_cut_anywhere_never_panics(at in 0usize..40_000) {
        let bytes = std::fs::read(fixture()).unwrap();
        harness::binlog(&bytes[..at]);
    }

    /// Corrupted FMT records: a type, a length, a format character or a
    /// label byte changed (lengths below the header among them).
    #[test]
    fn corrupted_fmt_records_never_panic(
        which in 0usize..10,
        offset in 3usize..89,
        value in any::<u8>(),
    ) {
        let mut data = std::fs::read(fixture()).unwrap()[..20_000].to_vec();
        data[which * 89 + offset] = value;
        harness::binlog(&data);
    }
}
