//! The saved state end to end: the binary saves on SIGTERM, a restart inside
//! an outage sends heading at once, a corrupt file is set aside, and a state
//! from another vehicle or compass is not used.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use magbridge::config::Config;
use magbridge::core::bridge::{Bridge, Event, Observer};
use magbridge::core::state::BridgeState;
use magbridge::core::telemetry::CompassId;
use magbridge::live::store::{StateStore, STATE_FILE};
use magbridge::live::RunSummary;
use magbridge::sim::standin::{play_to_run, Standin, StandinOptions, StandinReport};
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::Frame;

fn simulated(seconds: f64) -> Vec<(u64, Frame)> {
    let opts = SimOptions {
        scenario: Scenario::CarLoop,
        seconds: Some(seconds),
        seed: 1,
        outages: Vec::new(),
        anomalies: Vec::new(),
        ..Default::default()
    };
    sim::records(&opts).unwrap()
}

/// GPS_RAW_INT (24) and GLOBAL_POSITION_INT (33) removed: the bridge never
/// sees GPS nor a position, so a heading can only come from a restored model
/// with its restored declination.
fn without_gps(mut records: Vec<(u64, Frame)>) -> Vec<(u64, Frame)> {
    records.retain(|(_, f)| f.msg_id() != 24 && f.msg_id() != 33);
    records
}

async fn play(
    records: Vec<(u64, Frame)>,
    cfg: Config,
    opts: StandinOptions,
) -> (StandinReport, RunSummary) {
    match play_to_run(records, cfg, &opts, |_| {}).await {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    }
}

/// Feeds records to a core, counting the headings it sends and when.
#[derive(Default)]
struct Sent(Vec<f64>);
impl Observer for Sent {
    fn event(&mut self, e: &Event) {
        if let Event::Sent { t_s, .. } = e {
            self.0.push(*t_s);
        }
    }
}

fn feed(b: &mut Bridge, records: &[(u64, Frame)]) -> Sent {
    let mut sent = Sent::default();
    magbridge::replay::play(b, records.iter().cloned(), &mut sent);
    sent
}

fn trained() -> BridgeState {
    let mut b = Bridge::new(&Config::embedded());
    feed(&mut b, &simulated(150.0));
    assert_eq!(b.readiness(), Ok(()));
    b.snapshot()
}

#[test]
fn a_restored_state_sends_heading_within_1_s_without_gps_and_survives_json_exactly() {
    let st = trained();
    let text = serde_json::to_string(&st).unwrap();
    let back: BridgeState = serde_json::from_str(&text).unwrap();
    assert_eq!(back, st, "weights and covariance survive exactly");
    assert!(st.position.is_some() && st.earth.is_some());
    assert_eq!(
        (st.system_id, st.compass),
        (Some(1), Some(CompassId::RawImu))
    );

    let mut b = Bridge::restore(&Config::embedded(), back).unwrap();
    let sent = feed(&mut b, &without_gps(simulated(10.0)));
    let first = sent.0.first().copied().unwrap();
    assert!(first < 1.0, "first heading at {first} s");
    assert!(sent.0.len() >= 90, "{} headings in 10 s", sent.0.len());

    // A fresh bridge on the same log sends nothing: no GPS, nothing learned.
    let mut fresh = Bridge::new(&Config::embedded());
    assert!(feed(&mut fresh, &without_gps(simulated(10.0))).0.is_empty());
}

#[test]
fn a_state_from_another_autopilot_or_compass_is_not_used() {
    let st = trained();
    let mut other = st.clone();
    other.system_id = Some(7);
    let mut b = Bridge::restore(&Config::embedded(), other).unwrap();
    assert_eq!(b.readiness(), Ok(()), "not judged before the heartbeat");
    assert!(feed(&mut b, &without_gps(simulated(10.0))).0.is_empty());
    assert!(b.readiness().is_err());
    assert_eq!(b.snapshot().system_id, Some(1));

    let mut other = st;
    other.compass = Some(CompassId::ScaledImu2);
    let mut b = Bridge::restore(&Config::embedded(), other).unwrap();
    assert!(feed(&mut b, &without_gps(simulated(10.0))).0.is_empty());
    assert_eq!(b.snapshot().compass, Some(CompassId::RawImu));
}

#[test]
fn a_state_for_another_model_or_version_is_refused() {
    let mut cfg = Config::embedded();
    cfg.compensator.model = magbridge::config::ModelKind::Raw;
    let e = Bridge::restore(&cfg, trained()).err().unwrap().to_string();
    assert!(e.contains("field") && e.contains("raw"), "{e}");
    let mut st = trained();
    st.version = 0;
    assert!(Bridge::restore(&Config::embedded(), st).is_err());
}

/// The acceptance test: the binary trains against a stand-in, is stopped
/// with SIGTERM, and the state it saved makes a restarted bridge send
/// heading within 1 s of log time with no GPS at all.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_saves_and_a_restart_inside_an_outage_sends_heading_within_1_s() {
    let dir = tempfile::tempdir().unwrap();
    let state_dir = dir.path().join("state");
    let (standin, addr) = Standin::bind(simulated(150.0)).await.unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["run", "--connect", &format!("udpout:{addr}"), "--state-dir"])
        .arg(&state_dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let opts = StandinOptions {
        speed: 30.0,
        ..Default::default()
    };
    let r = standin.play(&opts).await;
    let k = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let sent = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(sent.elapsed() < Duration::from_secs(2), "still running");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    r.unwrap();
    assert!(status.success(), "{status:?}");
    let store = StateStore::open(&state_dir).unwrap();
    let st = store.load().unwrap().unwrap();
    assert_eq!(st.system_id, Some(1));

    let mut cfg = Config::embedded();
    cfg.state.dir = Some(state_dir.clone());
    let (r, s) = play(without_gps(simulated(30.0)), cfg, opts).await;
    assert!(s.restored && s.ready, "{s:?}");
    let first = r.headings.first().map(|h| h.log_s).unwrap();
    assert!(first < 1.0, "first heading at {first} s of log time");
    let rate = r.headings.len() as f64 / 30.0;
    assert!(rate >= 8.0, "{rate} Hz");
    let e = r.heading_errors((0.0, f64::INFINITY)).summary();
    assert!(e.rms.unwrap() <= 3.0, "{e:?}");
    let bytes = std::fs::metadata(store.path()).unwrap().len();
    eprintln!("restart: first heading at {first:.2} s, {rate:.1} Hz, {e:?}; state file {bytes} B");
    assert_eq!(s.saves, 1, "saved at shutdown");
    assert!(store.load().unwrap().is_some());
}

#[tokio::test(start_paused = true)]
async fn a_corrupt_state_file_is_set_aside_and_the_bridge_starts_fresh() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(STATE_FILE);
    std::fs::write(
        &path,
        "{\"version\": 1, \"model\": {\"model\": \"paper\", \"st",
    )
    .unwrap();
    let mut cfg = Config::embedded();
    cfg.state.dir = Some(dir.path().to_owned());
    cfg.state.save_every_s = 2.0;
    let opts = StandinOptions {
        speed: 5.0,
        ..Default::default()
    };
    let (_, s) = play(simulated(40.0), cfg, opts).await;
    assert!(!s.restored);
    assert!(s.training_samples > 100, "{}", s.training_samples);
    assert!(s.saves >= 2, "periodic and at shutdown: {}", s.saves);
    let aside: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("state.json.corrupt-"))
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    let kept = std::fs::read_to_string(dir.path().join(&aside[0])).unwrap();
    assert!(kept.ends_with("\"st"), "kept as it was");
    let st = StateStore::open(dir.path())
        .unwrap()
        .load()
        .unwrap()
        .unwrap();
    assert_eq!(st.system_id, Some(1));
}
