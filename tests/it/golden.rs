//! Golden outputs: what the bridge sends on the bundled logs (the heading
//! and its σ, one a second of core time), kept in `tests/golden/` and
//! compared with a tolerance, as PX4 keeps its replay trajectories. A change
//! in the estimator shows here before it shows in a table; when it is
//! intended, `scripts/bless_golden.sh` writes the files again and the diff
//! goes into the commit with the reason.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use magbridge::config::Config;
use magbridge::core::bridge::{Bridge, Event, Observer};
use magbridge::estimator::angle;
use magbridge::tlog::TlogReader;

/// Largest difference accepted, degrees: far above what another libm or
/// optimiser gives, far below what any change to the estimator does.
const YAW_TOLERANCE_DEG: f64 = 0.02;
const SIGMA_TOLERANCE_DEG: f64 = 0.02;

/// (log, outage windows forced as in `replay --outage`).
const LOGS: &[(&str, &[(f64, f64)])] = &[
    ("car-loop_seed1.tlog", &[(420.0, 600.0)]),
    ("car-loop_seed2_gpsloss.tlog", &[]),
    ("copter-survey_seed1.tlog", &[(420.0, 600.0)]),
    ("figure8_seed1.tlog", &[(420.0, 600.0)]),
    ("plane-orbit_seed1.tlog", &[(420.0, 600.0)]),
    ("codelever_copter_2013-10-13_1658.tlog", &[]),
];

/// Sent headings, the first of each whole second of core time.
#[derive(Default)]
struct Golden {
    rows: Vec<(f64, f64, f64)>,
}

impl Observer for Golden {
    fn event(&mut self, e: &Event) {
        if let Event::Sent {
            t_s,
            yaw_rad,
            variance_rad2,
        } = *e
        {
            let new_second = self.rows.last().is_none_or(|r| t_s.floor() > r.0.floor());
            if new_second {
                self.rows.push((
                    t_s,
                    angle::wrap_2pi(yaw_rad).to_degrees(),
                    variance_rad2.sqrt().to_degrees(),
                ));
            }
        }
    }
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn sent_on(log: &str, outages: &[(f64, f64)]) -> Vec<(f64, f64, f64)> {
    let bytes = std::fs::read(root().join("sitl-logs").join(log)).unwrap();
    let mut bridge = Bridge::new(&Config::embedded());
    bridge.set_forced_outages(outages.to_vec());
    let mut g = Golden::default();
    let records = TlogReader::new(&bytes[..]).map_while(Result::ok);
    magbridge::replay::play(&mut bridge, records.map(|r| (r.time_usec, r.frame)), &mut g);
    g.rows
}

fn to_csv(rows: &[(f64, f64, f64)]) -> String {
    let mut s = String::from("t_s,yaw_deg,sigma_deg\n");
    for (t, y, sd) in rows {
        let _ = writeln!(s, "{t:.3},{y:.4},{sd:.4}");
    }
    s
}

fn from_csv(text: &str) -> Vec<(f64, f64, f64)> {
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<f64> = l.split(',').filter_map(|x| x.parse().ok()).collect();
            (v.len() == 3).then(|| (v[0], v[1], v[2]))
        })
        .collect()
}

#[test]
fn the_sent_headings_on_the_bundled_logs_match_their_golden_copies() {
    let bless = std::env::var_os("MAGBRIDGE_BLESS").is_some();
    let dir = root().join("tests/golden");
    let mut problems = Vec::new();
    for (log, outages) in LOGS {
        let rows = sent_on(log, outages);
        assert!(rows.len() > 20, "{log}: only {} headings sent", rows.len());
        let path = dir.join(log.replace(".tlog", ".csv"));
        if bless {
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(&path, to_csv(&rows)).unwrap();
            println!("{}: {} rows written", path.display(), rows.len());
            continue;
        }
        let want = match std::fs::read_to_string(&path) {
            Ok(t) => from_csv(&t),
            Err(e) => panic!(
                "{}: {e} (scripts/bless_golden.sh writes it)",
                path.display()
            ),
        };
        if want.len() != rows.len() {
            problems.push(format!(
                "{log}: {} headings, golden has {}",
                rows.len(),
                want.len()
            ));
            continue;
        }
        let (mut worst_yaw, mut worst_sigma) = (0.0f64, 0.0f64);
        let mut first = None;
        for (got, want) in rows.iter().zip(&want) {
            let dy = angle::diff(got.1.to_radians(), want.1.to_radians())
                .to_degrees()
                .abs();
            let ds = (got.2 - want.2).abs();
            let dt = (got.0 - want.0).abs();
            worst_yaw = worst_yaw.max(dy);
            worst_sigma = worst_sigma.max(ds);
            if first.is_none() && (dy > YAW_TOLERANCE_DEG || ds > SIGMA_TOLERANCE_DEG || dt > 1e-3)
            {
                first = Some(format!(
                    "at {:.3} s: yaw {:.4}° (golden {:.4}°), σ {:.4}° (golden {:.4}°)",
                    got.0, got.1, want.1, got.2, want.2
                ));
            }
        }
        println!(
            "{log}: {} headings, largest difference yaw {worst_yaw:.5}°, σ {worst_sigma:.5}°",
            rows.len()
        );
        if let Some(f) = first {
            problems.push(format!("{log}: {f}"));
        }
    }
    assert!(
        problems.is_empty(),
        "the sent headings changed (if intended: scripts/bless_golden.sh):\n{}",
        problems.join("\n")
    );
}
