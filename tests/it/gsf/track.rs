//! The yaw of a rover's GPS track.

use super::*;

/// The track yaw scored after its first minute; asserts that it used most
/// courses (all but the first minute's and the stops) and that its σ covers
/// its error, and returns its RMS error, degrees.
fn track_yaw_rms_deg(course: Course, seed: u64, name: &str) -> f64 {
    let mut s = spec(course, 600.0, seed);
    s.score_from_s = 60.0;
    let (r, _) = run_plain(&s);
    println!(
        "track yaw, {name}: {} of {} courses used, {:.2}° RMS, {:.0} % within 2σ",
        r.course_accepted,
        r.course_gps_samples,
        r.course_rms_deg(),
        100.0 * r.course_coverage()
    );
    assert!(
        r.course_accepted > r.course_gps_samples * 8 / 10 * 9 / 10,
        "{}",
        r.course_accepted
    );
    assert!(r.course_coverage() >= 0.95, "{}", r.course_coverage());
    r.course_rms_deg()
}

#[test]
fn given_gentle_ground_driving_when_past_the_first_minute_then_the_track_yaw_is_sharp_and_honest() {
    let rms = track_yaw_rms_deg(gentle_ground(), 71, "gentle");
    assert!(rms < 0.6, "{rms}");
}

#[test]
fn given_hard_driving_when_turning_most_of_the_time_then_the_track_yaw_holds_too() {
    let rms = track_yaw_rms_deg(hard_ground(), 72, "hard");
    assert!(rms < 0.7, "{rms}");
}

#[test]
fn given_sensors_worse_than_the_defaults_assume_when_driving_or_orbiting_then_sigma_still_covers_the_error(
) {
    // Each departs from what the default configuration assumes: no GPS delay or twice the
    // assumed 0.1 s, a 1° tilt error in the roll/pitch input, a receiver claiming 0.15 m/s
    // while its noise is 0.3, vibration of 1 m/s² on the accelerometer.
    for factor in [
        "no delay",
        "0.2 s delay",
        "1° tilt bias",
        "optimistic vel_acc",
        "1 m/s² vibration",
    ] {
        for (name, course) in [
            ("gentle", gentle_ground()),
            ("hard", hard_ground()),
            ("orbit", fixed_wing_orbit()),
        ] {
            let mut s = spec(course, 600.0, 6);
            match factor {
                "no delay" => s.sensors.gps_delay_s = 0.0,
                "0.2 s delay" => s.sensors.gps_delay_s = 0.2,
                "1° tilt bias" => {
                    s.sensors.tilt_bias_rad = [1.0_f64.to_radians(), -0.7_f64.to_radians()]
                }
                "optimistic vel_acc" => {
                    s.sensors.gps_sigma_m_s = 0.3;
                    s.sensors.gps_reported_accuracy_m_s = Some(0.15);
                }
                _ => s.sensors.accel_sigma_m_s2 = 1.0,
            }
            let (r, _) = run_plain(&s);
            r.print(&format!("{factor}, {name}"));
            assert!(
                r.converged_s.is_some_and(|t| t <= 60.0),
                "{factor}, {name}: {:?}",
                r.converged_s
            );
            assert!(
                r.coverage_2_sigma() >= 0.93,
                "{factor}, {name}: {}",
                r.coverage_2_sigma()
            );
            assert!(r.rms_deg() < 3.5, "{factor}, {name}: {}", r.rms_deg());
        }
    }
}
