//! Replay on the bundled logs: exact counts, accuracy bounds, and the output
//! rules (nothing before readiness, nothing while GPS is healthy, outages
//! detected at once).

use std::path::{Path, PathBuf};
use std::process::Command;

use magbridge::config::{Config, SendPolicy};
use magbridge::estimator::angle;
use magbridge::replay::{replay, ReplayOptions};
use magbridge::tlog::TlogReader;
use mavlink::dialects::ardupilotmega::{GpsFixType, MavMessage};
use mavlink::Message as _;

fn log(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl-logs")
        .join(name)
}

fn run(name: &str, outages: &[(f64, f64)]) -> magbridge::replay::report::Report {
    let opts = ReplayOptions {
        outages: outages.to_vec(),
        ..Default::default()
    };
    match replay(&Config::embedded(), &log(name), &opts) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    }
}

/// (file, records, skipped bytes, CRC errors, magnetometer samples, training samples, headings sent)
/// with the default configuration and no forced outage. `send = "auto"` on
/// these ArduPilot logs: a heading every 0.1 s of log time from readiness on
/// (the keep-alive before it is counted in the other tests); the logs that
/// never get ready send none.
const GOLDEN: &[(&str, u64, u64, u64, u64, u64, u64)] = &[
    (
        "ardusub_bluerov_gpsdrop_2023-05-04.tlog",
        35912,
        315,
        4,
        526,
        121,
        0,
    ),
    ("car-loop_seed1.tlog", 25200, 0, 0, 6000, 5899, 5750),
    ("car-loop_seed2_gpsloss.tlog", 25200, 0, 0, 6000, 4899, 5750),
    // The codelever copter sat 100 s facing one way, so the model is ready
    // at that heading; its first GPS loss (125–136 s) comes as it takes off
    // and sends (2.7° RMS against 9.5° raw) until the errors in the sectors
    // it turns to withhold the rest; with `auto` it also sends while GPS is
    // good at the headings it has learned.
    (
        "codelever_copter_2013-10-13_1658.tlog",
        16187,
        0,
        0,
        662,
        404,
        161,
    ),
    (
        "codelever_copter_2013-10-13_1831.tlog",
        13382,
        0,
        0,
        490,
        357,
        0,
    ),
    // The default model is `field`: its calibrated field keeps the copter's
    // current interference and the plane's banked turns inside the anomaly
    // band (with `paper`, the uncorrected field left it: 28208 and 14303
    // trained). Its own χ² gate refuses more of the codelever copter's
    // tumbling first minutes than the paper net did (404, paper 484; 406
    // before the fit's memory was counted in seconds).
    ("copter-survey_seed1.tlog", 49800, 0, 0, 30000, 29495, 5870),
    ("figure8_seed1.tlog", 46200, 0, 0, 15000, 14749, 5840),
    ("plane-orbit_seed1.tlog", 46200, 0, 0, 15000, 14749, 5840),
];

#[test]
fn every_bundled_log_replays_with_exact_counts() {
    let mut bundled: Vec<String> = std::fs::read_dir(log(""))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tlog"))
        .collect();
    bundled.sort();
    let golden: Vec<&str> = GOLDEN.iter().map(|g| g.0).collect();
    assert_eq!(bundled, golden, "every file in sitl-logs/ has a golden row");
    for &(name, records, skipped, crc, mags, trained, sent) in GOLDEN {
        let r = run(name, &[]);
        let got = (
            r.messages,
            r.skipped_bytes,
            r.crc_errors,
            r.mag_samples,
            r.training_samples,
            r.sent.get("VISION_POSITION_ESTIMATE").copied().unwrap_or(0),
        );
        assert_eq!(got, (records, skipped, crc, mags, trained, sent), "{name}");
    }
}

#[test]
fn car_loop_outage_after_four_laps_meets_the_paper() {
    let r = run("car-loop_seed1.tlog", &[(480.0, 600.0)]);
    let e = &r.heading_error_deg;
    let raw = e.raw.outage.rms.unwrap();
    let comp = e.compensated.outage.rms.unwrap();
    let comp_max = e.compensated.outage.max_abs.unwrap();
    let sent = r.sent_heading_error_deg.summary;
    assert!(raw >= 5.0, "raw outage RMS {raw}");
    assert!(
        comp <= 1.0 && comp_max <= 3.0,
        "compensated {comp} / {comp_max}"
    );
    assert!(
        sent.rms.unwrap() <= 1.0 && sent.max_abs.unwrap() <= 3.0,
        "{sent:?}"
    );
    assert_eq!(r.truth, "simstate");
    // 10 Hz of message time through the whole 120 s window.
    assert!(sent.n >= 1190, "{}", sent.n);
}

#[test]
fn car_loop_outage_after_two_laps() {
    let r = run("car-loop_seed1.tlog", &[(250.0, 370.0)]);
    let comp = r.heading_error_deg.compensated.outage;
    let sent = r.sent_heading_error_deg.summary;
    assert!(r.heading_error_deg.raw.outage.rms.unwrap() >= 5.0);
    assert!(
        comp.rms.unwrap() <= 1.0 && comp.max_abs.unwrap() <= 3.0,
        "{comp:?}"
    );
    assert!(sent.rms.unwrap() <= 1.0, "{sent:?}");
}

#[test]
fn no_output_before_readiness_and_the_report_says_why() {
    // At 20 s GPS has been healthy for 10 s at most: the model cannot be ready.
    let r = run("car-loop_seed1.tlog", &[(20.0, 60.0), (480.0, 600.0)]);
    assert_eq!(r.outages.len(), 2);
    let early = &r.outages[0];
    assert!(!early.ready);
    assert_eq!(early.sent, 0);
    let why = early.not_ready_reason.as_deref().unwrap();
    assert!(why.contains("training samples"), "{why}");
    assert!(r.outages[1].ready && r.outages[1].sent > 1000);
}

#[test]
fn with_gps_healthy_an_ardupilot_gets_the_keepalive_until_ready_then_the_heading() {
    let r = run("car-loop_seed1.tlog", &[]);
    assert!(r.outages.is_empty());
    let ready_s = r.time_to_ready_s.unwrap();
    assert!(ready_s < 120.0);
    // 10 Hz of log time from the first attitude: keep-alives until ready
    // (a few seconds of start-up without ATTITUDE send nothing), headings after.
    let keepalive = r.sent["ODOMETRY"] as f64;
    let headings = r.sent["VISION_POSITION_ESTIMATE"] as f64;
    assert!(
        (keepalive / 10.0 - ready_s).abs() < 2.0,
        "{keepalive} keep-alives, ready at {ready_s} s"
    );
    assert!(
        (headings / 10.0 - (600.0 - ready_s)).abs() < 2.0,
        "{headings} headings, ready at {ready_s} s"
    );
    // Values once a second, one notice ("ready"), nothing unscored as an outage heading.
    assert_eq!(r.sent["NAMED_VALUE_FLOAT"], 5 * 600);
    assert_eq!(r.sent["STATUSTEXT"], 1);
    assert_eq!(r.sent_heading_error_deg.summary.n, 0);
}

#[test]
fn with_send_outage_nothing_is_sent_while_gps_is_healthy() {
    let mut cfg = Config::embedded();
    cfg.output.send = SendPolicy::Outage;
    cfg.output.notices = false;
    let r = replay(&cfg, &log("car-loop_seed1.tlog"), &ReplayOptions::default()).unwrap();
    assert!(r.outages.is_empty());
    assert!(r.sent.is_empty(), "{:?}", r.sent);
}

/// Seconds from the first record of the first GPS_RAW_INT without a 3D fix.
fn first_failing_gps(name: &str) -> f64 {
    let mut first = None;
    for rec in TlogReader::open(log(name)).unwrap() {
        let rec = rec.unwrap();
        let t0 = *first.get_or_insert(rec.time_usec);
        if let Ok(MavMessage::GPS_RAW_INT(g)) = rec.frame.parse() {
            if g.fix_type == GpsFixType::GPS_FIX_TYPE_NO_FIX {
                return (rec.time_usec - t0) as f64 * 1e-6;
            }
        }
    }
    panic!("{name}: no failing GPS_RAW_INT");
}

#[test]
fn a_real_gps_loss_in_the_log_is_detected_within_a_second() {
    let name = "car-loop_seed2_gpsloss.tlog";
    let fail = first_failing_gps(name);
    let r = run(name, &[]);
    assert_eq!(r.outages.len(), 1, "{:?}", r.outages);
    let o = &r.outages[0];
    assert!(
        o.start_s >= fail - 1e-6 && o.start_s - fail <= 1.0,
        "{} vs {fail}",
        o.start_s
    );
    assert!(o.ready && o.sent >= 950, "{o:?}");
    // GPS returns at 450 s and is healthy again 10 s later.
    assert!((o.end_s - 460.0).abs() < 1.0, "{}", o.end_s);
    let sent = r.sent_heading_error_deg.summary;
    assert!(sent.rms.unwrap() <= 1.0, "{sent:?}");
}

/// The codelever copter's gyro comes at 1.6 Hz, too slow to carry the
/// heading, so ATTITUDE (5 Hz) carries it. In the snap turn of its first GPS
/// loss (150° in 1.5 s) the rates at the ATTITUDEs do not explain all of
/// its increments; what is not followed goes out in σ. One event, so the
/// 2σ target is asserted and at 1σ only that σ is not too small.
#[test]
fn given_a_real_gps_loss_with_attitude_carrying_the_heading_then_sigma_covers_what_it_did_not_follow(
) {
    let r = run("codelever_copter_2013-10-13_1658.tlog", &[]);
    let sent = &r.sent_heading_error_deg;
    assert!(sent.summary.n >= 60, "{sent:?}");
    let (c1, c2) = (sent.within_1sigma.unwrap(), sent.within_2sigma.unwrap());
    assert!(c2 >= 0.93, "within 2σ {c2}");
    assert!(c1 >= 0.60, "within 1σ {c1}");
}

#[test]
fn the_outage_flag_masks_good_gps() {
    let r = run("car-loop_seed1.tlog", &[(300.0, 330.0)]);
    assert_eq!(r.outages.len(), 1);
    let o = &r.outages[0];
    assert!((o.start_s - 300.0).abs() < 0.2, "{}", o.start_s);
    // Masked until 330 s, then ten seconds of good reports.
    assert!((o.end_s - 340.0).abs() < 0.3, "{}", o.end_s);
    assert!(o.sent >= 390, "{}", o.sent);
}

#[test]
fn the_sent_file_holds_what_the_report_counts_with_record_times_of_the_cause() {
    let d = tempfile::tempdir().unwrap();
    let sent = d.path().join("sent.tlog");
    let opts = ReplayOptions {
        outages: vec![(480.0, 600.0)],
        sent: Some(sent.clone()),
        ..Default::default()
    };
    let r = replay(&Config::embedded(), &log("car-loop_seed1.tlog"), &opts).unwrap();
    let input_times: std::collections::HashSet<u64> = TlogReader::open(log("car-loop_seed1.tlog"))
        .unwrap()
        .map(|r| r.unwrap().time_usec)
        .collect();
    let mut n = 0;
    let mut prev_yaw: Option<f64> = None;
    let mut max_step = 0f64;
    let mut others = std::collections::BTreeMap::<String, u64>::new();
    for rec in TlogReader::open(&sent).unwrap() {
        let rec = rec.unwrap();
        assert!(input_times.contains(&rec.time_usec));
        let h = rec.frame.header();
        assert_eq!((h.system_id, h.component_id), (1, 197));
        let v = match rec.frame.parse().unwrap() {
            MavMessage::VISION_POSITION_ESTIMATE(v) => v,
            other => {
                *others.entry(other.message_name().to_string()).or_default() += 1;
                continue;
            }
        };
        assert_eq!((v.x, v.y, v.z), (0.0, 0.0, 0.0));
        assert!(v.covariance[20] > 0.0 && v.covariance[20].is_finite());
        assert!(v.covariance.iter().all(|c| c.is_finite()));
        assert_eq!(v.reset_counter, 0);
        if let Some(p) = prev_yaw {
            max_step = max_step.max(angle::diff(v.yaw as f64, p).abs());
        }
        prev_yaw = Some(v.yaw as f64);
        n += 1;
    }
    assert_eq!(n, r.sent["VISION_POSITION_ESTIMATE"]);
    // The rest: the keep-alive before ready, the values and notices.
    let names: Vec<&str> = others.keys().map(String::as_str).collect();
    assert_eq!(names, ["NAMED_VALUE_FLOAT", "ODOMETRY", "STATUSTEXT"]);
    for (k, c) in &others {
        assert_eq!(Some(c), r.sent.get(k), "{k}");
    }
    // A car turns at most ~25°/s: 0.1 s apart, no step above 5°.
    assert!(max_step.to_degrees() < 5.0, "{}", max_step.to_degrees());
}

#[test]
fn report_csv_and_plot_from_the_binary() {
    let d = tempfile::tempdir().unwrap();
    let (rep, csv, svg) = (
        d.path().join("r.json"),
        d.path().join("c.csv"),
        d.path().join("p.svg"),
    );
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .arg("replay")
        .arg(log("car-loop_seed1.tlog"))
        .args(["--outage", "480:600", "--report"])
        .arg(&rep)
        .arg("--csv")
        .arg(&csv)
        .arg("--plot")
        .arg(&svg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("GPS outage") && stdout.contains("compensated"),
        "{stdout}"
    );
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&rep).unwrap()).unwrap();
    for k in [
        "log",
        "messages",
        "skipped_bytes",
        "crc_errors",
        "duration_s",
        "mag_samples",
        "training_samples",
        "outages",
        "truth",
        "heading_error_deg",
        "sent",
    ] {
        assert!(j.get(k).is_some(), "report lacks {k}");
    }
    for a in ["raw", "compensated"] {
        for b in ["train", "outage"] {
            for s in ["n", "mean", "rms", "max_abs"] {
                assert!(j["heading_error_deg"][a][b][s].is_number(), "{a}.{b}.{s}");
            }
        }
    }
    assert!(j["outages"][0]["start_s"].is_number() && j["outages"][0]["end_s"].is_number());
    assert_eq!(j["truth"], "simstate");
    assert!(j["sent"]["VISION_POSITION_ESTIMATE"].as_u64().unwrap() > 1000);
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("time_s,log_s,raw_deg,compensated_deg,reference_deg,truth_deg,gps,sigma_deg")
    );
    assert!(lines.count() > 5900);
    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("compensated"));
}

#[test]
fn a_log_cut_mid_record_replays_what_it_holds() {
    let d = tempfile::tempdir().unwrap();
    let cut = d.path().join("cut.tlog");
    let bytes = std::fs::read(log("car-loop_seed1.tlog")).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2 + 17]).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .arg("replay")
        .arg(&cut)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = replay(&Config::embedded(), &cut, &ReplayOptions::default()).unwrap();
    assert!(
        r.skipped_bytes > 0 && r.skipped_bytes < 100,
        "{}",
        r.skipped_bytes
    );
    assert!(r.messages > 12_000);
}

#[test]
fn distort_then_replay_compensates_injected_iron() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("d.tlog");
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .arg("distort")
        .arg(log("car-loop_seed1.tlog"))
        .arg("--out")
        .arg(&out)
        .args([
            "--hard",
            "60,-40,20",
            "--soft",
            "1.05,0.03,0;0.03,0.96,0;0,0,1",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let opts = ReplayOptions {
        outages: vec![(480.0, 600.0)],
        ..Default::default()
    };
    let r = replay(&Config::embedded(), &out, &opts).unwrap();
    let e = &r.heading_error_deg;
    assert!(e.raw.outage.rms.unwrap() > 10.0, "{:?}", e.raw.outage);
    assert!(
        e.compensated.outage.rms.unwrap() < 1.5,
        "{:?}",
        e.compensated.outage
    );
}

#[test]
fn demo_prints_the_summary() {
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .arg("demo")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("GPS outage") && s.contains("headings sent"),
        "{s}"
    );
}

#[test]
fn the_papers_wavelet_denoising_runs_causally_in_replay() {
    let mut cfg = Config::embedded();
    cfg.input.wavelet = true;
    let opts = ReplayOptions {
        outages: vec![(480.0, 600.0)],
        ..Default::default()
    };
    let r = replay(&cfg, &log("car-loop_seed1.tlog"), &opts).unwrap();
    let comp = r.heading_error_deg.compensated.outage;
    assert!(comp.rms.unwrap() <= 1.0, "{comp:?}");
    assert_eq!(r.outages[0].sent, 1200);
}

#[test]
fn evaluate_tables_every_model_and_masks_the_tail_where_there_is_no_outage() {
    let d = tempfile::tempdir().unwrap();
    let json = d.path().join("e.json");
    let o = Command::new(env!("CARGO_BIN_EXE_magbridge"))
        .arg("evaluate")
        .arg(log("car-loop_seed1.tlog"))
        .arg(log("car-loop_seed2_gpsloss.tlog"))
        .args(["--models", "raw,paper", "--mask-tail", "0.2", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("| car-loop_seed1.tlog | paper | 480–600* |"),
        "{table}"
    );
    let rows: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 4);
    // The log with a GPS loss of its own is scored on it, not on a mask.
    assert_eq!(rows[2]["masked_tail"], false);
    assert!((rows[2]["outages"][0][0].as_f64().unwrap() - 360.0).abs() < 0.5);
    let rms = |i: usize| rows[i]["outage_rms"].as_f64().unwrap();
    assert!(rms(1) < 1.0 && rms(0) > 5.0, "{} {}", rms(0), rms(1));
}

/// With the rover example's `switch_source_set`, replay shows when the
/// autopilot would have been switched to set 2 and back, and `--sent` holds
/// the commands, as a live run sends them.
#[test]
fn replay_reports_the_source_set_switches_a_live_run_would_command() {
    let cfg = Config::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples/ardupilot-rover.toml"),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let sent = dir.path().join("sent.tlog");
    let opts = ReplayOptions {
        sent: Some(sent.clone()),
        ..Default::default()
    };
    let r = replay(&cfg, &log("car-loop_seed2_gpsloss.tlog"), &opts).unwrap();
    let sets: Vec<(u8, f64)> = r.source_sets.iter().map(|s| (s.set, s.log_s)).collect();
    assert_eq!(r.outages.len(), 1);
    let o = &r.outages[0];
    // Set 2 with the outage's first heading, set 1 once GPS is healthy again.
    assert_eq!(sets.len(), 2, "{sets:?}");
    assert_eq!(sets[0].0, 2);
    assert!((sets[0].1 - o.start_s).abs() < 0.5, "{sets:?} {o:?}");
    assert_eq!(sets[1].0, 1);
    assert!(
        sets[1].1 >= o.end_s - 0.5 && sets[1].1 < o.end_s + 15.0,
        "{sets:?} {o:?}"
    );
    let bytes = std::fs::read(&sent).unwrap();
    let commanded: Vec<f32> = TlogReader::new(&bytes[..])
        .filter_map(|rec| match rec.ok()?.frame.parse().ok()? {
            MavMessage::COMMAND_LONG(c)
                if c.command
                    == mavlink::dialects::ardupilotmega::MavCmd::MAV_CMD_SET_EKF_SOURCE_SET =>
            {
                Some(c.param1)
            }
            _ => None,
        })
        .collect();
    assert_eq!(commanded, [2.0, 1.0]);
    // The default config leaves the autopilot's sources alone.
    assert!(run("car-loop_seed2_gpsloss.tlog", &[])
        .source_sets
        .is_empty());
}
