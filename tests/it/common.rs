//! A simulated log played through the bridge core, with what it sent and
//! the truth (shared by the integration tests that score sent headings).

#![allow(dead_code)] // each test module uses its own part

use magbridge::config::Config;
use magbridge::core::bridge::{Bridge, Counters, Event, Observer};
use magbridge::estimator::angle;
use magbridge::sim::{simulate, SimOptions};
use magbridge::tlog::{TlogReader, TlogWriter};

/// Events with the log time (seconds from the first record) they came at.
#[derive(Default)]
pub struct Recorder {
    log_s: f64,
    truth: Vec<(f64, f64)>,
    /// (core time, log time, yaw, variance).
    pub sent: Vec<(f64, f64, f64, f64)>,
}

impl Observer for Recorder {
    fn event(&mut self, e: &Event) {
        match *e {
            Event::Truth { t_s, yaw_rad, .. } => self.truth.push((t_s, yaw_rad)),
            Event::Sent {
                t_s,
                yaw_rad,
                variance_rad2,
            } => self.sent.push((t_s, self.log_s, yaw_rad, variance_rad2)),
            _ => {}
        }
    }
}

impl Recorder {
    /// The true yaw at core time `t_s`, interpolated on the circle.
    pub fn truth_at(&self, t_s: f64) -> Option<f64> {
        let i = self.truth.partition_point(|&(t, _)| t <= t_s);
        let (&(t0, y0), &(t1, y1)) = (self.truth.get(i.checked_sub(1)?)?, self.truth.get(i)?);
        Some(angle::lerp(y0, y1, (t_s - t0) / (t1 - t0)))
    }

    /// Every sent heading as (log time, error against the truth, σ), rad.
    pub fn scored(&self) -> Vec<(f64, f64, f64)> {
        self.sent
            .iter()
            .filter_map(|&(t, log_s, yaw, var)| {
                self.truth_at(t)
                    .map(|truth| (log_s, angle::diff(yaw, truth), var.sqrt()))
            })
            .collect()
    }
}

/// Simulates `opts` and plays it through a bridge built from `cfg`.
pub fn play(opts: &SimOptions, cfg: &Config) -> (Recorder, Counters) {
    play_log(&simulated(opts), cfg)
}

/// The simulated run as a tlog.
pub fn simulated(opts: &SimOptions) -> Vec<u8> {
    let mut w = TlogWriter::new(Vec::new());
    simulate(opts, &mut w).unwrap();
    w.finish().unwrap()
}

/// A tlog through the core, every event recorded.
pub fn play_log(bytes: &[u8], cfg: &Config) -> (Recorder, Counters) {
    let mut bridge = Bridge::new(cfg);
    let (mut rec, mut out) = (Recorder::default(), Vec::new());
    let mut first = None;
    for r in TlogReader::new(&bytes[..]) {
        let r = r.unwrap();
        let Ok(msg) = r.frame.parse() else { continue };
        rec.log_s = (r.time_usec - *first.get_or_insert(r.time_usec)) as f64 * 1e-6;
        bridge.handle(r.time_usec, &r.frame.header(), &msg, &mut out, &mut rec);
        out.clear();
    }
    (rec, bridge.counters())
}

/// An ArduPilot compass 1 calibration with these offsets (mG), the same
/// diagonal on every axis (0 is how an autopilot says "unset", read as 1),
/// no off-diagonal, no motor compensation: its 14 `COMPASS_*` parameters.
pub fn compass_calibration(offsets_mgauss: [f32; 3], diagonal: f32) -> Vec<(&'static str, f32)> {
    let [x, y, z] = offsets_mgauss;
    let mut p = vec![
        ("COMPASS_OFS_X", x),
        ("COMPASS_OFS_Y", y),
        ("COMPASS_OFS_Z", z),
    ];
    p.extend(["COMPASS_DIA_X", "COMPASS_DIA_Y", "COMPASS_DIA_Z"].map(|n| (n, diagonal)));
    p.extend(
        [
            "COMPASS_ODI_X",
            "COMPASS_ODI_Y",
            "COMPASS_ODI_Z",
            "COMPASS_MOT_X",
            "COMPASS_MOT_Y",
            "COMPASS_MOT_Z",
            "COMPASS_SCALE",
            "COMPASS_MOTCT",
        ]
        .map(|n| (n, 0.0)),
    );
    p
}

/// Runs the built binary with `args`.
pub fn magbridge(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(args)
        .output()
        .expect("run magbridge")
}

/// A person's error: exit code 2, one line naming `needle`, no panic.
pub fn assert_exit2_naming(o: &std::process::Output, needle: &str) {
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "stderr: {e}");
    assert!(e.contains(needle), "{needle:?} not in {e:?}");
    assert!(!e.contains("panicked"), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "one line expected: {e:?}");
}

/// `n` bytes of xorshift noise from `seed`: a file that is nothing at all.
pub fn random_bytes(mut seed: u64, n: usize) -> Vec<u8> {
    (0..n)
        .map(|_| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 24) as u8
        })
        .collect()
}
