//! Tests of the simulator: parse what it wrote and check it against the truth.

use mavlink::dialects::ardupilotmega::{GpsFixType, MavAutopilot, MavMessage, MavType};
use mavlink::{MavHeader, Message};
use nalgebra::{Rotation3, UnitQuaternion};

use super::kinematics::tilt_compensated_heading;
use super::stream::Stream;
use super::telemetry::DT;
use super::*;
use crate::estimator::angle;
use crate::tlog::STX_V2;

mod motion;

fn opts(scenario: Scenario, seconds: Option<f64>, seed: u64) -> SimOptions {
    SimOptions {
        scenario,
        seconds,
        seed,
        ..Default::default()
    }
}

fn run_to_vec(o: &SimOptions) -> (Vec<u8>, SimSummary) {
    let mut w = TlogWriter::new(Vec::new());
    let s = simulate(o, &mut w).unwrap();
    (w.finish().unwrap(), s)
}

fn run_perfect(o: &SimOptions) -> (Vec<u8>, SimSummary) {
    let mut w = TlogWriter::new(Vec::new());
    let s = run(o, true, &mut w).unwrap();
    (w.finish().unwrap(), s)
}

/// One parsed record.
struct Rec {
    t_us: u64,
    header: MavHeader,
    msg: MavMessage,
}

/// Parses the bytes directly: 8-byte BE timestamp, then an unsigned v2
/// packet; checks the framing and the CRC of every packet.
fn parse(bytes: &[u8]) -> Vec<Rec> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        assert!(i + 8 + 12 <= bytes.len(), "truncated record at {i}");
        let t_us = u64::from_be_bytes(bytes[i..i + 8].try_into().unwrap());
        i += 8;
        assert_eq!(bytes[i], STX_V2, "not a v2 packet at {i}");
        assert_eq!(bytes[i + 2], 0, "incompat flags (signed?) at {i}");
        let len = bytes[i + 1] as usize;
        let n = 10 + len + 2;
        let frame = Frame::from_bytes_unchecked(&bytes[i..i + n]);
        let id = frame.msg_id();
        let crc = mavlink::calculate_crc(&bytes[i + 1..i + 10 + len], MavMessage::extra_crc(id));
        assert_eq!(
            crc.to_le_bytes(),
            bytes[i + 10 + len..i + n],
            "CRC of msg {id}"
        );
        out.push(Rec {
            t_us,
            header: frame.header(),
            msg: frame.parse().unwrap(),
        });
        i += n;
    }
    out
}

fn name(msg: &MavMessage) -> &'static str {
    msg.message_name()
}

fn truth_run(scenario: Scenario, seconds: f64, seed: u64) -> Vec<vehicles::Truth> {
    let mut mission_rng = Stream::Mission.rng(seed);
    let mut traj_rng = Stream::Trajectory.rng(seed);
    let mut v = scenario.vehicle(seconds, DT, &mut mission_rng);
    let ticks = (seconds * f64::from(TICK_HZ)).round() as u64;
    (0..ticks).map(|_| v.advance(DT, &mut traj_rng)).collect()
}

fn rot(euler: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        kinematics::body_to_ned(euler),
    ))
}

fn deg(d: f64) -> f64 {
    d.to_radians()
}

#[test]
fn same_options_give_identical_bytes() {
    let mut o = opts(Scenario::CopterSurvey, Some(120.0), 11);
    o.outages = vec![(30.0, 60.0)];
    let (a, sa) = run_to_vec(&o);
    let (b, sb) = run_to_vec(&o);
    assert_eq!(a, b);
    assert_eq!(
        serde_json::to_string(&sa).unwrap(),
        serde_json::to_string(&sb).unwrap()
    );
    for sc in Scenario::ALL {
        let o = opts(sc, Some(30.0), 5);
        assert_eq!(run_to_vec(&o).0, run_to_vec(&o).0, "{sc}");
        let other = opts(sc, Some(30.0), 6);
        assert_ne!(
            run_to_vec(&o).0,
            run_to_vec(&other).0,
            "{sc}: the seed must matter"
        );
    }
}

#[test]
fn record_counts_follow_the_rates() {
    // Rates in Hz: HEARTBEAT, SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT,
    // ATTITUDE (= SIMSTATE), RAW_IMU.
    let expect = [
        (Scenario::CarLoop, [1, 1, 5, 5, 10, 10], 25_200),
        (Scenario::Figure8, [1, 1, 5, 5, 20, 25], 46_200),
        (Scenario::CopterSurvey, [1, 2, 5, 5, 10, 50], 49_800),
        (Scenario::PlaneOrbit, [1, 1, 5, 5, 20, 25], 46_200),
    ];
    for (sc, hz, total) in expect {
        let (bytes, s) = run_to_vec(&opts(sc, None, 1));
        assert_eq!(s.duration_s, 600.0);
        assert_eq!(s.records, total, "{sc}");
        let recs = parse(&bytes);
        assert_eq!(recs.len() as u64, total, "{sc}");
        let mut counts = BTreeMap::new();
        for r in &recs {
            *counts.entry(name(&r.msg).to_string()).or_insert(0u64) += 1;
        }
        assert_eq!(counts, s.messages, "{sc}");
        let names = [
            "HEARTBEAT",
            "SYS_STATUS",
            "GPS_RAW_INT",
            "GLOBAL_POSITION_INT",
            "ATTITUDE",
            "RAW_IMU",
        ];
        for (n, r) in names.iter().zip(hz) {
            assert_eq!(counts.get(*n).copied(), Some(600 * r), "{sc} {n}");
        }
        assert_eq!(counts.get("SIMSTATE"), counts.get("ATTITUDE"), "{sc}");

        // Framing: system 1, autopilot component, sequence +1 per message,
        // timestamps from the start date on and never backwards.
        assert_eq!(recs[0].t_us, s.start_unix_us);
        for (i, r) in recs.iter().enumerate() {
            assert_eq!((r.header.system_id, r.header.component_id), (1, 1));
            assert_eq!(r.header.sequence, (i % 256) as u8);
            if i > 0 {
                assert!(
                    r.t_us >= recs[i - 1].t_us,
                    "{sc}: time goes back at record {i}"
                );
            }
            let lag = r.t_us - s.start_unix_us;
            assert!(lag < 600_000_000 + 5_000, "{sc}: record {i} at +{lag} µs");
        }
        let hb = recs.iter().find_map(|r| match &r.msg {
            MavMessage::HEARTBEAT(h) => Some(h.clone()),
            _ => None,
        });
        let hb = hb.unwrap();
        let want = match sc {
            Scenario::CarLoop
            | Scenario::Figure8
            | Scenario::RoverCourse
            | Scenario::RoverGentle => MavType::MAV_TYPE_GROUND_ROVER,
            Scenario::CopterSurvey => MavType::MAV_TYPE_QUADROTOR,
            Scenario::PlaneOrbit => MavType::MAV_TYPE_FIXED_WING,
        };
        assert_eq!(hb.mavtype, want);
        assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    }
}

#[test]
fn logs_stay_under_three_megabytes() {
    for sc in Scenario::ALL {
        let (bytes, s) = run_to_vec(&opts(sc, None, 2));
        assert_eq!(bytes.len() as u64, s.bytes);
        assert!(bytes.len() <= 3_000_000, "{sc}: {} bytes", bytes.len());
    }
}

/// Raw heading errors recomputed from the log: RAW_IMU field, SIMSTATE
/// attitude (only where SIMSTATE went out one tick, 5 ms, before), plus the
/// declination.
fn raw_errors_from_log(recs: &[Rec], declination_deg: f64) -> Vec<f64> {
    let mut last_sim = None;
    let mut errs = Vec::new();
    for r in recs {
        match &r.msg {
            MavMessage::SIMSTATE(m) => last_sim = Some((r.t_us, m.clone())),
            MavMessage::RAW_IMU(m) => {
                if let Some((_, sim)) = last_sim.as_ref().filter(|(t, _)| r.t_us - t < 7_000) {
                    let field =
                        Vector3::new(f64::from(m.xmag), f64::from(m.ymag), f64::from(m.zmag));
                    let h =
                        tilt_compensated_heading(field, f64::from(sim.roll), f64::from(sim.pitch));
                    let e = angle::diff(h + deg(declination_deg), f64::from(sim.yaw));
                    errs.push(e.to_degrees());
                }
            }
            _ => {}
        }
    }
    errs
}

#[test]
fn car_loop_raw_heading_error_is_in_band() {
    for seed in 0..6 {
        let (bytes, s) = run_to_vec(&opts(Scenario::CarLoop, None, seed));
        assert!(
            (5.0..=9.0).contains(&s.raw_error_rms_deg)
                && (12.0..=18.0).contains(&s.raw_error_max_deg),
            "seed {seed}: rms {:.2} max {:.2}",
            s.raw_error_rms_deg,
            s.raw_error_max_deg
        );
        assert!((4.5..5.5).contains(&s.laps), "seed {seed}: {} laps", s.laps);
        assert_eq!(s.heading_sectors_covered, 12);
        if seed == 0 {
            let errs = raw_errors_from_log(&parse(&bytes), s.declination_deg);
            let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
            assert!(
                (rms - s.raw_error_rms_deg).abs() < 0.05,
                "log {rms} vs summary {}",
                s.raw_error_rms_deg
            );
        }
    }
}

#[test]
fn other_scenarios_raw_error_is_in_band() {
    for seed in 0..4 {
        let s = run_to_vec(&opts(Scenario::Figure8, None, seed)).1;
        assert!(
            (10.0..=16.0).contains(&s.raw_error_rms_deg),
            "figure8 {seed}: {}",
            s.raw_error_rms_deg
        );
        let s = run_to_vec(&opts(Scenario::CopterSurvey, None, seed)).1;
        assert!(
            (8.5..=15.5).contains(&s.raw_error_rms_deg),
            "copter {seed}: {}",
            s.raw_error_rms_deg
        );
    }
}

#[test]
fn wmm_declination_is_applied() {
    // The crate's own documented value: 37.03 N, 7.91 W, 100 m, 2029-01-15: −0.17°.
    let f = GeomagneticField::new(
        Length::new::<meter>(100.0),
        Angle::new::<degree>(37.03),
        Angle::new::<degree>(-7.91),
        Date::from_ordinal_date(2029, 15).unwrap(),
    )
    .unwrap();
    assert!((f64::from(f.declination().get::<degree>()) + 0.17).abs() < 0.005);

    // Our places: Munich ≈ 4° E, the SITL home ≈ 12.5° E (SITL logs show the
    // raw heading offset by about −12 to −13.6°), Tromsø inclination ≈ 78°.
    let s = run_to_vec(&opts(Scenario::CarLoop, Some(1.0), 0)).1;
    assert!(
        (3.5..5.0).contains(&s.declination_deg),
        "{}",
        s.declination_deg
    );
    assert!((s.field_ned_mgauss[0] - 210.0).abs() < 15.0);
    let s = run_to_vec(&opts(Scenario::PlaneOrbit, Some(1.0), 0)).1;
    assert!(
        (11.5..13.5).contains(&s.declination_deg),
        "{}",
        s.declination_deg
    );
    let s = run_to_vec(&opts(Scenario::Figure8, Some(1.0), 0)).1;
    assert!(
        (75.0..80.0).contains(&s.inclination_deg),
        "{}",
        s.inclination_deg
    );

    // With a perfect sensor the raw magnetic heading sits at −declination from
    // the true yaw, and adding the declination closes the gap.
    for sc in [Scenario::CarLoop, Scenario::CopterSurvey] {
        let (bytes, s) = run_perfect(&opts(sc, Some(120.0), 0));
        let recs = parse(&bytes);
        let without = raw_errors_from_log(&recs, 0.0);
        let mean = without.iter().sum::<f64>() / without.len() as f64;
        assert!(
            (mean + s.declination_deg).abs() < 0.15,
            "{sc}: offset {mean} vs decl {}",
            s.declination_deg
        );
        assert!(s.raw_error_rms_deg < 0.5, "{sc}: {}", s.raw_error_rms_deg);
        let with = raw_errors_from_log(&recs, s.declination_deg);
        assert!(with.iter().all(|e| e.abs() < 1.5), "{sc}");
    }
}

#[test]
fn gps_has_no_fix_exactly_inside_the_outages() {
    let mut o = opts(Scenario::CopterSurvey, Some(240.0), 9);
    o.outages = vec![(50.0, 110.0), (150.4, 151.3), (200.0, 200.2)];
    let (bytes, s) = run_to_vec(&o);
    let recs = parse(&bytes);
    let t0 = recs[0].t_us;
    let window_us: Vec<(u64, u64)> = o
        .outages
        .iter()
        .map(|&(a, b)| ((a * 1e6) as u64, (b * 1e6) as u64))
        .collect();
    let mut no_fix = 0;
    let mut settled_after = 0.0f64;
    for r in &recs {
        let MavMessage::GPS_RAW_INT(g) = &r.msg else {
            continue;
        };
        let rel = r.t_us - t0;
        let inside = window_us.iter().any(|&(a, b)| rel >= a && rel < b);
        if inside {
            no_fix += 1;
            assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_NO_FIX, "at +{rel} µs");
            assert!(
                g.satellites_visible <= 3
                    && g.eph == 9999
                    && g.h_acc > 100_000
                    && g.vel_acc > 10_000
            );
        } else {
            assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_3D_FIX, "at +{rel} µs");
            assert!((10..=14).contains(&g.satellites_visible));
            assert!((80..=120).contains(&g.eph), "eph {}", g.eph);
            assert!((800..=4000).contains(&g.h_acc), "h_acc {}", g.h_acc);
            assert!((100..=600).contains(&g.vel_acc), "vel_acc {}", g.vel_acc);
            if rel > 140_000_000 && rel < 150_000_000 {
                settled_after = settled_after.max(f64::from(g.h_acc));
            }
        }
    }
    assert_eq!(no_fix, s.gps_no_fix_records);
    // 60 s + 0.9 s + 0.2 s of 5 Hz: 300 + 4 or 5 + 1.
    assert!((305..=306).contains(&no_fix), "{no_fix}");
    assert!(
        settled_after <= 1500.0,
        "h_acc settles after the fix returns: {settled_after}"
    );
}

#[test]
fn attitude_yaw_drifts_in_an_outage_and_recovers() {
    for seed in 0..4 {
        let mut o = opts(Scenario::CarLoop, Some(260.0), seed);
        o.outages = vec![(100.0, 160.0)];
        let (bytes, s) = run_to_vec(&o);
        let recs = parse(&bytes);
        let t0 = recs[0].t_us;
        let mut sim_yaw = None;
        let mut errs: Vec<(f64, f64)> = Vec::new();
        for r in &recs {
            match &r.msg {
                MavMessage::ATTITUDE(a) => sim_yaw = Some(f64::from(a.yaw)),
                MavMessage::SIMSTATE(m) => {
                    if let Some(y) = sim_yaw {
                        let e = angle::diff(y, f64::from(m.yaw)).to_degrees();
                        errs.push(((r.t_us - t0) as f64 * 1e-6, e));
                    }
                }
                _ => {}
            }
        }
        let mean_abs = |a: f64, b: f64| {
            let v: Vec<f64> = errs
                .iter()
                .filter(|(t, _)| *t >= a && *t < b)
                .map(|(_, e)| e.abs())
                .collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        let rms_before = {
            let v: Vec<f64> = errs
                .iter()
                .filter(|(t, _)| *t < 100.0)
                .map(|(_, e)| e * e)
                .collect();
            (v.iter().sum::<f64>() / v.len() as f64).sqrt()
        };
        assert!(rms_before < 0.8, "seed {seed}: healthy rms {rms_before}");
        assert!(
            mean_abs(155.0, 160.0) > 1.2,
            "seed {seed}: drift {}",
            mean_abs(155.0, 160.0)
        );
        assert!(
            mean_abs(200.0, 260.0) < 0.8,
            "seed {seed}: after {}",
            mean_abs(200.0, 260.0)
        );
        assert!(s.attitude_yaw_error_max_deg > 1.5);
    }
}

#[test]
fn outages_leave_the_magnetometer_alone() {
    let mut o = opts(Scenario::Figure8, Some(120.0), 21);
    let raw = |bytes: &[u8]| -> Vec<RawImu> {
        parse(bytes)
            .into_iter()
            .filter_map(|r| match r.msg {
                MavMessage::RAW_IMU(m) => Some(m),
                _ => None,
            })
            .collect()
    };
    type RawImu = mavlink::dialects::ardupilotmega::RAW_IMU_DATA;
    let clean = raw(&run_to_vec(&o).0);
    o.outages = vec![(20.0, 70.0)];
    let with_outage = raw(&run_to_vec(&o).0);
    assert_eq!(clean, with_outage);
}

#[test]
fn bad_options_are_refused_with_a_reason() {
    let mut w = TlogWriter::new(Vec::new());
    for bad in [f64::NAN, 0.0, -5.0, 1e9, f64::INFINITY] {
        let e = simulate(&opts(Scenario::CarLoop, Some(bad), 0), &mut w).unwrap_err();
        assert!(matches!(e, SimError::InvalidDuration(_)));
        assert!(e.to_string().starts_with("seconds = "), "{e}");
    }
    for (w_bad, reason) in [
        ((f64::NAN, 3.0), "finite"),
        ((-1.0, 3.0), "≥ 0"),
        ((5.0, 5.0), "after start"),
        ((5.0, 2.0), "after start"),
    ] {
        let mut o = opts(Scenario::CarLoop, Some(10.0), 0);
        o.outages = vec![(1.0, 2.0), w_bad];
        let e = simulate(&o, &mut w).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.starts_with("outages[1] = ") && msg.contains(reason),
            "{msg}"
        );
    }
    type Set = fn(&mut SimOptions, f64);
    let levels: [(&str, Set, [f64; 3], &str); 2] = [
        (
            "attitude_yaw_error_deg = ",
            |o, v| o.attitude_yaw_error_deg = Some(v),
            [f64::NAN, -0.1, 31.0],
            "between 0 and 30",
        ),
        (
            "mag_drift_mgauss = ",
            |o, v| o.mag_drift_mgauss = Some(v),
            [f64::NAN, -1.0, 501.0],
            "between 0 and 500",
        ),
    ];
    for (field, set, bads, range) in levels {
        for bad in bads {
            let mut o = opts(Scenario::CarLoop, Some(10.0), 0);
            set(&mut o, bad);
            let e = simulate(&o, &mut w).unwrap_err().to_string();
            assert!(e.starts_with(field) && e.contains(range), "{e}");
        }
    }
    assert_eq!(w.records(), 0, "nothing written for refused options");

    for sc in Scenario::ALL {
        assert_eq!(sc.to_string().parse::<Scenario>(), Ok(sc));
    }
    let e = "car".parse::<Scenario>().unwrap_err().to_string();
    assert!(
        e.contains("`car`") && e.contains("car-loop, figure8, copter-survey, plane-orbit"),
        "{e}"
    );

    // Outages past the end of the run and overlapping windows are fine.
    let mut o = opts(Scenario::CarLoop, Some(10.0), 0);
    o.outages = vec![(2.0, 6.0), (4.0, 8.0), (100.0, 200.0)];
    let s = simulate(&o, &mut w).unwrap();
    assert_eq!(s.gps_no_fix_records, 30);
}

/// A perfect reference and a magnetometer that does not drift, for
/// measuring what each adds to an outage's error and to its σ.
#[test]
fn the_reference_error_and_the_drift_can_be_set_and_zero_is_none() {
    let base = opts(Scenario::CarLoop, Some(120.0), 4);
    let (default_bytes, d) = run_to_vec(&base);
    let same = SimOptions {
        attitude_yaw_error_deg: Some(DEFAULT_ATTITUDE_YAW_ERROR_DEG),
        mag_drift_mgauss: Some(d.mag_drift_sigma_mgauss),
        ..base.clone()
    };
    assert_eq!(
        run_to_vec(&same).0,
        default_bytes,
        "the defaults, spelt out"
    );
    let (_, z) = run_to_vec(&SimOptions {
        attitude_yaw_error_deg: Some(0.0),
        mag_drift_mgauss: Some(0.0),
        ..base
    });
    assert_eq!(z.mag_drift_sigma_mgauss, 0.0);
    assert_eq!(z.mag_drift_max_mgauss, [0.0; 3]);
    assert!(
        d.mag_drift_max_mgauss.iter().any(|&m| m > 0.1),
        "{:?}",
        d.mag_drift_max_mgauss
    );
    // ATTITUDE keeps only its per-message noise (0.05°).
    assert!(
        z.attitude_yaw_error_rms_deg < 0.08,
        "{}",
        z.attitude_yaw_error_rms_deg
    );
    assert!(
        d.attitude_yaw_error_rms_deg > 0.15,
        "{}",
        d.attitude_yaw_error_rms_deg
    );
}

#[test]
fn summary_reports_the_error_model() {
    let (_, s) = run_to_vec(&opts(Scenario::CopterSurvey, None, 3));
    assert!(s.current_mgauss_per_a.iter().all(|c| c.abs() > 0.1));
    assert!(s.current_a_range.is_some());
    let [lo, hi] = s.current_a_range.unwrap();
    assert!(lo < 1.0 && hi > 30.0);
    assert!(s.hard_iron_mgauss.iter().all(|h| h.abs() <= 160.0));
    for (i, row) in s.soft_iron.iter().enumerate() {
        for (j, &v) in row.iter().enumerate() {
            let off = if i == j { (v - 1.0).abs() } else { v.abs() };
            assert!(off < 0.15, "S[{i}][{j}] = {v}");
        }
    }
    assert!((1.0..=3.0).contains(&s.mount_error_deg[2].abs()));
    let car = run_to_vec(&opts(Scenario::CarLoop, Some(5.0), 3)).1;
    assert_eq!(car.current_mgauss_per_a, [0.0; 3]);
    assert!(car.current_a_range.is_none());
    let json = serde_json::to_value(&s).unwrap();
    assert_eq!(json["scenario"], "copter-survey");
}

#[test]
#[ignore = "prints per-seed figures for tuning"]
fn explore() {
    let only: Option<Scenario> = std::env::var("SIM_SCENARIO")
        .ok()
        .and_then(|s| s.parse().ok());
    let seeds: u64 = std::env::var("SIM_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    for sc in Scenario::ALL
        .into_iter()
        .filter(|sc| only.is_none_or(|o| o == *sc))
    {
        for seed in 0..seeds {
            let (bytes, s) = run_to_vec(&opts(sc, None, seed));
            println!(
                "{sc} seed {seed}: {} B laps {:.2} raw rms {:.2} max {:.2} mean {:.2} sweep pk {:.2} rms {:.2} hard {:?} cur {:?} sectors {} att {:.2}/{:.2}",
                bytes.len(),
                s.laps,
                s.raw_error_rms_deg,
                s.raw_error_max_deg,
                s.raw_error_mean_deg,
                s.sweep_error_peak_deg,
                s.sweep_error_rms_deg,
                s.hard_iron_mgauss.map(|x| x.round()),
                s.current_a_range.map(|r| r.map(|x| x.round())),
                s.heading_sectors_covered,
                s.attitude_yaw_error_rms_deg,
                s.attitude_yaw_error_max_deg,
            );
        }
    }
}

#[test]
fn an_anomaly_parses_is_checked_and_rises_and_falls_in_its_window() {
    let a = Anomaly::parse("300:340:150").unwrap();
    assert_eq!(
        (a.start_s, a.end_s, a.strength_mgauss),
        (300.0, 340.0, 150.0)
    );
    for bad in [
        "300:340",
        "a:340:1",
        "340:300:1",
        "-1:3:1",
        "1:3:-5",
        "1:3:nan",
    ] {
        assert!(Anomaly::parse(bad).is_err(), "{bad}");
    }
    assert_eq!(a.field_ned_mg(299.9).norm(), 0.0);
    assert!((a.field_ned_mg(320.0).norm() - 150.0).abs() < 1e-9);
    assert!(a.field_ned_mg(302.0).norm() < 10.0);
    assert_eq!(a.field_ned_mg(340.0).norm(), 0.0);
    let mut o = opts(Scenario::CarLoop, Some(10.0), 1);
    o.anomalies = vec![Anomaly {
        start_s: 5.0,
        end_s: 1.0,
        strength_mgauss: 10.0,
    }];
    let mut w = TlogWriter::new(Vec::new());
    assert!(matches!(
        simulate(&o, &mut w),
        Err(SimError::InvalidAnomaly { index: 0, .. })
    ));
}
