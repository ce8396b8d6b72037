//! The generator checked against itself, then the GSF yaw against the truth.

use super::*;

#[test]
fn given_the_generator_when_integrating_its_specific_force_then_it_reproduces_its_velocity() {
    for course in [gentle_ground(), hard_ground(), fixed_wing_orbit()] {
        let mut yaw = course.initial_yaw_rad;
        let step = 0.001;
        let first = truth_at(&course, 0.0, yaw);
        let mut vel = first.vel_ne_m_s;
        for tick in 1..=120_000u64 {
            let t = tick as f64 * step;
            let before = truth_at(&course, t - step, yaw);
            yaw += 0.5 * (course.command(t - step).0 + course.command(t).0) * step;
            let now = truth_at(&course, t, yaw);
            // Rotate the specific force back to NED, add gravity, integrate (trapezoid).
            let to_ned = |tr: &Truth| {
                let f = tr.specific_force_m_s2;
                // Inverse of ned_to_body: apply the rotation, not its transpose.
                let (sr, cr) = tr.roll_rad.sin_cos();
                let (sp, cp) = tr.pitch_rad.sin_cos();
                let (sy, cy) = tr.yaw_rad.sin_cos();
                let n = cy * cp * f[0]
                    + (cy * sp * sr - sy * cr) * f[1]
                    + (cy * sp * cr + sy * sr) * f[2];
                let e = sy * cp * f[0]
                    + (sy * sp * sr + cy * cr) * f[1]
                    + (sy * sp * cr - cy * sr) * f[2];
                let d = -sp * f[0] + cp * sr * f[1] + cp * cr * f[2] + G;
                [n, e, d]
            };
            let (a0, a1) = (to_ned(&before), to_ned(&now));
            vel[0] += 0.5 * (a0[0] + a1[0]) * step;
            vel[1] += 0.5 * (a0[1] + a1[1]) * step;
            assert!(
                a1[2].abs() < 1e-6,
                "vertical specific force not balanced: {}",
                a1[2]
            );
            let drift = (vel[0] - now.vel_ne_m_s[0]).hypot(vel[1] - now.vel_ne_m_s[1]);
            assert!(
                drift < 0.02,
                "velocity drifted {drift} m/s from the integrated specific force at {t} s"
            );
            // Body rates integrate to the yaw: ψ̇ from the body rates matches the command.
            let rate =
                earth_yaw_rate_rad_s(now.body_rate_rad_s, now.roll_rad, now.pitch_rad).unwrap();
            assert!((rate - course.command(t).0).abs() < 1e-6);
        }
    }
}

#[test]
fn given_the_orbit_when_flown_then_it_is_banked_30_degrees_and_lasts_22_seconds() {
    let course = fixed_wing_orbit();
    let (rate, speed) = course.command(10.0);
    assert!((course.tilt(10.0).0.to_degrees() - 30.0).abs() < 1e-9);
    assert!((TAU / rate - 22.19).abs() < 0.01, "{}", TAU / rate);
    assert_eq!(speed, 20.0);
}

const ORBIT_S: f64 = 22.19;

#[test]
fn given_gentle_ground_driving_when_60_s_have_passed_then_yaw_is_converged_and_sigma_covers_the_error(
) {
    for seed in [1, 2, 3] {
        let (r, gsf) = run_plain(&spec(gentle_ground(), 600.0, seed));
        r.print(&format!("gentle ground seed {seed}"));
        assert!(
            r.converged_s.is_some_and(|t| t <= 60.0),
            "{:?}",
            r.converged_s
        );
        assert!(r.coverage_2_sigma() >= 0.93, "{}", r.coverage_2_sigma());
        assert!(r.coverage_3_sigma() >= 0.99, "{}", r.coverage_3_sigma());
        assert!(r.rms_deg() < 3.0, "{}", r.rms_deg());
        assert!(r.samples > 2500);
        assert_eq!(gsf.counters().resets, 0);
    }
}

#[test]
fn given_hard_ground_driving_when_60_s_have_passed_then_yaw_is_converged_and_sigma_covers_the_error(
) {
    for seed in [11, 12, 13] {
        let (r, gsf) = run_plain(&spec(hard_ground(), 600.0, seed));
        r.print(&format!("hard ground seed {seed}"));
        assert!(
            r.converged_s.is_some_and(|t| t <= 60.0),
            "{:?}",
            r.converged_s
        );
        assert!(r.coverage_2_sigma() >= 0.93, "{}", r.coverage_2_sigma());
        assert!(r.coverage_3_sigma() >= 0.99, "{}", r.coverage_3_sigma());
        assert!(r.rms_deg() < 2.0, "{}", r.rms_deg());
        assert_eq!(gsf.counters().resets, 0);
    }
}

#[test]
fn given_a_fixed_wing_orbit_in_wind_when_one_orbit_has_passed_then_yaw_is_converged_and_sigma_covers_the_error(
) {
    for seed in [21, 22, 23] {
        let (r, gsf) = run_plain(&spec(fixed_wing_orbit(), 300.0, seed));
        r.print(&format!("fixed-wing orbit seed {seed}"));
        assert!(
            r.converged_s.is_some_and(|t| t <= ORBIT_S),
            "{:?}",
            r.converged_s
        );
        assert!(r.coverage_2_sigma() >= 0.93, "{}", r.coverage_2_sigma());
        assert!(r.rms_deg() < 2.0, "{}", r.rms_deg());
        assert_eq!(gsf.counters().resets, 0);
    }
}

#[test]
fn given_noisier_and_quieter_gps_when_driving_gently_then_sigma_still_covers_the_error() {
    for (sigma, reported) in [(0.1, Some(0.1)), (0.3, Some(0.3)), (0.3, None)] {
        let mut s = spec(gentle_ground(), 600.0, 31);
        s.sensors.gps_sigma_m_s = sigma;
        s.sensors.gps_reported_accuracy_m_s = reported;
        let (r, _) = run_plain(&s);
        r.print(&format!(
            "gentle ground, GPS σ {sigma} reported {reported:?}"
        ));
        assert!(
            r.converged_s.is_some_and(|t| t <= 60.0),
            "{:?}",
            r.converged_s
        );
        assert!(r.coverage_2_sigma() >= 0.93, "{}", r.coverage_2_sigma());
    }
}

#[test]
fn given_a_stationary_vehicle_for_ten_minutes_when_gps_noise_wanders_then_no_confident_yaw_is_reported(
) {
    for seed in [41, 42] {
        let mut s = spec(stationary(), 600.0, seed);
        s.sensors.gps_sigma_m_s = 0.3;
        let mut reported = 0usize;
        let mut gsf = GsfYaw::default();
        run(&s, &mut gsf, &mut |_, g, truth| {
            if let Some(e) = g.yaw() {
                reported += 1;
                // Anything reported must at least be honest.
                assert!(
                    diff(e.yaw_rad, truth.yaw_rad).abs() <= 3.0 * e.sigma_rad(),
                    "{e:?} vs {}",
                    truth.yaw_rad
                );
            }
        });
        let composite = gsf.estimate().map(|e| e.sigma_rad().to_degrees());
        println!("stationary seed {seed}: yaw reported {reported} times, composite σ at the end {composite:?}°, counters {:?}", gsf.counters());
        assert_eq!(reported, 0);
    }
}

#[test]
fn given_a_stationary_start_when_the_vehicle_then_drives_then_it_converges_within_60_s_of_driving()
{
    let mut course = gentle_ground();
    course.lead_in = vec![(300.0, 0.0, 0.0)];
    let mut s = spec(course, 600.0, 51);
    s.score_from_s = 300.0;
    let (r, _) = run_plain(&s);
    r.print("stationary 300 s then gentle");
    assert!(
        r.converged_s.is_some_and(|t| t <= 360.0),
        "{:?}",
        r.converged_s
    );
    assert!(r.coverage_2_sigma() >= 0.93, "{}", r.coverage_2_sigma());
}

#[test]
fn given_nan_inputs_dt_spikes_gaps_and_gps_glitches_when_driving_then_nothing_panics_and_yaw_recovers(
) {
    let faults = vec![
        Fault::NanGyro {
            at_s: 100.0,
            for_s: 0.5,
        },
        Fault::NanAccel {
            at_s: 110.0,
            for_s: 0.2,
        },
        Fault::NanAttitude {
            at_s: 120.0,
            for_s: 1.0,
        },
        Fault::BadDt {
            at_s: 130.0,
            dt_s: 0.0,
        },
        Fault::BadDt {
            at_s: 131.0,
            dt_s: -0.04,
        },
        Fault::BadDt {
            at_s: 132.0,
            dt_s: f64::NAN,
        },
        Fault::BadDt {
            at_s: 133.0,
            dt_s: f64::INFINITY,
        },
        Fault::BadDt {
            at_s: 134.0,
            dt_s: 1e12,
        },
        Fault::ImuGap {
            at_s: 200.0,
            for_s: 0.6,
        },
        Fault::GpsNan {
            at_s: 220.0,
            for_s: 1.0,
        },
        Fault::GpsGlitch {
            at_s: 240.0,
            for_s: 1.0,
            offset_m_s: [40.0, -30.0],
        },
        Fault::GpsOutage {
            at_s: 260.0,
            for_s: 30.0,
        },
        Fault::ImuGap {
            at_s: 320.0,
            for_s: 5.0,
        },
    ];
    let mut s = spec(gentle_ground(), 700.0, 61);
    s.faults = faults;
    let mut gsf = GsfYaw::default();
    let mut last_unconverged_s = 0.0;
    let mut after_faults = Report::default();
    run(&s, &mut gsf, &mut |t, g, truth| match g.yaw() {
        None => last_unconverged_s = t,
        Some(e) if t > 400.0 => {
            let err = diff(e.yaw_rad, truth.yaw_rad).abs();
            after_faults.samples += 1;
            after_faults.within_2_sigma += usize::from(err <= 2.0 * e.sigma_rad());
            after_faults.sum_sq_err += err * err;
        }
        Some(_) => {}
    });
    let c = gsf.counters();
    println!(
        "faults: last unconverged at {last_unconverged_s:.1} s; after 400 s rms {:.2}° within 2σ {:.1}%; counters {c:?}",
        after_faults.rms_deg(),
        100.0 * after_faults.coverage_2_sigma()
    );
    assert!(c.imu_bad_dt >= 4, "{c:?}");
    assert!(c.imu_invalid >= 30, "{c:?}");
    assert!(c.imu_gaps >= 2, "{c:?}");
    assert!(c.velocity_invalid >= 5, "{c:?}");
    assert!(c.velocity_rejected >= 4, "{c:?}");
    assert!(
        c.resets >= 2,
        "the 1e12 s step and the 5 s gap each restart the bank: {c:?}"
    );
    // Back within 60 s of driving after the last fault (the 5 s IMU gap at 320 s).
    assert!(last_unconverged_s <= 325.0 + 60.0, "{last_unconverged_s}");
    assert!(after_faults.coverage_2_sigma() >= 0.93);
    assert!(after_faults.rms_deg() < 3.0);
}
