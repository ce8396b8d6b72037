//! Every input a fuzz target ever crashed or hung on, kept in
//! `fuzz/regressions/<target>/`, through the same harness function the
//! target runs (`tests/it/harness.rs`): a normal test, so each fixed bug
//! stays fixed on stable Rust without the fuzz toolchain.

use crate::harness;

use std::path::Path;

fn run_all(target: &str, harness: fn(&[u8])) -> usize {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/regressions")
        .join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.file_name().is_some_and(|n| n != ".gitkeep"))
        .collect();
    files.sort();
    for f in &files {
        let bytes = std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        eprintln!("{}", f.display());
        harness(&bytes);
    }
    files.len()
}

#[test]
fn tlog_regressions() {
    run_all("tlog", harness::tlog);
}

#[test]
fn core_regressions() {
    run_all("core", |b| {
        harness::core(b);
    });
}

#[test]
fn config_regressions() {
    run_all("config", harness::config);
}

#[test]
fn binlog_regressions() {
    run_all("binlog", harness::binlog);
}

/// The harnesses themselves on inputs that must pass: empty, and a slice of a
/// real log (tlog and, with its length prefix, core), so that a harness that
/// panics on good input is caught here, not only under the fuzzer.
#[test]
fn the_harnesses_pass_on_good_input() {
    let log =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl-logs/car-loop_seed1.tlog"))
            .unwrap();
    let slice = &log[..60_000];
    harness::tlog(&[]);
    harness::tlog(slice);
    assert_eq!(harness::core(&[]), 0);
    let mut input = (slice.len() as u16).to_be_bytes().to_vec();
    input.extend_from_slice(slice);
    // No choices: the default send policy ("auto") on this ArduPilot log
    // streams the heading once the model is ready, about 25 s in: the last
    // few seconds of the slice carry headings, each checked.
    assert!(harness::core(&input) > 0);
    // Choices: the paper model, send always, ready at once, no wavelet, no
    // forced outage: headings go out, and each is checked.
    let mut ready = input.clone();
    ready.extend_from_slice(&[1, 1, 1, 0, 0]);
    assert!(harness::core(&ready) > 100, "{}", harness::core(&ready));
    input.extend_from_slice(&[7, 1, 1, 0, 3, 9, 4, 2, 2, 5, 0xff, 6, 1]);
    harness::core(&input);
    harness::config(b"");
    harness::config(magbridge::config::DEFAULT_TOML.as_bytes());
    harness::config(b"[output]\nrate_hz = 0\n");
    let bin = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl-logs/car-loop_seed1_gpsloss.bin"),
    )
    .unwrap();
    harness::binlog(&[]);
    harness::binlog(&bin[..60_000]);
}
