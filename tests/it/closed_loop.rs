//! The closed loop with the EKF3-like autopilot model: the simulator's
//! records through the real core, what the core sends back into the model,
//! and the autopilot's own yaw scored against the truth.
//!
//! Figures: `cargo test --release --test it closed_loop -- --nocapture`.

use magbridge::config::Config;
use magbridge::estimator::angle;
use magbridge::replay::report::ErrorStats;
use magbridge::sim::autopilot::{Ekf3Params, GyroBias};
use magbridge::sim::closed_loop::{self, ClosedLoopOptions, ClosedLoopReport};
use magbridge::sim::{AutopilotKind, GyroError, Scenario, SimOptions};
use mavlink::dialects::ardupilotmega::MavMessage;

/// 10 min with GPS, a 120 s outage, 60 s with GPS back.
const OUTAGE: (f64, f64) = (600.0, 720.0);
const SECONDS: f64 = 780.0;

/// The SITL course (S-curves and loops, a 10° compass, inclination −66°)
/// as ArduPilot would report it, with `VISO_YAW_M_NSE = 0.05`.
fn rover_course(seed: u64) -> SimOptions {
    let mut params = Ekf3Params::rover();
    params.viso_yaw_m_nse = 0.05;
    SimOptions {
        scenario: Scenario::RoverCourse,
        seconds: Some(SECONDS),
        seed,
        outages: vec![OUTAGE],
        ekf3: Some(params),
        ..SimOptions::default().ardupilot_like()
    }
}

fn with_source_switch() -> Config {
    let mut cfg = Config::embedded();
    cfg.output.switch_source_set = true;
    cfg
}

/// The closed loop of `o` with the core switching source sets, printed
/// under `label`.
fn with_magbridge(o: &SimOptions, label: &str) -> ClosedLoopReport {
    let r = closed_loop::run(
        o,
        Some(&with_source_switch()),
        &ClosedLoopOptions::default(),
    )
    .unwrap();
    println!("{label}, magbridge:\n{}", r.human());
    r
}

/// The same run with nothing sent: the autopilot on its compass.
fn without_magbridge(o: &SimOptions, label: &str) -> ClosedLoopReport {
    let r = closed_loop::run(o, None, &ClosedLoopOptions::default()).unwrap();
    println!("{label}, the autopilot alone (set 1):\n{}", r.human());
    r
}

fn closed(seed: u64) -> ClosedLoopReport {
    with_magbridge(&rover_course(seed), &format!("seed {seed}"))
}

fn alone(seed: u64) -> ClosedLoopReport {
    without_magbridge(&rover_course(seed), &format!("seed {seed}"))
}

fn rms(s: &magbridge::replay::report::Summary) -> f64 {
    s.rms.unwrap_or(f64::NAN)
}

fn max(s: &magbridge::replay::report::Summary) -> f64 {
    s.max_abs.unwrap_or(f64::NAN)
}

#[test]
fn given_the_rover_course_alone_when_gps_is_lost_on_set_1_then_the_learned_compass_carries_the_yaw_and_arming_is_refused(
) {
    let r = alone(1);
    let out = &r.autopilot_yaw.outage;
    assert!((0.5..3.5).contains(&rms(out)) && max(out) < 6.0, "{out:?}");
    assert!(rms(&r.autopilot_yaw.with_gps_last_5_min) < 1.5);
    assert!(r.armed_at_s.is_none());
    assert!(r
        .arming
        .iter()
        .all(|a| a.refusal == Some("PreArm: VisOdom: not healthy")));
    assert_eq!((r.final_source_set, r.yaw_resets), (1, 0));
}

/// What holds with today's core: the switch to the outage set and back,
/// the alignment at the switch, fusion, and arming once headings flow.
#[test]
fn given_the_rover_course_when_the_core_closes_the_loop_then_the_autopilot_switches_fuses_and_switches_back(
) {
    for seed in [1, 2] {
        let r = closed(seed);
        let sets: Vec<u8> = r.source_sets.iter().map(|s| s.1).collect();
        assert_eq!(sets, [2, 1], "{:?}", r.source_sets);
        assert!(r.source_sets.iter().all(|s| s.2), "acknowledged");
        let (to2, to1) = (r.source_sets[0].0, r.source_sets[1].0);
        assert!((OUTAGE.0..OUTAGE.0 + 2.0).contains(&to2), "{to2}");
        assert!((OUTAGE.1..OUTAGE.1 + 30.0).contains(&to1), "{to1}");
        assert_eq!((r.vpe.aligned, r.yaw_resets, r.final_source_set), (1, 2, 1));
        assert!(r.vpe.fused > 1000, "{:?}", r.vpe);
        assert!(r.armed_at_s.is_some(), "{:?}", r.arming);
        let out = &r.autopilot_yaw.outage;
        assert!(rms(out) < 5.0 && max(out) < 10.0, "{out:?}");
        assert!(rms(&r.autopilot_yaw.after_60_s) < 2.5);
    }
}

#[test]
fn given_the_same_options_when_the_closed_loop_runs_twice_then_the_reports_are_identical() {
    let a = serde_json::to_string(&closed(3)).unwrap();
    let b = serde_json::to_string(&closed(3)).unwrap();
    assert_eq!(a, b);
}

/// The in-project acceptance of the work on how ArduPilot consumes our
/// heading.
#[test]
fn given_the_rover_course_when_the_core_closes_the_loop_then_the_autopilot_yaw_is_within_1_deg_rms_through_the_outage(
) {
    for seed in [1, 2] {
        let base = alone(seed);
        let r = closed(seed);
        let out = &r.autopilot_yaw.outage;
        assert!(rms(out) <= 1.0 && max(out) <= 3.0, "{out:?}");
        assert!(rms(out) < rms(&base.autopilot_yaw.outage) / 3.0 + 0.5);
        assert!(
            rms(&r.sent_yaw.outage_last_60_s) <= rms(&r.sent_yaw.outage_first_60_s) + 0.3,
            "{:?}",
            r.sent_yaw
        );
        assert!(r.armed_at_s.is_some_and(|t| t < 60.0), "{:?}", r.arming);
        assert!(!r.notices.is_empty());
        let back = r.source_sets.iter().find(|s| s.1 == 1 && s.0 >= OUTAGE.1);
        assert!(
            back.is_some_and(|s| s.0 - OUTAGE.1 <= 15.0),
            "{:?}",
            r.source_sets
        );
        assert!(nan_or_at_most(
            rms(&r.sent_yaw.with_gps_last_5_min),
            rms(&r.autopilot_yaw.with_gps_last_5_min) + 0.2
        ));
    }
}

/// No heading sent with GPS is no heading worse than the autopilot's.
fn nan_or_at_most(x: f64, limit: f64) -> bool {
    x.is_nan() || x <= limit
}

/// ATTITUDE yaw against the truth over the last 5 of 10 minutes with GPS.
fn attitude_error_with_gps(scenario: Scenario) -> ErrorStats {
    let opts = SimOptions {
        scenario,
        seconds: Some(600.0),
        seed: 1,
        autopilot: AutopilotKind::Ekf3,
        ..SimOptions::default()
    };
    let mut s = ErrorStats::default();
    let mut last = None;
    for (t_us, frame) in magbridge::sim::records(&opts).unwrap() {
        match frame.parse() {
            Ok(MavMessage::ATTITUDE(a)) => last = Some((t_us, f64::from(a.yaw))),
            Ok(MavMessage::SIMSTATE(t)) => {
                if let Some((at_us, yaw)) = last.take() {
                    if at_us >= 300_000_000 + first_us(scenario) {
                        s.add(angle::diff(yaw, f64::from(t.yaw)));
                    }
                }
            }
            _ => {}
        }
    }
    s
}

fn first_us(scenario: Scenario) -> u64 {
    let opts = SimOptions {
        scenario,
        seconds: Some(0.01),
        ..SimOptions::default()
    };
    magbridge::sim::records(&opts).unwrap()[0].0
}

#[test]
fn given_gps_when_driving_gently_then_the_autopilots_yaw_keeps_the_compass_error_and_when_driving_hard_it_does_not(
) {
    let gentle = attitude_error_with_gps(Scenario::RoverGentle);
    let hard = attitude_error_with_gps(Scenario::RoverCourse);
    println!(
        "ATTITUDE yaw vs truth with GPS, last 5 min: gentle {:.2}° RMS, hard {:.2}° RMS",
        gentle.rms_deg(),
        hard.rms_deg()
    );
    assert!(gentle.rms_deg() >= 5.0, "{:?}", gentle.summary());
    assert!(hard.rms_deg() <= 2.0, "{:?}", hard.summary());
}

/// The gentle course (slow S-curves and steady turns ≤ 17°/s) with ArduPilot's
/// defaults otherwise: EKF3's yaw with GPS keeps most of the compass's error.
fn gentle(seed: u64) -> ClosedLoopReport {
    let mut o = rover_course(seed);
    o.scenario = Scenario::RoverGentle;
    with_magbridge(&o, &format!("seed {seed}, gentle course"))
}

#[test]
fn given_the_gentle_course_when_gps_is_healthy_then_our_compensated_heading_is_within_1_5_deg_while_the_autopilots_is_5_deg_off(
) {
    for seed in [1, 2] {
        let r = gentle(seed);
        let autopilot = rms(&r.autopilot_yaw.with_gps_last_5_min);
        let compensated = rms(&r.compensated_yaw.with_gps_last_5_min);
        let sent = rms(&r.sent_yaw.with_gps_last_5_min);
        assert!(autopilot > 5.0, "{autopilot}");
        assert!(compensated <= 1.5, "{compensated}");
        assert!(sent < autopilot / 3.0, "{sent} vs {autopilot}");
        assert!(rms(&r.autopilot_yaw.outage) < 1.5, "{:?}", r.autopilot_yaw);
    }
}

#[test]
fn given_the_gentle_course_when_gps_is_healthy_then_lost_then_the_sent_heading_stays_within_1_5_deg(
) {
    for seed in [1, 2] {
        let r = gentle(seed);
        assert!(
            rms(&r.sent_yaw.with_gps_last_5_min) <= 1.5,
            "{:?}",
            r.sent_yaw
        );
        assert!(rms(&r.sent_yaw.outage) <= 1.5, "{:?}", r.sent_yaw);
    }
}

/// A gyro whose bias walks 4.5e-4 rad/s/√s on every axis (a random walk ten
/// times what SITL's drift does in two minutes, a hundred times a real
/// MEMS gyro's): the gyro carry cannot be checked fast enough by our heading.
/// What must hold: the autopilot still arms, switches and comes back, and
/// the heading it flies stays within a few degrees.
#[test]
fn given_a_gyro_far_worse_than_sitls_when_gps_is_lost_then_the_loop_still_holds_within_a_few_degrees(
) {
    for seed in [1, 2] {
        let mut o = rover_course(seed);
        o.gyro = GyroError::Walk {
            rad_s_sqrt_s: GyroBias::SITL_WALK_RAD_S_SQRT_S,
        };
        let r = with_magbridge(&o, &format!("seed {seed}, a walking gyro bias"));
        let sets: Vec<u8> = r.source_sets.iter().map(|s| s.1).collect();
        assert_eq!(sets, [2, 1], "{:?}", r.source_sets);
        assert!(r.armed_at_s.is_some(), "{:?}", r.arming);
        let out = &r.autopilot_yaw.outage;
        assert!(rms(out) < 4.0 && max(out) < 8.0, "{out:?}");
    }
}

/// The copter survey (lawnmower legs and turns, tilting into them) with
/// ArduCopter's EKF3: flying, it learns more of its compass than the rover.
fn copter_survey(seed: u64) -> SimOptions {
    SimOptions {
        scenario: Scenario::CopterSurvey,
        seconds: Some(SECONDS),
        seed,
        outages: vec![OUTAGE],
        ..SimOptions::default().ardupilot_like()
    }
}

#[test]
fn given_the_copter_survey_when_gps_is_lost_then_the_autopilot_flies_a_better_yaw_with_magbridge_than_alone(
) {
    for seed in [1, 2] {
        let o = copter_survey(seed);
        let label = format!("seed {seed}, copter");
        let base = without_magbridge(&o, &label);
        let r = with_magbridge(&o, &label);
        let sets: Vec<u8> = r.source_sets.iter().map(|s| s.1).collect();
        assert_eq!(sets, [2, 1], "{:?}", r.source_sets);
        assert!(r.armed_at_s.is_some(), "{:?}", r.arming);
        let (with, without) = (
            rms(&r.autopilot_yaw.outage),
            rms(&base.autopilot_yaw.outage),
        );
        assert!(with < without, "{with} vs {without} alone");
    }
}
