use super::*;
use crate::estimator::rng::Xoshiro256;

const GPS_DT: f64 = 0.2;
const IMU_DT: f64 = 0.04;

/// A drive: yaw rate and speed as functions of time, the antenna `lever_m`
/// ahead of the point that does not slip, GPS velocity `delay_s` late.
struct Drive {
    rate: fn(f64) -> f64,
    speed: fn(f64) -> f64,
    yaw0_rad: f64,
    lever_m: f64,
    delay_s: f64,
    gyro_bias_rad_s: f64,
    speed_noise_m_s: f64,
}

impl Default for Drive {
    fn default() -> Self {
        Drive {
            rate: |_| 0.0,
            speed: |_| 5.0,
            yaw0_rad: 1.0,
            lever_m: 0.0,
            delay_s: 0.0,
            gyro_bias_rad_s: 0.0,
            speed_noise_m_s: 0.05,
        }
    }
}

/// The S-curves of a gentle course: ±16°/s over a 20 s period.
fn s_curves(t: f64) -> f64 {
    16_f64.to_radians() * (std::f64::consts::TAU * t / 20.0).sin()
}

struct Outcome {
    /// (time, |error| rad, σ rad) after every GPS sample with a yaw.
    scored: Vec<(f64, f64, f64)>,
    verdicts: Vec<Result<(), CourseRejection>>,
}

impl Outcome {
    fn rms_deg_from(&self, t0: f64) -> f64 {
        let e: Vec<f64> = self
            .scored
            .iter()
            .filter(|s| s.0 >= t0)
            .map(|s| s.1 * s.1)
            .collect();
        (e.iter().sum::<f64>() / e.len().max(1) as f64)
            .sqrt()
            .to_degrees()
    }
    fn within_2_sigma_from(&self, t0: f64) -> f64 {
        let s: Vec<_> = self.scored.iter().filter(|s| s.0 >= t0).collect();
        s.iter().filter(|s| s.1 <= 2.0 * s.2).count() as f64 / s.len().max(1) as f64
    }
}

fn drive(c: &mut CourseYaw, d: &Drive, duration_s: f64, seed: u64) -> Outcome {
    let mut rng = Xoshiro256::new(seed, 0);
    let step = 0.004;
    let mut yaw = d.yaw0_rad;
    // (time, yaw, rate, speed) at every step, for the delayed GPS.
    let mut history: VecDeque<(f64, f64, f64, f64)> = VecDeque::new();
    let (mut next_imu, mut next_gps) = (0.0, GPS_DT);
    let mut out = Outcome {
        scored: Vec::new(),
        verdicts: Vec::new(),
    };
    let mut t = 0.0;
    while t <= duration_s {
        let rate = (d.rate)(t);
        history.push_back((t, yaw, rate, (d.speed)(t)));
        while history.len() > 2 && history[1].0 <= t - d.delay_s {
            history.pop_front();
        }
        if t + 1e-9 >= next_imu {
            next_imu += IMU_DT;
            c.push_yaw_rate(t, rate + d.gyro_bias_rad_s + 0.005 * rng.normal());
        }
        if t + 1e-9 >= next_gps {
            next_gps += GPS_DT;
            let (_, yaw_then, rate_then, v) = history[0];
            let track = yaw_then + (rate_then * d.lever_m).atan2(v);
            let (vn, ve) = (
                v * track.cos() + d.speed_noise_m_s * rng.normal(),
                v * track.sin() + d.speed_noise_m_s * rng.normal(),
            );
            let sample = CourseSample {
                speed_m_s: vn.hypot(ve),
                course_rad: ve.atan2(vn),
                speed_accuracy_m_s: Some(0.2),
            };
            out.verdicts.push(c.update(t, sample, yaw + 0.15));
            if let Some(e) = c.yaw() {
                out.scored
                    .push((t, diff(e.yaw_rad, yaw).abs(), e.sigma_rad()));
            }
        }
        yaw += rate * step;
        t += step;
    }
    out
}

#[test]
fn given_straight_driving_when_a_few_seconds_have_passed_then_the_course_is_the_yaw() {
    let mut c = CourseYaw::default();
    let out = drive(&mut c, &Drive::default(), 20.0, 1);
    assert!(out.verdicts.iter().all(|v| v.is_ok()), "{:?}", c.counters());
    let rms = out.rms_deg_from(5.0);
    assert!(rms < 0.3, "{rms}");
    let sigma = c.yaw().unwrap().sigma_rad().to_degrees();
    assert!(sigma < 1.0, "{sigma}");
    assert!(out.within_2_sigma_from(0.0) >= 0.95);
}

#[test]
fn given_gentle_s_curves_with_a_lever_a_lag_and_a_gyro_bias_when_a_minute_has_passed_then_yaw_is_within_half_a_degree(
) {
    let d = Drive {
        rate: s_curves,
        speed: |t| 3.0 + 1.5 * (t / 37.0).sin(),
        lever_m: 0.6,
        delay_s: 0.15,
        gyro_bias_rad_s: 0.004,
        ..Drive::default()
    };
    let mut c = CourseYaw::default();
    let out = drive(&mut c, &d, 300.0, 2);
    let rms = out.rms_deg_from(60.0);
    let g = c.geometry();
    println!(
        "gentle: {rms:.2}° RMS after 60 s; lever {:.2} ± {:.2} m, delay {:.3} ± {:.3} s, bias {:.4} rad/s; {:?}",
        g.lever_m, g.lever_sigma_m, g.delay_s, g.delay_sigma_s, g.yaw_rate_bias_rad_s, c.counters()
    );
    assert!(rms < 0.5, "{rms}");
    assert!(
        out.within_2_sigma_from(0.0) >= 0.93,
        "{}",
        out.within_2_sigma_from(0.0)
    );
    assert!((g.lever_m - 0.6).abs() < 0.2, "{g:?}");
    assert!((g.delay_s - 0.15).abs() < 0.05, "{g:?}");
    assert!((g.yaw_rate_bias_rad_s - 0.004).abs() < 0.001, "{g:?}");
}

#[test]
fn given_a_lever_that_is_not_learned_when_turning_then_the_track_alone_would_be_degrees_off() {
    // The same drive with the lever and the lag pinned at zero (at one speed
    // the lag can stand in for the lever): what a course taken as the
    // heading in a turn costs.
    let d = Drive {
        rate: s_curves,
        speed: |_| 3.0,
        lever_m: 0.6,
        ..Drive::default()
    };
    let mut pinned = CourseYaw::new(CourseYawConfig {
        lever_sigma_m: 1e-6,
        delay_prior_s: 0.0,
        delay_sigma_s: 1e-6,
        ..CourseYawConfig::default()
    });
    let mut learned = CourseYaw::default();
    let a = drive(&mut pinned, &d, 120.0, 3).rms_deg_from(60.0);
    let b = drive(&mut learned, &d, 120.0, 3).rms_deg_from(60.0);
    println!("pinned {a:.2}°, learned {b:.2}°");
    assert!(a > 2.0 * b && b < 0.5, "pinned {a}°, learned {b}°");
}

#[test]
fn given_reversing_when_the_course_is_opposite_then_it_is_never_the_yaw() {
    let mut c = CourseYaw::default();
    drive(&mut c, &Drive::default(), 10.0, 4);
    let yaw = c.yaw().unwrap().yaw_rad;
    c.push_yaw_rate(10.2, 0.0);
    let back = CourseSample {
        speed_m_s: 2.0,
        course_rad: wrap_pi(yaw + std::f64::consts::PI),
        speed_accuracy_m_s: Some(0.2),
    };
    assert_eq!(
        c.update(10.2, back, yaw),
        Err(CourseRejection::DisagreesWithReference)
    );
    assert!(diff(c.yaw().unwrap().yaw_rad, yaw).abs() < 1e-3);
}

#[test]
fn given_a_stop_when_slow_then_the_yaw_is_carried_and_its_variance_grows() {
    let mut c = CourseYaw::default();
    drive(&mut c, &Drive::default(), 10.0, 5);
    let before = c.yaw().unwrap();
    let slow = CourseSample {
        speed_m_s: 0.2,
        course_rad: 0.0,
        speed_accuracy_m_s: None,
    };
    let mut t = 10.0;
    for _ in 0..100 {
        t += IMU_DT;
        c.push_yaw_rate(t, 0.0);
        if ((t * 25.0).round() as u64).is_multiple_of(5) {
            assert_eq!(c.update(t, slow, 0.0), Err(CourseRejection::TooSlow));
        }
    }
    let after = c.yaw().unwrap();
    assert!(diff(after.yaw_rad, before.yaw_rad).abs() < 0.01);
    assert!(after.variance_rad2 > before.variance_rad2);
}

#[test]
fn given_a_gyro_gap_when_the_next_course_comes_then_the_yaw_starts_again_from_it() {
    let mut c = CourseYaw::default();
    drive(&mut c, &Drive::default(), 10.0, 6);
    c.push_yaw_rate(11.0, 0.0);
    let s = CourseSample {
        speed_m_s: 5.0,
        course_rad: 1.3,
        speed_accuracy_m_s: Some(0.2),
    };
    assert_eq!(c.update(11.0, s, 1.3), Ok(()));
    assert!((c.yaw().unwrap().yaw_rad - 1.3).abs() < 1e-9);
}

#[test]
fn given_a_course_that_jumps_and_stays_when_judged_then_it_is_gated_then_followed() {
    let mut c = CourseYaw::default();
    drive(&mut c, &Drive::default(), 10.0, 7);
    let jumped = CourseSample {
        speed_m_s: 5.0,
        course_rad: 1.0 + 20_f64.to_radians(),
        speed_accuracy_m_s: Some(0.2),
    };
    let mut t = 10.0;
    let mut verdicts = Vec::new();
    for _ in 0..12 {
        for _ in 0..5 {
            t += IMU_DT;
            c.push_yaw_rate(t, 0.0);
        }
        verdicts.push(c.update(t, jumped, 1.0));
    }
    assert_eq!(verdicts[0], Err(CourseRejection::Gated));
    assert_eq!(c.counters().restarts, 1);
    assert!(diff(c.yaw().unwrap().yaw_rad, jumped.course_rad).abs() < 0.5_f64.to_radians());
}

#[test]
fn given_bad_inputs_when_fed_then_they_are_refused_and_counted_without_harm() {
    let mut c = CourseYaw::default();
    drive(&mut c, &Drive::default(), 10.0, 8);
    let good = c.yaw().unwrap();
    let s = CourseSample {
        speed_m_s: 5.0,
        course_rad: 1.0,
        speed_accuracy_m_s: Some(f64::NAN),
    };
    let nan_speed = CourseSample {
        speed_m_s: f64::NAN,
        ..s
    };
    assert_eq!(
        c.update(10.1, nan_speed, 1.0),
        Err(CourseRejection::InvalidInput)
    );
    assert_eq!(c.update(9.0, s, 1.0), Err(CourseRejection::InvalidInput));
    assert_eq!(
        c.update(10.2, s, f64::NAN),
        Err(CourseRejection::InvalidInput)
    );
    assert_eq!(c.counters().invalid, 3);
    assert!(c.yaw().unwrap().yaw_rad.is_finite());
    assert!(diff(c.yaw().unwrap().yaw_rad, good.yaw_rad).abs() < 0.01);
    // A NaN rate breaks the carry: the yaw is forgotten until the next course.
    c.push_yaw_rate(10.3, f64::NAN);
    c.push_yaw_rate(10.34, 0.0);
    assert_eq!(c.update(10.34, s, 1.0), Ok(()));
    assert!(c.yaw().unwrap().variance_rad2 > good.variance_rad2);
}

#[test]
fn given_body_rates_when_banked_then_earth_yaw_rate_combines_q_and_r() {
    let roll = 30_f64.to_radians();
    let rate = earth_yaw_rate_rad_s([0.0, 0.5 * roll.sin(), 0.5 * roll.cos()], roll, 0.0).unwrap();
    assert!((rate - 0.5).abs() < 1e-12);
    assert!(earth_yaw_rate_rad_s([0.0, 0.0, 1.0], 0.0, 89_f64.to_radians()).is_none());
    assert!(earth_yaw_rate_rad_s([0.0, f64::NAN, 1.0], 0.0, 0.0).is_none());
}
