//! Set 2 (ExternalNav): the gyro alone, the external yaw and its gate, the
//! VPE's numbers, VisOdom health and arming.

use super::*;

// ---------- set 2: gyro, external yaw, gate ----------

#[test]
fn given_set_2_and_nothing_sent_when_120_s_pass_then_the_gyro_alone_drifts_about_12_deg_rms() {
    let mut rms = Vec::new();
    let mut max = Vec::new();
    for seed in 1..=8 {
        let mut sim = Sim::new(Ekf3Params::rover(), HARD, seed);
        sim.drive(600.0);
        sim.gps = false;
        assert_eq!(sim.ekf.on_set_source_set(2.0), CommandResult::Accepted);
        let s = sim.yaw_stats(120.0);
        rms.push(s.rms());
        max.push(s.max);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "gyro only 120 s: RMS {rms:.1?} mean {:.1} (SITL 12.5); max {max:.1?} mean {:.1} (SITL 24.3)",
        mean(&rms),
        mean(&max)
    );
    assert!((8.0..=18.0).contains(&mean(&rms)), "RMS {:.1}", mean(&rms));
    assert!((15.0..=35.0).contains(&mean(&max)), "max {:.1}", mean(&max));
}

#[test]
fn given_set_1_when_vpe_arrive_then_they_are_ignored_and_the_yaw_stays_on_the_compass() {
    let mut sim = Sim::new(Ekf3Params::rover(), HARD, 5);
    sim.drive(60.0);
    let before = sim.ekf.attitude().yaw_rad;
    assert_eq!(
        sim.vpe(wrap_pi(before + deg(40.0)), None),
        VpeOutcome::Ignored
    );
    sim.step();
    let after = sim.ekf.attitude().yaw_rad;
    assert!(diff(after, before).abs() < deg(3.0));
    assert_eq!(sim.ekf.status().vpe_counts.ignored, 1);
}

#[test]
fn given_set_1_when_switching_to_set_2_then_the_yaw_resets_hard_to_the_next_vpe() {
    let mut sim = Sim::new(Ekf3Params::rover(), HARD, 6);
    sim.drive(60.0);
    assert_eq!(sim.ekf.on_set_source_set(2.0), CommandResult::Accepted);
    assert!(sim.ekf.status().yaw_reset_pending);
    let target = wrap_pi(sim.true_yaw() + deg(25.0));
    assert_eq!(sim.vpe(target, None), VpeOutcome::Aligned);
    sim.step();
    let st = sim.ekf.status();
    assert_eq!(st.yaw_resets, 1);
    assert!(!st.yaw_reset_pending);
    // The next step moved the truth by up to 87°/s × 20 ms; the estimate with it.
    let err = diff(sim.ekf.attitude().yaw_rad, sim.true_yaw());
    assert!(
        (err - deg(25.0)).abs() < deg(0.5),
        "error {:.2}°",
        err.to_degrees()
    );
}

/// The 20° step on a still vehicle in flight with `VISO_YAW_M_NSE = nse`:
/// (time to 63 %, time to come within 2°, overshoot), s and °.
fn step_response(nse: f64, seed: u64) -> (f64, f64, f64) {
    let mut params = Ekf3Params::rover();
    params.viso_yaw_m_nse = nse;
    let mut sim = Sim::new(params, STILL, seed);
    sim.drive(120.0);
    sim.gps = false;
    sim.ekf.on_set_source_set(2.0);
    arm_and_fly(&mut sim);
    sim.run(60.0, truth_vpe, |_, _, _| {});
    let step = deg(20.0);
    let t0 = sim.t;
    let start = diff(sim.ekf.attitude().yaw_rad, sim.true_yaw());
    let (mut t63, mut t_within, mut peak) = (None, 0.0, 0.0_f64);
    sim.run(
        90.0,
        |y, _| Some(wrap_pi(y + step)),
        |t, e, _| {
            if t63.is_none() && e - start >= 0.632 * step {
                t63 = Some(t - t0);
            }
            if t_within == 0.0 && (e - step).abs() <= deg(2.0) {
                t_within = t - t0;
            }
            peak = peak.max(e - step);
        },
    );
    (t63.unwrap_or(f64::INFINITY), t_within, peak.to_degrees())
}

#[test]
fn given_viso_yaw_m_nse_0_2_when_the_heading_steps_20_deg_then_it_moves_63_percent_in_about_10_s() {
    let mut rows = Vec::new();
    for seed in 1..=3 {
        rows.push(step_response(0.2, seed));
    }
    eprintln!("step 20°, 0.2: (t63, t within 2°, overshoot) {rows:.2?} (SITL 9.8 s, 16 s, 2.8°)");
    for &(t63, t2, over) in &rows {
        assert!((7.5..=12.5).contains(&t63), "t63 {t63:.1}");
        assert!((11.0..=22.0).contains(&t2), "within 2° after {t2:.1}");
        assert!((1.0..=4.5).contains(&over), "overshoot {over:.2}");
    }
}

/// Seconds until the 20° step is first fused with `VISO_YAW_M_NSE = 0.05`
/// while driving the hard course, and the error 60 s after the step.
fn rejection_time(seed: u64) -> (f64, f64) {
    let mut params = Ekf3Params::rover();
    params.viso_yaw_m_nse = 0.05;
    let mut sim = Sim::new(params, HARD, seed);
    sim.drive(300.0);
    sim.gps = false;
    sim.ekf.on_set_source_set(2.0);
    arm_and_fly(&mut sim);
    sim.run(60.0, truth_vpe, |_, _, _| {});
    let t0 = sim.t;
    let mut first_accept = None;
    for _ in 0..(120.0 / DT) as u64 {
        if sim.k % 5 == 0 {
            let y = wrap_pi(sim.true_yaw() + deg(20.0));
            if sim.vpe(y, None) == VpeOutcome::Fused && first_accept.is_none() {
                first_accept = Some(sim.t - t0);
            }
        }
        sim.step();
    }
    let err = diff(sim.ekf.attitude().yaw_rad, sim.true_yaw()).to_degrees();
    (first_accept.unwrap_or(f64::INFINITY), err)
}

#[test]
fn given_viso_yaw_m_nse_0_05_when_the_heading_steps_20_deg_then_the_gate_rejects_it_for_tens_of_seconds(
) {
    let rows: Vec<(f64, f64)> = (1..=8).map(rejection_time).collect();
    eprintln!("step 20°, 0.05: (first fused after s, error after 120 s) {rows:.1?} (SITL 24 s)");
    // While rejected the yaw is the gyro's: the gap closes (and the step is
    // taken once it is inside 3σ) only where the drift runs towards it.
    let accepted: Vec<f64> = rows.iter().map(|r| r.0).filter(|t| t.is_finite()).collect();
    assert!(rows.iter().all(|r| r.0 > 10.0), "{rows:?}");
    assert!(accepted.len() >= 3, "{rows:?}");
    let first = accepted.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        (18.0..=35.0).contains(&first),
        "shortest rejection {first:.1} s"
    );
    for &(t, err) in &rows {
        if t < 100.0 {
            assert!((err - 20.0).abs() < 3.0, "error at the end {err:.2}");
        }
    }
}

fn steady_tracking(nse: f64, seed: u64) -> f64 {
    let mut params = Ekf3Params::rover();
    params.viso_yaw_m_nse = nse;
    let mut sim = Sim::new(params, HARD, seed);
    sim.drive(300.0);
    sim.gps = false;
    sim.ekf.on_set_source_set(2.0);
    arm_and_fly(&mut sim);
    let mut rng = SplitMix64::new(seed);
    sim.run(30.0, truth_vpe, |_, _, _| {});
    let mut s = Stats::default();
    sim.run(
        120.0,
        |y, _| Some(wrap_pi(y + deg(0.5) * rng.normal())),
        |_, e, _| s.add(e),
    );
    s.mean_abs()
}

#[test]
fn given_a_steady_heading_when_tracking_then_the_mean_error_grows_with_viso_yaw_m_nse() {
    let a: Vec<f64> = (1..=4).map(|s| steady_tracking(0.2, s)).collect();
    let b: Vec<f64> = (1..=4).map(|s| steady_tracking(0.05, s)).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "steady tracking mean |error|: 0.2 {a:.2?} mean {:.2} (SITL 0.97); 0.05 {b:.2?} mean {:.2} (SITL 0.39)",
        mean(&a),
        mean(&b)
    );
    assert!((0.5..=1.5).contains(&mean(&a)), "0.2: {:.2}", mean(&a));
    assert!((0.2..=0.7).contains(&mean(&b)), "0.05: {:.2}", mean(&b));
    assert!(mean(&a) > 1.5 * mean(&b));
}

#[test]
fn given_a_constant_turn_when_viso_delay_ms_grows_then_the_fused_yaw_leads_by_rate_times_delay() {
    let turn = Course {
        speed_m_s: 0.0,
        amp_rad_s: 0.0,
        period_s: 10.0,
        drift_rad_s: deg(30.0),
    };
    let lead = |delay_ms: u16| {
        let mut params = Ekf3Params::rover();
        params.viso_delay_ms = delay_ms;
        let mut sim = Sim::new(params, turn, 4);
        sim.gyro = GyroBias::new(0.0, 0.0, 1);
        sim.compass = Compass {
            c0: 0.0,
            a1: 0.0,
            a2: 0.0,
            noise: 0.0,
        };
        sim.drive(30.0);
        sim.ekf.on_set_source_set(2.0);
        sim.run(60.0, truth_vpe, |_, _, _| {});
        let mut s = Stats::default();
        sim.run(30.0, truth_vpe, |_, e, _| s.add(e));
        s.sum / s.n as f64
    };
    let (l0, l10, l50) = (lead(0), lead(10), lead(50));
    eprintln!("lead at 30°/s: delay 0 {l0:.3}°, 10 ms {l10:.3}°, 50 ms {l50:.3}°");
    // 30°/s × 10 ms = 0.3°; × 50 ms = 1.5°.
    assert!(((l10 - l0) - 0.3).abs() < 0.1, "{:.3}", l10 - l0);
    assert!(((l50 - l0) - 1.5).abs() < 0.2, "{:.3}", l50 - l0);
}

#[test]
fn given_set_2_when_switching_back_to_set_1_then_the_yaw_snaps_to_the_compass_solution() {
    let mut sim = Sim::new(Ekf3Params::rover(), HARD, 7);
    sim.drive(600.0);
    sim.gps = false;
    sim.ekf.on_set_source_set(2.0);
    sim.run(60.0, |y, _| Some(wrap_pi(y - deg(1.0))), |_, _, _| {});
    sim.gps = true;
    let before = diff(sim.ekf.attitude().yaw_rad, sim.true_yaw());
    let resets = sim.ekf.status().yaw_resets;
    assert_eq!(sim.ekf.on_set_source_set(1.0), CommandResult::Accepted);
    sim.run(1.0, |_, _| None, |_, _, _| {});
    let st = sim.ekf.status();
    assert_eq!(st.yaw_resets, resets + 1);
    assert_eq!(st.source_set, 1);
    // Within 0.2 s the compass (10 Hz) has given a sample and the yaw is
    // on the compass solution: the truth plus the unlearned residual.
    let after = diff(sim.ekf.attitude().yaw_rad, sim.true_yaw());
    let y = sim.true_yaw();
    let residual = diff(wrap_pi(y + COMPASS_10.error(y)), y);
    eprintln!(
        "switch back: error {:.2}° before, {:.2}° after; raw compass error here {:.2}°",
        before.to_degrees(),
        after.to_degrees(),
        residual.to_degrees()
    );
    assert!(after.abs() < deg(6.0));
}

#[test]
fn given_the_switch_back_when_the_first_compass_sample_arrives_then_the_reset_is_within_0_2_s() {
    let mut sim = Sim::new(Ekf3Params::rover(), HARD, 8);
    sim.drive(120.0);
    sim.ekf.on_set_source_set(2.0);
    sim.run(10.0, |y, _| Some(wrap_pi(y + deg(8.0))), |_, _, _| {});
    let resets = sim.ekf.status().yaw_resets;
    sim.ekf.on_set_source_set(1.0);
    let mut t_reset = None;
    for i in 1..=20 {
        sim.step();
        if t_reset.is_none() && sim.ekf.status().yaw_resets > resets {
            t_reset = Some(i as f64 * DT);
        }
    }
    let t = t_reset.unwrap_or(f64::INFINITY);
    assert!(t <= 0.2, "reset after {t:.2} s");
}

// ---------- the VPE's numbers ----------

fn cov_with(c15: f64, c18: f64, c20: f64) -> [f64; 21] {
    let mut c = [0.0; 21];
    c[0] = 0.01;
    c[15] = c15;
    c[18] = c18;
    c[20] = c20;
    c
}

#[test]
fn given_covariances_when_the_yaw_error_is_derived_then_ardupilots_formula_clamps_and_floors_hold()
{
    let ekf = Ekf3Yaw::new(Ekf3Params::rover(), 1);
    // cbrt(0.3² + 0.3² + 0.3²) = 0.6240.
    let e = ekf.vpe_yaw_error_rad(Some(&cov_with(0.3, 0.3, 0.3)));
    assert!((e - (0.27_f64).cbrt()).abs() < 1e-12);
    // Small values are raised to VISO_YAW_M_NSE, big ones capped at 1.5.
    assert_eq!(ekf.vpe_yaw_error_rad(Some(&cov_with(1e-4, 0.0, 1e-4))), 0.2);
    assert_eq!(ekf.vpe_yaw_error_rad(Some(&cov_with(9.0, 9.0, 9.0))), 1.5);
    // No covariance or a NaN in covariance[0]: the parameter.
    assert_eq!(ekf.vpe_yaw_error_rad(None), 0.2);
    let mut nan0 = cov_with(0.3, 0.3, 0.3);
    nan0[0] = f64::NAN;
    assert_eq!(ekf.vpe_yaw_error_rad(Some(&nan0)), 0.2);
    // A NaN only in the yaw terms: ArduPilot's constrain gives the middle.
    let e = ekf.vpe_yaw_error_rad(Some(&cov_with(f64::NAN, 0.0, 0.0)));
    assert!((e - 0.85).abs() < 1e-12);
    // Below 5° EKF3 floors it.
    let mut p = Ekf3Params::rover();
    p.viso_yaw_m_nse = 0.05;
    let ekf = Ekf3Yaw::new(p, 1);
    assert!((ekf.vpe_yaw_error_rad(None) - deg(5.0)).abs() < 1e-12);
}

#[test]
fn given_set_2_when_a_vpe_has_a_nan_position_then_it_is_dropped_whole_but_counts_for_health() {
    let mut sim = Sim::new(Ekf3Params::rover(), STILL, 9);
    sim.drive(10.0);
    sim.ekf.on_set_source_set(2.0);
    let v = Vpe {
        t_s: sim.t,
        x_m: f64::NAN,
        y_m: 0.0,
        z_m: 0.0,
        roll_rad: 0.0,
        pitch_rad: 0.0,
        yaw_rad: 1.0,
        covariance: None,
    };
    assert_eq!(sim.ekf.on_vpe(&v), VpeOutcome::DroppedNan);
    let st = sim.ekf.status();
    assert!(st.yaw_reset_pending && st.yaw_resets == 0);
    assert!(st.visodom_healthy);
    // 20 ms apart at most once; a NaN yaw keeps the position only.
    assert_eq!(sim.vpe(1.0, None), VpeOutcome::Aligned);
    assert_eq!(sim.vpe(1.0, None), VpeOutcome::TooSoon);
    sim.step();
    sim.step();
    assert_eq!(sim.vpe(f64::NAN, None), VpeOutcome::NoYaw);
}

// ---------- VisOdom health and arming ----------

#[test]
fn given_viso_type_1_when_no_vpe_for_300_ms_then_arming_is_refused_with_ardupilots_text() {
    let mut sim = Sim::new(Ekf3Params::rover(), STILL, 10);
    sim.drive(5.0);
    let refused = sim.ekf.on_arm_request();
    assert_eq!(refused, Err(ArmRefusal::VisOdomNotHealthy));
    assert_eq!(
        ArmRefusal::VisOdomNotHealthy.text(),
        "PreArm: VisOdom: not healthy"
    );
    assert!(!sim.ekf.status().armable);
    sim.vpe(0.0, None);
    sim.drive(0.28);
    assert!(sim.ekf.status().visodom_healthy);
    sim.drive(0.04);
    assert!(!sim.ekf.status().visodom_healthy);
    sim.vpe(0.0, None);
    assert_eq!(sim.ekf.on_arm_request(), Ok(()));
    assert!(sim.ekf.status().armed && !sim.ekf.status().in_flight);
    sim.drive(5.1);
    assert!(sim.ekf.status().in_flight);
}

fn odometry(t_s: f64, frame_id: u8, quality: i8, yaw: f64) -> Odometry {
    let (s, c) = (yaw / 2.0).sin_cos();
    Odometry {
        t_s,
        frame_id,
        child_frame_id: ODOMETRY_CHILD_FRAME_ID,
        quality,
        x_m: 0.0,
        y_m: 0.0,
        z_m: 0.0,
        q: [c, 0.0, 0.0, s],
        pose_covariance: [f64::NAN; 21],
    }
}

#[test]
fn given_odometry_with_quality_minus_1_when_armed_on_set_2_then_it_keeps_visodom_healthy_and_is_never_fused(
) {
    let mut sim = Sim::new(Ekf3Params::rover(), STILL, 12);
    sim.drive(5.0);
    assert_eq!(
        sim.ekf
            .on_odometry(&odometry(sim.t, ODOMETRY_FRAME_ID, -1, 1.0)),
        VpeOutcome::BelowQualityMin
    );
    assert_eq!(sim.ekf.on_arm_request(), Ok(()));
    sim.ekf.on_set_source_set(2.0);
    let before = sim.ekf.status().yaw_resets;
    let yaw_before = sim.ekf.attitude().yaw_rad;
    for _ in 0..100 {
        sim.ekf
            .on_odometry(&odometry(sim.t, ODOMETRY_FRAME_ID, -1, 1.0));
        sim.step();
    }
    let st = sim.ekf.status();
    assert!(st.visodom_healthy);
    assert_eq!(st.vpe_counts.below_quality_min, 101);
    assert_eq!((st.vpe_counts.fused, st.vpe_counts.aligned), (0, 0));
    assert_eq!(st.yaw_resets, before);
    assert!(st.yaw_reset_pending);
    // 2 s on the gyro alone, 1 rad asked for: the yaw has not moved towards it.
    assert!(diff(sim.ekf.attitude().yaw_rad, yaw_before).abs() < deg(0.5));
}

#[test]
fn given_odometry_in_another_frame_when_handled_then_it_is_dropped_without_counting_for_health() {
    let mut sim = Sim::new(Ekf3Params::rover(), STILL, 13);
    sim.drive(5.0);
    assert_eq!(
        sim.ekf.on_odometry(&odometry(sim.t, 1, 0, 0.0)),
        VpeOutcome::WrongFrame
    );
    assert!(!sim.ekf.status().visodom_healthy);
    assert_eq!(sim.ekf.on_arm_request(), Err(ArmRefusal::VisOdomNotHealthy));
}

#[test]
fn given_odometry_of_quality_0_on_set_2_when_it_arrives_then_its_quaternion_yaw_aligns_like_a_vpe()
{
    let mut sim = Sim::new(Ekf3Params::rover(), STILL, 14);
    sim.drive(5.0);
    sim.ekf.on_set_source_set(2.0);
    let target = wrap_pi(sim.true_yaw() + deg(30.0));
    assert_eq!(
        sim.ekf
            .on_odometry(&odometry(sim.t, ODOMETRY_FRAME_ID, 0, target)),
        VpeOutcome::Aligned
    );
    sim.step();
    assert!(diff(sim.ekf.attitude().yaw_rad, target).abs() < deg(0.5));
}

#[test]
fn given_viso_type_0_or_arming_check_off_when_arming_without_vpe_then_it_is_accepted() {
    let mut p = Ekf3Params::rover();
    p.viso_type = 0;
    let mut a = Ekf3Yaw::new(p, 1);
    assert_eq!(a.on_arm_request(), Ok(()));
    let mut p = Ekf3Params::rover();
    p.arming_check = false;
    let mut b = Ekf3Yaw::new(p, 1);
    assert_eq!(b.on_arm_request(), Ok(()));
}

#[test]
fn given_a_source_set_command_when_param1_is_out_of_range_then_it_fails_and_nothing_changes() {
    let mut ekf = Ekf3Yaw::new(Ekf3Params::rover(), 1);
    for bad in [0.0, 4.0, -1.0, f32::NAN, f32::INFINITY] {
        assert_eq!(ekf.on_set_source_set(bad), CommandResult::Failed);
    }
    assert_eq!(ekf.status().source_set, 1);
    assert_eq!(ekf.on_set_source_set(3.0), CommandResult::Accepted);
    assert_eq!(ekf.status().yaw_source, YawSource::None);
    assert!(!ekf.status().yaw_reset_pending);
}
