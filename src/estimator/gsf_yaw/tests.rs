use super::*;

const DT: f64 = 0.04;
const GRAVITY_M_S2: f64 = 9.80665;
const REST: [f64; 3] = [0.0, 0.0, -GRAVITY_M_S2];

fn is_positive_definite(p: &Covariance) -> bool {
    p.cholesky().is_some() && (p - p.transpose()).abs().max() < 1e-12
}

#[test]
fn given_level_body_when_rotated_then_force_stays_in_the_body_axes() {
    let s = ImuSample {
        gyro_rad_s: [0.0, 0.0, 0.1],
        specific_force_m_s2: [1.0, 2.0, -GRAVITY_M_S2],
        roll_rad: 0.0,
        pitch_rad: 0.0,
    };
    let m = Motion::from_sample(&s, 1.4).unwrap();
    assert!((m.force_fwd_m_s2 - 1.0).abs() < 1e-12);
    assert!((m.force_right_m_s2 - 2.0).abs() < 1e-12);
    assert!((m.yaw_rate_rad_s - 0.1).abs() < 1e-12);
}

#[test]
fn given_a_coordinated_turn_when_rotated_then_force_is_centripetal_and_rate_is_the_turn() {
    // Banked 30° at 20 m/s: the accelerometer reads only along body z; levelled, that is
    // g·tan φ to the right, and ψ̇ = g·tan φ / v.
    let roll = 30_f64.to_radians();
    let turn = GRAVITY_M_S2 * roll.tan() / 20.0;
    let s = ImuSample {
        gyro_rad_s: [0.0, turn * roll.sin(), turn * roll.cos()],
        specific_force_m_s2: [0.0, 0.0, -GRAVITY_M_S2 / roll.cos()],
        roll_rad: roll,
        pitch_rad: 0.0,
    };
    let m = Motion::from_sample(&s, 1.4).unwrap();
    assert!(m.force_fwd_m_s2.abs() < 1e-12);
    assert!((m.force_right_m_s2 - GRAVITY_M_S2 * roll.tan()).abs() < 1e-9);
    assert!((m.yaw_rate_rad_s - turn).abs() < 1e-12);
}

#[test]
fn given_a_nose_up_body_when_rotated_then_gravity_does_not_leak_forward() {
    let pitch = 10_f64.to_radians();
    let s = ImuSample {
        gyro_rad_s: [0.0; 3],
        specific_force_m_s2: [GRAVITY_M_S2 * pitch.sin(), 0.0, -GRAVITY_M_S2 * pitch.cos()],
        roll_rad: 0.0,
        pitch_rad: pitch,
    };
    let m = Motion::from_sample(&s, 1.4).unwrap();
    assert!(m.force_fwd_m_s2.abs() < 1e-12, "{}", m.force_fwd_m_s2);
    assert!(Motion::from_sample(
        &ImuSample {
            pitch_rad: 1.5,
            ..s
        },
        1.4
    )
    .is_none());
}

#[test]
fn given_no_velocity_yet_when_predicting_then_nothing_is_reported() {
    let mut gsf = GsfYaw::default();
    for _ in 0..100 {
        gsf.predict(DT, [0.0; 3], REST, 0.0, 0.0);
    }
    assert!(gsf.estimate().is_none());
    assert!(!gsf.converged());
}

#[test]
fn given_a_first_velocity_when_started_then_hypotheses_cover_the_circle_with_equal_weight() {
    let mut gsf = GsfYaw::default();
    gsf.fuse_velocity([3.0, 0.0], 0.2);
    let h = gsf.hypotheses().unwrap();
    for (i, (yaw, var, weight)) in h.iter().enumerate() {
        assert!((weight - 0.2).abs() < 1e-12);
        assert!((var - initial_yaw_variance()).abs() < 1e-12);
        let next = h[(i + 1) % MODEL_COUNT].0;
        assert!((diff(next, *yaw) - 72_f64.to_radians()).abs() < 1e-9);
    }
    let e = gsf.estimate().unwrap();
    assert!(
        e.sigma_rad() > 90_f64.to_radians(),
        "{}",
        e.sigma_rad().to_degrees()
    );
    assert!(gsf.yaw().is_none());
}

#[test]
fn given_accelerating_north_when_fusing_then_the_north_hypothesis_wins() {
    // Body x forward along north, accelerating at 2 m/s² from 1 m/s.
    let mut gsf = GsfYaw::default();
    let mut v = 1.0;
    gsf.fuse_velocity([v, 0.0], 0.1);
    for step in 1..=250 {
        gsf.predict(DT, [0.0; 3], [2.0, 0.0, -GRAVITY_M_S2], 0.0, 0.0);
        v += 2.0 * DT;
        if step % 5 == 0 {
            gsf.fuse_velocity([v, 0.0], 0.1);
        }
    }
    let e = gsf.yaw().expect("converged");
    assert!(
        diff(e.yaw_rad, 0.0).abs() < 3_f64.to_radians(),
        "{}",
        e.yaw_rad.to_degrees()
    );
    // A lateral force bias of σ 0.15 m/s² against 2 m/s² forward: yaw σ ≈ 4.3° at best.
    assert!(
        e.sigma_rad() < 6_f64.to_radians(),
        "{}",
        e.sigma_rad().to_degrees()
    );
    for m in gsf.models.as_ref().unwrap() {
        assert!(is_positive_definite(&m.p));
    }
}

#[test]
fn given_tiny_likelihoods_when_reweighting_then_weights_stay_normalised_and_floored() {
    let mut models = initial_models(Vector2::new(1.0, 0.0), 0.01, &GsfConfig::default());
    reweight(&mut models, &[-1e6, -1e6 - 50.0, -2e6, -1e6, -3e6], 1e-5);
    let total: f64 = models.iter().map(|m| m.weight).sum();
    assert!((total - 1.0).abs() < 1e-12);
    assert!(models.iter().all(|m| m.weight >= 1e-5 * 0.99));
    assert!((models[0].weight - models[3].weight).abs() < 1e-12);
    assert!(models[0].weight > 0.49);
}

#[test]
fn given_a_corrupt_velocity_when_fusing_then_it_is_rejected_and_counted() {
    let mut gsf = GsfYaw::default();
    gsf.fuse_velocity([5.0, 0.0], 0.2);
    gsf.predict(DT, [0.0; 3], REST, 0.0, 0.0);
    gsf.fuse_velocity([80.0, -60.0], 0.2);
    gsf.fuse_velocity([f64::NAN, 0.0], 0.2);
    gsf.fuse_velocity([1e9, 0.0], 0.2);
    let c = gsf.counters();
    assert_eq!(c.velocity_rejected, 1);
    assert_eq!(c.velocity_invalid, 2);
    assert!(gsf.is_active());
}

#[test]
fn given_repeated_rejections_when_the_limit_is_reached_then_the_bank_restarts() {
    let mut gsf = GsfYaw::default();
    gsf.fuse_velocity([5.0, 0.0], 0.2);
    for _ in 0..gsf.config().max_consecutive_rejections {
        gsf.fuse_velocity([60.0, 0.0], 0.2);
    }
    assert!(!gsf.is_active());
    assert_eq!(gsf.counters().resets, 1);
    gsf.fuse_velocity([60.0, 0.0], 0.2);
    assert!(gsf.is_active());
}

#[test]
fn given_bad_steps_when_predicting_then_they_are_skipped_gapped_or_reset() {
    let mut gsf = GsfYaw::default();
    gsf.fuse_velocity([5.0, 0.0], 0.2);
    let var_before = gsf.hypotheses().unwrap()[0].1;
    gsf.predict(0.0, [0.0; 3], REST, 0.0, 0.0);
    gsf.predict(-1.0, [0.0; 3], REST, 0.0, 0.0);
    gsf.predict(f64::NAN, [0.0; 3], REST, 0.0, 0.0);
    assert_eq!(gsf.counters().imu_bad_dt, 3);
    assert_eq!(gsf.hypotheses().unwrap()[0].1, var_before);

    gsf.predict(DT, [f64::NAN, 0.0, 0.0], REST, 0.0, 0.0);
    assert_eq!(gsf.counters().imu_invalid, 1);
    assert!(gsf.hypotheses().unwrap()[0].1 > var_before);

    gsf.predict(f64::INFINITY, [0.0; 3], REST, 0.0, 0.0);
    assert_eq!(gsf.counters().imu_bad_dt, 4);
    gsf.predict(1e9, [0.0; 3], REST, 0.0, 0.0);
    assert!(!gsf.is_active());
    assert_eq!(gsf.counters().resets, 1);
}

#[test]
fn given_a_long_gps_outage_when_yaw_variance_outgrows_the_start_then_the_bank_restarts() {
    let mut gsf = GsfYaw::default();
    gsf.fuse_velocity([5.0, 0.0], 0.2);
    let mut steps = 0;
    while gsf.is_active() && steps < 1_000_000 {
        gsf.predict(DT, [0.0, 0.0, 0.5], REST, 0.0, 0.0);
        steps += 1;
    }
    assert!(!gsf.is_active(), "never restarted");
    assert_eq!(gsf.counters().resets, 1);
}

#[test]
fn given_a_standstill_when_fusing_slow_velocities_then_weights_and_yaw_do_not_move() {
    let mut gsf = GsfYaw::default();
    gsf.fuse_velocity([0.1, 0.05], 0.2);
    let before = gsf.hypotheses().unwrap();
    for step in 0..500 {
        gsf.predict(DT, [0.0; 3], [0.3, -0.2, -GRAVITY_M_S2], 0.0, 0.0);
        if step % 5 == 0 {
            gsf.fuse_velocity([0.2 * ((step as f64) * 0.7).sin(), 0.1], 0.2);
        }
    }
    let after = gsf.hypotheses().unwrap();
    for (b, a) in before.iter().zip(&after) {
        assert_eq!(b.2, a.2);
        assert!(diff(a.0, b.0).abs() < 1e-9);
    }
    assert_eq!(gsf.counters().velocity_low_speed, 100);
}
