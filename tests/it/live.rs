//! The live bridge end to end: the real `live::run` against a stand-in
//! autopilot on 127.0.0.1 that plays a simulated log faster than real time
//! and records what comes back; the binary's start-up errors and SIGTERM.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use magbridge::config::Config;
use magbridge::live::RunSummary;
use magbridge::sim::standin::{play_to_run, StandinOptions, StandinReport};
use magbridge::sim::{self, Scenario, SimOptions};
use magbridge::tlog::Frame;

use crate::common::{assert_exit2_naming, magbridge};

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

/// Plays `records` to a real `run` and returns what each side saw.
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_against_a_standin_autopilot_sends_heading_through_the_outage() {
    const OUTAGE: (f64, f64) = (240.0, 290.0);
    let mut cfg = Config::embedded();
    cfg.output.switch_source_set = true;
    let opts = StandinOptions {
        speed: 30.0,
        ..Default::default()
    };
    let (r, s) = play(simulated(320.0, vec![OUTAGE]), cfg, opts).await;

    // A MAVLink citizen: heartbeats at 1 Hz of wall time, from component 197 of type 18.
    let ours: Vec<_> = r.heartbeats.iter().filter(|h| h.1 == 197).collect();
    assert_eq!(ours.len(), r.heartbeats.len(), "{:?}", r.heartbeats);
    assert!(
        ours.iter().all(|h| h.0 == 1 && h.2 == 18 && h.3 == 8),
        "{ours:?}"
    );
    assert!(
        ours.len() as f64 >= r.wall_s - 1.5,
        "{} heartbeats in {:.1} s",
        ours.len(),
        r.wall_s
    );
    let ids: Vec<u32> = r.interval_requests.iter().map(|q| q.0).collect();
    assert_eq!(ids, vec![27, 30, 24, 1], "each acknowledged at once");
    assert_eq!(r.interval_requests[0].1, 100_000.0, "RAW_IMU at 10 Hz");
    assert!(r.data_stream_requests.is_empty());

    // The outage the log's own GPS_RAW_INT shows.
    assert_eq!(r.gps_outages.len(), 1);
    let (a, b) = r.gps_outages[0];
    assert!(
        (a - OUTAGE.0).abs() < 0.5 && (b - OUTAGE.1).abs() < 0.5,
        "{a} {b}"
    );
    assert!(r.headings.iter().all(|h| h.component_id == 197));

    // `send = "auto"` on ArduPilot: a stream from start-up that keeps VisOdom
    // healthy for arming: the ODOMETRY keep-alive (frames 20/12, quality -1)
    // until the model is ready, then the heading, long before the outage.
    assert!(
        r.keepalives.iter().all(|k| (k.1, k.2, k.3) == (20, 12, -1)),
        "{:?}",
        r.keepalives.first()
    );
    let first_keepalive = r.keepalives.first().map(|k| k.0).unwrap();
    let first = r.headings.first().map(|h| h.log_s).unwrap();
    assert!(
        first_keepalive < 5.0,
        "first keep-alive at {first_keepalive}"
    );
    assert!(first < a - 60.0, "first heading at {first}");
    assert!(r.keepalives.iter().all(|k| k.0 <= first + 0.5));
    let mut stream: Vec<f64> = r
        .keepalives
        .iter()
        .map(|k| k.0)
        .chain(r.headings.iter().map(|h| h.log_s))
        .collect();
    stream.sort_by(f64::total_cmp);
    let rate = stream.len() as f64 / (r.log_duration_s - stream[0]);
    assert!(rate >= 8.0, "{rate} Hz of log time");

    // Through the whole outage at ≥ 8 Hz of log time, as accurate as replay.
    let inside: Vec<_> = r
        .headings
        .iter()
        .filter(|h| h.log_s >= a && h.log_s < b)
        .collect();
    let rate = inside.len() as f64 / (b - a);
    assert!(rate >= 8.0, "{rate} Hz");
    let after: Vec<_> = r.headings.iter().filter(|h| h.log_s >= a).collect();
    let e = r.heading_errors((a, f64::INFINITY)).summary();
    assert!(e.rms.unwrap() <= 1.5, "{e:?}");
    assert!(e.n as f64 >= 0.9 * after.len() as f64, "scored {e:?}");

    // The ground station is told, in this order.
    let texts: Vec<&str> = r.statustexts.iter().map(|t| t.2.as_str()).collect();
    let order = [
        "ready",
        "heading active",
        "EKF source set 2 active",
        "GPS back",
    ];
    let mut at = 0;
    for want in order {
        let k = texts[at..]
            .iter()
            .position(|t| t.contains(want))
            .unwrap_or_else(|| panic!("no {want:?} after {:?} in {texts:?}", texts.get(at)));
        at += k + 1;
    }
    assert!(r.statustexts.iter().all(|t| t.2.starts_with("magbridge: ")));
    let sigmas = r.named_values.iter().filter(|v| v.1 == "MB_SIGMA").count();
    assert!(sigmas as f64 >= 0.9 * r.log_duration_s, "{sigmas} MB_SIGMA");

    // Source set 2 within 2 s of the outage's start, back to 1 once GPS is healthy.
    assert_eq!(r.source_sets.len(), 2, "{:?}", r.source_sets);
    assert_eq!(r.source_sets[0].1, 2);
    assert!(r.source_sets[0].0 - a <= 2.0, "{:?}", r.source_sets);
    assert_eq!(r.source_sets[1].1, 1);
    assert!(r.source_sets[1].0 > b, "{:?}", r.source_sets);
    assert_eq!(s.source_sets.iter().filter(|x| x.2).count(), 2);
    assert_eq!(s.counters.sent, r.headings.len() as u64);
    assert_eq!(s.link.malformed, 0);
    assert_eq!(s.link.silences, 0);
}

/// Paused time: the retries, the fallback and the link timeout happen in
/// virtual time, so the test waits for none of them.
#[tokio::test(start_paused = true)]
async fn no_acks_fall_back_and_a_silent_autopilot_is_reported_then_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let status_file = dir.path().join("status.json");
    let mut cfg = Config::embedded();
    cfg.state.status_file = Some(status_file.clone());
    // Not ready within the 80 s: after the silence GPS is not trusted for
    // 10 s, and a ready model would rightly send; this test is of the link.
    cfg.readiness.min_samples = 100_000;
    let opts = StandinOptions {
        speed: 5.0,
        ack_intervals: false,
        silence: Some((30.0, 50.0)),
        garbage_every: Some(50),
        ..Default::default()
    };
    let (r, s) = play(simulated(80.0, Vec::new()), cfg, opts).await;
    assert_eq!(r.interval_requests.len(), 12, "{:?}", r.interval_requests);
    // RAW_SENS 1, EXTENDED_STATUS 2, EXTRA1 10.
    let groups: Vec<u8> = r.data_stream_requests.iter().map(|d| d.0).collect();
    assert_eq!(groups, vec![1, 2, 10]);
    assert_eq!(s.link.silences, 1, "{:?}", s.link);
    // Heartbeats go on through the silence (4 s of wall time).
    assert!(r.heartbeats.len() as f64 >= r.wall_s - 1.5);
    // Heard again afterwards: training went on once GPS was healthy again
    // (10 s of good reports after 50 s): 20 s before the silence, 20 s after.
    assert!(s.training_samples > 350, "{}", s.training_samples);
    assert!(r.headings.is_empty(), "GPS healthy: nothing sent");
    // Garbage on the link is skipped (and what frames but does not decode, counted).
    assert!(r.garbage_sent >= 40, "{}", r.garbage_sent);
    assert!(s.link.malformed > 0, "{:?}", s.link);
    // The status file, rewritten every 10 s and at shutdown, says the same.
    let status: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&status_file).unwrap()).unwrap();
    assert_eq!(status["gps"], "healthy", "{status}");
    assert_eq!(status["training_samples"], s.training_samples);
    assert_eq!(status["sent"], 0);
}

#[test]
fn a_bad_url_a_missing_serial_device_and_a_port_in_use_exit_2_naming_them() {
    let o = magbridge(&["run", "--connect", "carrier-pigeon:loft:1"]);
    assert_exit2_naming(&o, "carrier-pigeon:loft:1");
    let o = magbridge(&[
        "run",
        "--connect",
        "serial:/dev/magbridge-no-such-tty:57600",
    ]);
    assert_exit2_naming(&o, "/dev/magbridge-no-such-tty");
    let taken = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let url = format!("udpin:{}", taken.local_addr().unwrap());
    let o = magbridge(&["run", "--connect", &url]);
    assert_exit2_naming(&o, &url);
}

#[test]
fn sigterm_exits_0_within_2_s() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .args(["run", "--connect", "udpin:127.0.0.1:0"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let sent = Instant::now();
    let k = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(status.success(), "{status:?}");
            break;
        }
        assert!(sent.elapsed() < Duration::from_secs(2), "still running");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `run` on a link in memory, in paused time: thirty seconds of a rover's
/// heartbeats and then silence pass in no wall time, and the duties keep
/// their clocks (a heartbeat a second, the stream requests with their
/// retries and fallback, the silence noticed, the parameter list answered).
#[tokio::test(start_paused = true)]
// REQUEST_DATA_STREAM is deprecated in the XML; it is the fallback looked for.
#[allow(deprecated)]
async fn on_a_memory_link_in_paused_time_the_duties_keep_their_clocks() {
    use magbridge::live::memory;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavCmd, MavMessage, MavType, HEARTBEAT_DATA, PARAM_REQUEST_LIST_DATA,
    };
    use mavlink::MavHeader;

    let (link, mut peer) = memory::pair();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let run = tokio::spawn(magbridge::live::run_on(
        Config::embedded(),
        link,
        None,
        async {
            let _ = stop_rx.await;
        },
    ));
    let autopilot = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GROUND_ROVER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        ..Default::default()
    });
    let wall = std::time::Instant::now();
    for k in 0..20 {
        peer.tx.send((autopilot, heartbeat.clone())).await.unwrap();
        if k == 5 {
            let gcs = MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            };
            let list = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 0,
            });
            peer.tx.send((gcs, list)).await.unwrap();
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
    tokio::time::sleep(Duration::from_secs(10)).await;
    stop_tx.send(()).unwrap();
    let summary = run.await.unwrap().unwrap();
    assert!(
        wall.elapsed() < Duration::from_secs(5),
        "{:?}",
        wall.elapsed()
    );

    let mut sent = Vec::new();
    while let Ok(p) = peer.rx.try_recv() {
        sent.push(p);
    }
    let ours = |h: &MavHeader| h.system_id == 1 && h.component_id == 197;
    assert!(sent.iter().all(|(h, _)| ours(h)), "all from 1/197");
    let heartbeats = sent
        .iter()
        .filter(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_)))
        .count();
    assert!(
        (30..=31).contains(&heartbeats),
        "{heartbeats} heartbeats in 30 s"
    );
    let intervals: Vec<u32> = sent
        .iter()
        .filter_map(|(_, m)| match m {
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                Some(c.param1 as u32)
            }
            _ => None,
        })
        .collect();
    // Unanswered: each of the four asked three times, then the old request.
    assert_eq!(intervals.len(), 12, "{intervals:?}");
    for id in [27, 30, 24, 1] {
        assert_eq!(
            intervals.iter().filter(|&&i| i == id).count(),
            3,
            "{intervals:?}"
        );
    }
    assert!(sent
        .iter()
        .any(|(_, m)| matches!(m, MavMessage::REQUEST_DATA_STREAM(_))));
    let values = sent
        .iter()
        .filter(|(_, m)| matches!(m, MavMessage::PARAM_VALUE(_)))
        .count();
    assert_eq!(values, magbridge::config::overrides::SETTINGS.len());
    assert_eq!(summary.link.silences, 1);
    assert_eq!(summary.link.received, 21);
}
