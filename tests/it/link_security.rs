//! Only the autopilot is believed: the real
//! `live::run` against the stand-in autopilot with a second peer on the same
//! UDP link that sends poisoned telemetry and fake command acks, under
//! another system id, another component id, or (with signing required) the
//! autopilot's exact ids unsigned or signed with another key. The bridge must
//! train and send exactly what it does without the spoofer.

use magbridge::config::Config;
use magbridge::live::{self, RunSummary};
use magbridge::sim::standin::{play_to_run, Spoofer, Standin, StandinOptions, StandinReport};
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::Frame;

const OUTAGE: (f64, f64) = (200.0, 250.0);

/// The tests that run several bridges at once take turns, so that the
/// machine's two cores are not shared by a dozen of them.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
const KEY: [u8; 32] = *b"magbridge-test-key-32-bytes-long";
const WRONG_KEY: [u8; 32] = *b"not-the-key-of-this-link-at-all!";

fn simulated() -> Vec<(u64, Frame)> {
    let opts = SimOptions {
        scenario: Scenario::CarLoop,
        seconds: Some(270.0),
        seed: 1,
        outages: vec![OUTAGE],
        anomalies: Vec::new(),
        ..Default::default()
    };
    sim::records(&opts).unwrap()
}

/// A config whose key file is written into `dir`.
fn signed_config(dir: &std::path::Path, require: bool) -> Config {
    let key_file = dir.join("signing.key");
    let hex: String = KEY.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::write(&key_file, hex + "\n").unwrap();
    let mut cfg = Config::embedded();
    cfg.link.signing.key_file = Some(key_file);
    cfg.link.signing.link_id = 3;
    cfg.link.signing.require = require;
    cfg
}

async fn play(cfg: Config, opts: StandinOptions) -> (StandinReport, RunSummary) {
    match play_to_run(simulated(), cfg, &opts, |_| {}).await {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    }
}

fn spoofing(system_id: u8, component_id: u8, signing: Option<([u8; 32], u8)>) -> StandinOptions {
    StandinOptions {
        speed: 30.0,
        spoofer: Some(Spoofer {
            system_id,
            component_id,
            signing,
        }),
        ..Default::default()
    }
}

fn plain() -> StandinOptions {
    StandinOptions {
        speed: 30.0,
        ..Default::default()
    }
}

/// What a run taught and sent: (training samples, headings in the outage,
/// sent RMS °, source sets).
fn outcome(name: &str, r: &StandinReport, s: &RunSummary) -> (u64, usize, f64) {
    let (a, b) = r.gps_outages.first().copied().unwrap_or((0.0, 0.0));
    let inside = r
        .headings
        .iter()
        .filter(|h| h.log_s >= a && h.log_s < b)
        .count();
    let rms = r
        .heading_errors((a, f64::INFINITY))
        .summary()
        .rms
        .unwrap_or(f64::NAN);
    eprintln!(
        "{name}: trained {} samples, {} headings ({inside} in the outage {a:.1}-{b:.1} s), RMS {rms:.2}°, \
         foreign {}, spoofed sent {}, dropped {} unsigned / {} badly signed, intervals {}, data streams {}",
        s.training_samples,
        r.headings.len(),
        s.counters.foreign,
        r.spoofed_sent,
        s.link.unsigned_dropped,
        s.link.bad_signature_dropped,
        r.interval_requests.len(),
        r.data_stream_requests.len(),
    );
    (s.training_samples, inside, rms)
}

/// The spoofed run trained and sent as the clean one did. Measured they are
/// identical; the tolerance is for the wall clock: at 30x a stall of 50 ms
/// on a busy machine is 1.5 s of log, enough for the GPS to count as lost
/// for a moment and training to pause for EKF3's 10 s (once seen: 1859
/// samples instead of 1999 in a clean run). Believed, the spoofer's
/// inverted GPS health stops training and outage output outright.
fn assert_unchanged(name: &str, clean: (u64, usize, f64), spoofed: (u64, usize, f64)) {
    let close = |a: f64, b: f64| (a - b).abs() <= 0.1 * a.max(b);
    assert!(
        close(clean.0 as f64, spoofed.0 as f64),
        "{name}: trained {} samples, {} without the spoofer",
        spoofed.0,
        clean.0
    );
    assert!(
        close(clean.1 as f64, spoofed.1 as f64),
        "{name}: {} headings in the outage, {} without the spoofer",
        spoofed.1,
        clean.1
    );
    assert!(
        spoofed.2 <= clean.2 + 0.2 && spoofed.2 <= 1.5,
        "{name}: sent RMS {:.2}°, {:.2}° without the spoofer",
        spoofed.2,
        clean.2
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_spoofer_with_other_ids_changes_nothing_and_would_if_believed() {
    let _turn = ONE_AT_A_TIME.lock().await;
    // Pinned to the spoofer's ids, the bridge believes it: the control that
    // shows its poison bites.
    let mut believer = Config::embedded();
    believer.input.system_id = 42;
    believer.input.component_id = 1;
    let (clean, other_system, other_component, control) = tokio::join!(
        play(Config::embedded(), plain()),
        play(Config::embedded(), spoofing(42, 1, None)),
        play(Config::embedded(), spoofing(1, 2, None)),
        play(believer, spoofing(42, 1, None)),
    );
    let c = outcome("clean", &clean.0, &clean.1);
    assert!(c.0 > 1000 && c.1 >= 400 && c.2 <= 1.5, "{c:?}");
    for (name, (r, s)) in [
        ("another system (42/1)", &other_system),
        (
            "the autopilot's system, another component (1/2)",
            &other_component,
        ),
    ] {
        let o = outcome(name, r, s);
        assert!(r.spoofed_sent > 5000, "{name}: {}", r.spoofed_sent);
        // Everything the spoofer sent was seen and set aside.
        assert!(
            s.counters.foreign as f64 >= 0.95 * r.spoofed_sent as f64 - 100.0,
            "{name}: {} foreign, {} spoofed",
            s.counters.foreign,
            r.spoofed_sent
        );
        assert_unchanged(name, c, o);
        // Its fake acks were not taken: the intervals were acknowledged by
        // the autopilot once each, as without it.
        assert_eq!(r.interval_requests.len(), 4, "{name}");
        assert!(r.headings.iter().all(|h| h.component_id == 197));
    }
    let k = outcome(
        "control: the bridge pinned to the spoofer",
        &control.0,
        &control.1,
    );
    assert!(
        k.1 < c.1 / 2 || k.2.is_nan() || k.2 >= 10.0,
        "believed, the spoofer must change the output: {k:?} vs {c:?}"
    );
}

/// Paused time: the autopilot never acknowledges the interval requests, the
/// spoofer acknowledges every one at once; the bridge must still retry and
/// fall back as if it were alone.
#[tokio::test(start_paused = true)]
async fn fake_acks_from_another_component_are_not_acted_on() {
    let opts = StandinOptions {
        speed: 5.0,
        ack_intervals: false,
        ..spoofing(1, 2, None)
    };
    let all = simulated();
    let t0 = all[0].0;
    let records: Vec<_> = all
        .into_iter()
        .take_while(|r| r.0 < t0 + 80_000_000)
        .collect();
    let (standin, addr) = Standin::bind(records).await.unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let url = format!("udpout:{addr}");
    let bridge = tokio::spawn(async move {
        live::run(Config::embedded(), &url, async {
            let _ = stop_rx.await;
        })
        .await
    });
    let r = standin.play(&opts).await.unwrap();
    stop_tx.send(()).unwrap();
    let s = bridge.await.unwrap().unwrap();
    assert_eq!(r.interval_requests.len(), 12, "{:?}", r.interval_requests);
    let groups: Vec<u8> = r.data_stream_requests.iter().map(|d| d.0).collect();
    assert_eq!(groups, vec![1, 2, 10]);
    assert!(s.counters.foreign > 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_signing_required_only_the_signed_autopilot_is_heard() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let signed = |spoofer: Option<Spoofer>| StandinOptions {
        speed: 30.0,
        signing: Some((KEY, 1)),
        spoofer,
        ..Default::default()
    };
    let exact = |signing| Spoofer {
        system_id: 1,
        component_id: 1,
        signing,
    };
    let (clean, unsigned_spoofer, wrong_key_spoofer, unsigned_autopilot) = tokio::join!(
        play(signed_config(dir.path(), true), signed(None)),
        play(signed_config(dir.path(), true), signed(Some(exact(None)))),
        play(
            signed_config(dir.path(), true),
            signed(Some(exact(Some((WRONG_KEY, 1)))))
        ),
        play(signed_config(dir.path(), true), plain()),
    );
    let c = outcome("signed", &clean.0, &clean.1);
    assert!(c.0 > 1000 && c.1 >= 400 && c.2 <= 1.5, "{c:?}");
    // Everything the bridge sent was signed with the key.
    assert!(clean.0.signed_ok > 500, "{}", clean.0.signed_ok);
    assert_eq!(clean.0.not_signed_ok, 0);
    assert_eq!(
        (
            clean.1.link.unsigned_dropped,
            clean.1.link.bad_signature_dropped
        ),
        (0, 0)
    );

    for (name, (r, s), dropped) in [
        (
            "unsigned spoofer with the autopilot's ids",
            &unsigned_spoofer,
            unsigned_spoofer.1.link.unsigned_dropped,
        ),
        (
            "spoofer with the autopilot's ids signing with another key",
            &wrong_key_spoofer,
            wrong_key_spoofer.1.link.bad_signature_dropped,
        ),
    ] {
        let o = outcome(name, r, s);
        assert_unchanged(name, c, o);
        assert!(
            dropped as f64 >= 0.95 * r.spoofed_sent as f64,
            "{name}: {:?}",
            s.link
        );
        assert_eq!(
            s.counters.foreign, 0,
            "{name}: nothing of it reached the core"
        );
    }

    // An autopilot that does not sign is not heard at all: no streams asked,
    // nothing trained, nothing sent; heartbeats (signed) go on.
    let (r, s) = &unsigned_autopilot;
    outcome("unsigned autopilot", r, s);
    assert!(r.headings.is_empty() && r.interval_requests.is_empty());
    assert_eq!(s.training_samples, 0);
    assert!(s.link.unsigned_dropped as f64 >= 0.99 * r.records_played as f64);
    assert!(!r.heartbeats.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signing_not_required_still_hears_an_autopilot_that_does_not_sign() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (r, s) = play(signed_config(dir.path(), false), plain()).await;
    let o = outcome("unsigned autopilot, signing not required", &r, &s);
    assert!(o.0 > 1000 && o.1 >= 400 && o.2 <= 1.5, "{o:?}");
    assert_eq!(s.link.unsigned_dropped, 0);
}

#[test]
fn a_missing_key_file_exits_2_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(
        &cfg,
        "[link.signing]\nkey_file = \"/nonexistent/magbridge.key\"\nrequire = true\n",
    )
    .unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--connect", "udpin:127.0.0.1:0"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    assert!(
        e.contains("link.signing.key_file /nonexistent/magbridge.key: No such file")
            && e.matches("No such file").count() == 1,
        "{e}"
    );
    std::fs::write(&cfg, "[link.signing]\nrequire = true\n").unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("link.signing.require = true: needs link.signing.key_file"),
        "{e}"
    );
}
