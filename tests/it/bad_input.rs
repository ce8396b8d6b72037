//! Bad input: exit code 2 and one line naming the file, the key or the value.
//! Never a panic.

use std::path::Path;

use crate::common::{assert_exit2_naming, magbridge, random_bytes};

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn missing_file() {
    let o = magbridge(&["replay", "/nonexistent/x.tlog"]);
    assert_exit2_naming(&o, "/nonexistent/x.tlog");
}

#[test]
fn a_directory() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().to_str().unwrap();
    let o = magbridge(&["replay", p]);
    assert_exit2_naming(&o, "is a directory");
}

#[test]
fn files_without_mavlink() {
    let d = tempfile::tempdir().unwrap();
    let random = random_bytes(0x1234_5678_9abc_def0, 20_000);
    let cases: [(&str, Vec<u8>); 3] = [
        ("empty.tlog", Vec::new()),
        (
            "text.tlog",
            b"hello, this is not a telemetry log\n".repeat(100),
        ),
        ("random.tlog", random),
    ];
    for (name, bytes) in cases {
        let p = d.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let o = magbridge(&["replay", p.to_str().unwrap()]);
        assert_exit2_naming(&o, name);
        assert!(stderr(&o).contains("no MAVLink packet"), "{}", stderr(&o));
    }
}

#[test]
fn config_value_out_of_range_names_file_key_and_range() {
    let d = tempfile::tempdir().unwrap();
    let cfg = d.path().join("x.toml");
    std::fs::write(&cfg, "[output]\nrate_hz = -3\n").unwrap();
    let log = Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl-logs/car-loop_seed1.tlog");
    let o = magbridge(&[
        "replay",
        log.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert_exit2_naming(&o, "x.toml: output.rate_hz = -3: must be between 1 and 50");
}

#[test]
fn overrides_out_of_range_stop_run_naming_the_file_key_and_range() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(
        d.path().join("overrides.toml"),
        "[output]\nrate_hz = 500.0\n",
    )
    .unwrap();
    let o = magbridge(&[
        "run",
        "--connect",
        "udpout:127.0.0.1:9",
        "--state-dir",
        d.path().to_str().unwrap(),
    ]);
    assert_exit2_naming(
        &o,
        "overrides.toml: output.rate_hz = 500: must be between 1 and 50",
    );
}

#[test]
fn config_that_does_not_parse() {
    let d = tempfile::tempdir().unwrap();
    let cfg = d.path().join("broken.toml");
    std::fs::write(&cfg, "[output\nrate_hz = = 3\n").unwrap();
    let o = magbridge(&["replay", "whatever.tlog", "--config", cfg.to_str().unwrap()]);
    assert_exit2_naming(&o, "broken.toml");
}

#[test]
fn bad_flags() {
    let o = magbridge(&["replay", "x.tlog", "--outage", "10"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("START:END"), "{}", stderr(&o));
    let o = magbridge(&[
        "simulate",
        "--scenario",
        "moon-walk",
        "--out",
        "/tmp/x.tlog",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("car-loop"), "{}", stderr(&o));
    let o = magbridge(&["distort", "in.tlog", "--out", "o.tlog", "--hard", "1,2"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--hard"), "{}", stderr(&o));
}
