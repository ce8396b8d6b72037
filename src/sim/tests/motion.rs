//! The truth's motion: the gyro and the accelerometer integrate back to it,
//! each vehicle moves like its kind, and SIMSTATE reports it.

use super::*;

#[test]
fn gyro_integrates_to_the_attitude() {
    // From the internal truth at 200 Hz, over the whole default run. Within a
    // tick the Euler angles move linearly, so the angular velocity over the
    // step is the body rate at its middle (the midpoint rule: second order).
    for sc in Scenario::ALL {
        let truth = truth_run(sc, sc.default_seconds(), 3);
        let mut q = rot(truth[0].euler_rad);
        let mut worst = 0.0f64;
        for w in truth.windows(2) {
            let (e, r) = (w[0].euler_rad, w[0].euler_rate_rad_s);
            let mid = [
                e[0] + 0.5 * DT * r[0],
                e[1] + 0.5 * DT * r[1],
                e[2] + 0.5 * DT * r[2],
            ];
            let omega = kinematics::body_rates(mid, r);
            q *= UnitQuaternion::from_scaled_axis(omega * DT);
            worst = worst.max(q.angle_to(&rot(w[1].euler_rad)));
        }
        assert!(
            worst.to_degrees() < 0.01,
            "{sc}: {:.5}°",
            worst.to_degrees()
        );
    }
}

#[test]
fn raw_imu_gyro_integrates_to_simstate() {
    // From the log itself: RAW_IMU gyro (mrad/s, minus the bias the summary
    // reports) integrated over 10 s windows against SIMSTATE.
    for sc in [
        Scenario::CarLoop,
        Scenario::CopterSurvey,
        Scenario::PlaneOrbit,
    ] {
        let (bytes, s) = run_to_vec(&opts(sc, Some(300.0), 4));
        let recs = parse(&bytes);
        let mut imu = Vec::new();
        let mut sim = Vec::new();
        for r in &recs {
            match &r.msg {
                MavMessage::RAW_IMU(m) => imu.push(m.clone()),
                MavMessage::SIMSTATE(m) => sim.push(m.clone()),
                _ => {}
            }
        }
        // SIMSTATE j goes out at tick 1 + pa·j, RAW_IMU i at tick 2 + pr·i:
        // pair them where pa·j = pr·i (RAW_IMU 5 ms later).
        let pa = 200 / (s.messages["SIMSTATE"] / 600) as usize;
        let pr = 200 / (s.messages["RAW_IMU"] / 600) as usize;
        let lcm = (1..=pr).map(|k| k * pa).find(|m| m % pr == 0).unwrap();
        let bias = Vector3::from(s.gyro_bias_mrad_s);
        let gyro = |i: usize| {
            let m = &imu[i];
            (Vector3::new(f64::from(m.xgyro), f64::from(m.ygyro), f64::from(m.zgyro)) - bias) * 1e-3
        };
        let att = |j: usize| {
            let m = &sim[j];
            rot([f64::from(m.roll), f64::from(m.pitch), f64::from(m.yaw)])
        };
        let window = 10 * s.messages["SIMSTATE"] as usize / 600;
        assert_eq!(window * pa % lcm, 0);
        let mut worst = 0.0f64;
        let mut j0 = 0;
        while j0 + window < sim.len() {
            let (i0, i1) = (j0 * pa / pr, (j0 + window) * pa / pr);
            let mut q = att(j0);
            for i in i0..i1 {
                let dt = (imu[i + 1].time_usec - imu[i].time_usec) as f64 * 1e-6;
                q *= UnitQuaternion::from_scaled_axis((gyro(i) + gyro(i + 1)) * (0.5 * dt));
            }
            worst = worst.max(q.angle_to(&att(j0 + window)));
            j0 += window;
        }
        assert!(worst.to_degrees() < 1.0, "{sc}: {:.3}°", worst.to_degrees());
    }
}

#[test]
fn accelerometer_at_rest_reads_minus_one_g() {
    // The car stands for 5 s, the copter for 7 s (3 of them disarmed).
    for (sc, rest_s, tol_xy) in [
        (Scenario::CarLoop, 4.5, 12.0),
        (Scenario::CopterSurvey, 6.5, 35.0),
    ] {
        let truth = truth_run(sc, rest_s, 1);
        for t in &truth {
            assert!(t.vel_ned_m_s.norm() < 1e-12 && t.acc_ned_m_s2.norm() < 1e-12);
            assert!(
                t.body_rates().norm() < 1e-12,
                "{sc}: turning at rest at {} s",
                t.t_s
            );
            let f = t.specific_force_body() * (1000.0 / kinematics::G);
            assert!((f.norm() - 1000.0).abs() < 1e-9, "{sc}: |f| {}", f.norm());
        }
        let (bytes, s) = run_to_vec(&opts(sc, Some(rest_s), 1));
        let mut sum = Vector3::zeros();
        let mut n = 0.0;
        for r in parse(&bytes) {
            if let MavMessage::RAW_IMU(m) = r.msg {
                sum += Vector3::new(f64::from(m.xacc), f64::from(m.yacc), f64::from(m.zacc));
                n += 1.0;
            }
        }
        let mean = sum / n;
        let bias = Vector3::from(s.accel_bias_mg);
        assert!(
            mean.x.abs() < tol_xy && mean.y.abs() < tol_xy,
            "{sc}: {mean:?}"
        );
        assert!((mean.z + 1000.0).abs() < 15.0, "{sc}: {mean:?}");
        if sc == Scenario::CarLoop {
            // Level and still: what is left is the bias plus averaged noise.
            assert!(
                (mean - Vector3::new(0.0, 0.0, -1000.0) - bias).norm() < 6.0,
                "{mean:?} {bias:?}"
            );
        }
    }
}

#[test]
fn vehicles_move_like_their_kind() {
    // Car: level within 3°, 8–12 m/s once rolling.
    let car = truth_run(Scenario::CarLoop, 600.0, 1);
    let max_tilt = car
        .iter()
        .map(|t| t.euler_rad[0].abs().max(t.euler_rad[1].abs()))
        .fold(0.0, f64::max);
    assert!(max_tilt < deg(3.0), "car tilt {}", max_tilt.to_degrees());
    let rolling: Vec<f64> = car
        .iter()
        .filter(|t| t.t_s > 20.0)
        .map(|t| t.ground_speed())
        .collect();
    assert!(rolling.iter().all(|v| (8.0..=12.0).contains(v)));

    // Rover: eights, both ways round.
    let rover = truth_run(Scenario::Figure8, 600.0, 1);
    let r = |t: &vehicles::Truth| t.body_rates().z;
    assert!(rover.iter().any(|t| r(t) > 0.2) && rover.iter().any(|t| r(t) < -0.2));

    // Copter: survey legs at 8 m/s with 10–25° of tilt, hover turns, current 5–40 A.
    let copter = truth_run(Scenario::CopterSurvey, 600.0, 1);
    let tilt = |t: &vehicles::Truth| {
        (t.euler_rad[0].cos() * t.euler_rad[1].cos())
            .acos()
            .to_degrees()
    };
    let at_cruise = |t: &&vehicles::Truth| {
        (t.ground_speed() - 8.0).abs() < 0.01 && t.acc_ned_m_s2.norm() < 0.01
    };
    let cruise: Vec<f64> = copter.iter().filter(at_cruise).map(tilt).collect();
    assert!(cruise.len() > 10_000);
    let mean_tilt = cruise.iter().sum::<f64>() / cruise.len() as f64;
    let max_tilt = cruise.iter().cloned().fold(0.0, f64::max);
    assert!(
        (10.0..=25.0).contains(&mean_tilt) && max_tilt < 28.0,
        "copter tilt {mean_tilt} max {max_tilt}"
    );
    let overall = copter.iter().map(tilt).fold(0.0, f64::max);
    assert!(overall < 35.0, "copter tilt {overall} while manoeuvring");
    assert!(
        copter
            .iter()
            .any(|t| t.ground_speed() < 0.01 && r(t).abs() > deg(55.0)),
        "hover turns"
    );
    let airborne = |t: &&vehicles::Truth| -t.pos_ned_m.z > 0.01 || t.vel_ned_m_s.z.abs() > 0.01;
    let flying: Vec<f64> = copter
        .iter()
        .filter(airborne)
        .map(|t| t.current_a)
        .collect();
    let (lo, hi) = flying
        .iter()
        .fold((f64::MAX, 0.0f64), |(lo, hi), &c| (lo.min(c), hi.max(c)));
    assert!(
        lo >= 3.0 && hi <= 45.0 && hi > 30.0,
        "copter current {lo}..{hi}"
    );
    let last = copter.last().unwrap();
    assert!(
        last.pos_ned_m.norm() < 1e-6 && !last.armed,
        "landed at home and disarmed"
    );

    // Plane: 19–22 m/s, banks of 30–45° in coordinated turns, stays over the field.
    let plane = truth_run(Scenario::PlaneOrbit, 600.0, 1);
    let max_bank = plane
        .iter()
        .map(|t| t.euler_rad[0].abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!((30.0..=47.0).contains(&max_bank), "bank {max_bank}");
    let slip_rms = (plane
        .iter()
        .map(|t| t.specific_force_body().y.powi(2))
        .sum::<f64>()
        / plane.len() as f64)
        .sqrt();
    assert!(
        slip_rms < 0.02 * kinematics::G,
        "lateral specific force {slip_rms}"
    );
    assert!(plane
        .iter()
        .all(|t| (18.5..=22.5).contains(&t.ground_speed())));
    assert!(plane
        .iter()
        .all(|t| t.pos_ned_m.xy().norm() < 3000.0 && -t.pos_ned_m.z > 40.0));
}

#[test]
fn a_copter_mission_flown_again_goes_on_from_its_yaw_without_a_whirl() {
    // The mission is about 600 s long; past it the copter flies it again,
    // from the yaw its spins left it at (it once whirled at 1300°/s there).
    let copter = truth_run(Scenario::CopterSurvey, 900.0, 2);
    let fastest = |from: f64, to: f64| {
        copter
            .iter()
            .filter(|t| (from..to).contains(&t.t_s))
            .map(|t| t.euler_rate_rad_s[2].abs())
            .fold(0.0, f64::max)
    };
    let (first, again) = (fastest(0.0, 590.0), fastest(590.0, 900.0));
    assert!(first < deg(90.0), "{}°/s", first.to_degrees());
    assert!(
        again < deg(90.0),
        "{}°/s flying it again",
        again.to_degrees()
    );
    assert!(copter.iter().any(|t| t.t_s > 700.0 && t.armed));
}

#[test]
fn simstate_is_the_truth() {
    let truth = truth_run(Scenario::PlaneOrbit, 20.0, 8);
    let (bytes, _) = run_to_vec(&opts(Scenario::PlaneOrbit, Some(20.0), 8));
    // SIMSTATE goes out at ticks 1, 11, 21, ... (20 Hz, phase 1).
    let sims: Vec<_> = parse(&bytes)
        .into_iter()
        .filter_map(|r| match r.msg {
            MavMessage::SIMSTATE(m) => Some(m),
            _ => None,
        })
        .collect();
    for (j, m) in sims.iter().enumerate() {
        let t = &truth[1 + 10 * j];
        assert!((f64::from(m.roll) - t.euler_rad[0]).abs() < 1e-6);
        assert!((f64::from(m.yaw) - t.yaw()).abs() < 1e-6);
    }
}
