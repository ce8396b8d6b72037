//! Disk faults: a state dir that fills up, turns read-only,
//! is deleted or replaced while the bridge runs: heading output goes on, the
//! fault is reported at most once a minute (log line and status file), and
//! saving resumes when it can. And `kill -9` at random moments while the real
//! binary saves, fifty times: the state loads every time.

use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use magbridge::config::Config;
use magbridge::core::bridge::{Bridge, NoObserver};
use magbridge::estimator::rng::SplitMix64;
use magbridge::live::store::{FileWriter, StateStore, STATE_FILE};
use magbridge::live::{self, RunSummary};
use magbridge::sim::standin::{Standin, StandinOptions, StandinReport};
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::Frame;

const OUTAGE: (f64, f64) = (200.0, 250.0);

fn simulated(seconds: f64, outages: Vec<(f64, f64)>) -> Vec<(u64, Frame)> {
    let opts = SimOptions {
        scenario: Scenario::CarLoop,
        seconds: Some(seconds),
        seed: 1,
        outages,
        anomalies: Vec::new(),
        ..Default::default()
    };
    sim::records(&opts).unwrap()
}

/// Writes for real, except that saves number `fail.0..fail.1` (counted from
/// 0) fail with `errno` before a byte is written: a full (ENOSPC) or
/// read-only (EROFS) file system.
struct FailingDisk {
    calls: AtomicU64,
    fail: (u64, u64),
    errno: i32,
}

impl FileWriter for FailingDisk {
    fn write_file(&self, file: &mut File, bytes: &[u8]) -> std::io::Result<()> {
        let n = self.calls.fetch_add(1, Ordering::SeqCst);
        if n >= self.fail.0 && n < self.fail.1 {
            return Err(std::io::Error::from_raw_os_error(self.errno));
        }
        file.write_all(bytes)?;
        file.sync_all()
    }
}

async fn play(
    cfg: Config,
    store: Option<StateStore>,
    records: Vec<(u64, Frame)>,
) -> (StandinReport, RunSummary) {
    let (standin, addr) = Standin::bind(records).await.unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let url = format!("udpout:{addr}");
    let bridge = tokio::spawn(async move {
        live::run_with_store(cfg, &url, store, async {
            let _ = stop_rx.await;
        })
        .await
    });
    let opts = StandinOptions {
        speed: 1.0,
        ..Default::default()
    };
    let report = standin.play(&opts).await.unwrap();
    stop_tx.send(()).unwrap();
    (report, bridge.await.unwrap().unwrap())
}

fn config(dir: &Path) -> Config {
    let mut cfg = Config::embedded();
    cfg.state.dir = Some(dir.join("state"));
    cfg.state.save_every_s = 2.0;
    cfg.state.status_file = Some(dir.join("status.json"));
    cfg
}

fn status(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("status.json")).unwrap()).unwrap()
}

/// (headings in the outage, sent RMS °)
fn output(r: &StandinReport) -> (usize, f64) {
    let (a, b) = r.gps_outages[0];
    let n = r
        .headings
        .iter()
        .filter(|h| h.log_s >= a && h.log_s < b)
        .count();
    (
        n,
        r.heading_errors((a, f64::INFINITY)).summary().rms.unwrap(),
    )
}

/// Paused time: 270 s of a car loop at real time (an outage at 200–250 s),
/// saves every 2 s, saves 10 to 119 (20 s to 240 s) failing.
async fn a_failing_disk(errno: i32) {
    let clean_dir = tempfile::tempdir().unwrap();
    let (clean, _) = play(
        config(clean_dir.path()),
        None,
        simulated(270.0, vec![OUTAGE]),
    )
    .await;

    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let disk = Arc::new(FailingDisk {
        calls: AtomicU64::new(0),
        fail: (10, 120),
        errno,
    });
    let store = StateStore::new(cfg.state.dir.as_ref().unwrap(), disk.clone());
    let during = async {
        tokio::time::sleep(Duration::from_secs(150)).await;
        status(dir.path())
    };
    let ((r, s), mid) = tokio::join!(
        play(cfg, Some(store), simulated(270.0, vec![OUTAGE])),
        during
    );
    eprintln!(
        "errno {errno}: {} saves, {} failed, fault reported {} times; status at 150 s: {mid}",
        s.saves, s.failed_saves, s.save_fault_reports
    );
    // Heading output is what it is without the fault.
    let (n, rms) = output(&r);
    let (n0, rms0) = output(&clean);
    assert_eq!(n, n0, "headings in the outage");
    assert!((rms - rms0).abs() < 0.05, "{rms} vs {rms0}");
    assert_eq!(s.failed_saves, 110);
    // 220 s of failures: reported at 20 s, 80 s, 140 s, 200 s.
    assert_eq!(s.save_fault_reports, 4, "at most once a minute");
    let fault = mid["state_fault"].as_str().unwrap_or_default().to_string();
    let want = std::io::Error::from_raw_os_error(errno).to_string();
    assert!(fault.contains(&want), "status during the fault: {mid}");
    // Saving resumed: the file on disk is the last save's, the fault is gone.
    assert!(s.saves >= 10 + 10, "{}", s.saves);
    let end = status(dir.path());
    assert!(end["state_fault"].is_null(), "{end}");
    assert_eq!(end["failed_saves"], 110);
    let st = StateStore::open(&dir.path().join("state"))
        .unwrap()
        .load()
        .unwrap()
        .unwrap();
    assert_eq!(st.system_id, Some(1));
}

#[tokio::test(start_paused = true)]
async fn a_full_disk_is_reported_once_a_minute_and_heading_goes_on() {
    a_failing_disk(libc_enospc()).await;
}

#[tokio::test(start_paused = true)]
async fn a_read_only_disk_is_reported_once_a_minute_and_heading_goes_on() {
    a_failing_disk(libc_erofs()).await;
}

/// ENOSPC and EROFS on Linux (and every Unix the bridge runs on).
fn libc_enospc() -> i32 {
    28
}
fn libc_erofs() -> i32 {
    30
}

/// Paused time: the state dir is deleted at 30 s (saved again at once, the
/// directory made again), then replaced by a plain file from 60 s to 150 s
/// (every save fails: reported, in the status), then the file is removed.
#[tokio::test(start_paused = true)]
async fn a_deleted_or_replaced_state_dir_is_made_again() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let state_dir = dir.path().join("state");
    let sd = state_dir.clone();
    let meddle = async move {
        tokio::time::sleep(Duration::from_secs(30)).await;
        std::fs::remove_dir_all(&sd).unwrap();
        tokio::time::sleep(Duration::from_secs(5)).await;
        let recreated = sd.join(STATE_FILE).exists();
        tokio::time::sleep(Duration::from_secs(25)).await;
        std::fs::remove_dir_all(&sd).unwrap();
        std::fs::write(&sd, b"not a directory").unwrap();
        tokio::time::sleep(Duration::from_secs(90)).await;
        std::fs::remove_file(&sd).unwrap();
        recreated
    };
    let store = StateStore::new(&state_dir, Arc::new(magbridge::live::store::SyncWriter));
    let ((r, s), recreated) = tokio::join!(
        play(cfg, Some(store), simulated(270.0, vec![OUTAGE])),
        meddle
    );
    eprintln!(
        "{} saves, {} failed, reported {} times",
        s.saves, s.failed_saves, s.save_fault_reports
    );
    assert!(recreated, "saved again within 5 s of the deletion");
    assert!(
        (40..=46).contains(&s.failed_saves),
        "90 s without a directory at one save per 2 s: {}",
        s.failed_saves
    );
    assert_eq!(s.save_fault_reports, 2, "at 60 s and 120 s");
    let (n, rms) = output(&r);
    assert!(n >= 400 && rms <= 1.5, "{n} headings, {rms}°");
    assert!(StateStore::open(&state_dir)
        .unwrap()
        .load()
        .unwrap()
        .is_some());
}

fn has_temp(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|d| {
        d.flatten()
            .any(|e| e.file_name().to_string_lossy().contains(".tmp-"))
    })
}

/// A trained state for the kill test: 150 s of a car loop through the core.
fn trained_state(dir: &Path) {
    let cfg = Config::embedded();
    let mut b = Bridge::new(&cfg);
    magbridge::replay::play(&mut b, simulated(150.0, Vec::new()), &mut NoObserver);
    assert!(b.readiness().is_ok());
    StateStore::open(dir).unwrap().save(&b.snapshot()).unwrap();
}

/// The real binary saves every 0.1 s and is killed with SIGKILL fifty times:
/// every other time at a random moment, the others within 2 ms of a save's
/// temporary file appearing (mid-save); after each kill the state loads and
/// restores.
#[test]
fn kill_9_while_saving_fifty_times_the_state_loads_every_time() {
    let dir = tempfile::tempdir().unwrap();
    let state_dir = dir.path().join("state");
    trained_state(&state_dir);
    let cfg_path = dir.path().join("c.toml");
    std::fs::write(&cfg_path, "[state]\nsave_every_s = 0.1\n").unwrap();
    let cfg = Config::load(&cfg_path).unwrap();
    let store = StateStore::open(&state_dir).unwrap();
    let size = std::fs::metadata(store.path()).unwrap().len();
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    eprintln!("seed {seed}, state file {size} B");
    let mut rng = SplitMix64::new(seed);
    let mut mid_save = 0;
    for i in 0..50 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_magbridge"))
            .args(["run", "--connect", "udpin:127.0.0.1:0", "--config"])
            .arg(&cfg_path)
            .arg("--state-dir")
            .arg(&state_dir)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Start-up is ~10 ms; after it a save every 100 ms.
        let wait_ms = 50 + rng.next_u64() % 400;
        if i % 2 == 0 {
            std::thread::sleep(Duration::from_millis(wait_ms));
        } else {
            let t = std::time::Instant::now();
            while !has_temp(&state_dir) && t.elapsed() < Duration::from_secs(2) {
                std::thread::yield_now();
            }
            std::thread::sleep(Duration::from_micros(rng.next_u64() % 2000));
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let temps: Vec<_> = std::fs::read_dir(&state_dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n != STATE_FILE)
            .collect();
        mid_save += temps.iter().any(|n| n.contains(".tmp-")) as u32;
        assert!(temps.len() <= 1, "kill {i}: stale files pile up: {temps:?}");
        let st = store
            .load()
            .unwrap_or_else(|e| panic!("kill {i} after {wait_ms} ms (seed {seed}): {e}"))
            .unwrap_or_else(|| panic!("kill {i}: no state file"));
        let b = Bridge::restore(&cfg, st).unwrap_or_else(|e| panic!("kill {i}: {e}"));
        assert!(b.readiness().is_ok(), "kill {i}: the trained model is kept");
    }
    eprintln!("50 kills, {mid_save} of them left a save's temporary file (killed mid-save)");
}
