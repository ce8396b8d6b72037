//! Roll and pitch from the IMU: the air estimator on a car, aided and unaided.

use super::*;

#[test]
fn given_a_car_in_a_steady_turn_when_aided_by_its_speed_then_tilt_is_within_half_a_degree() {
    for (seed, hz) in [(1, 50.0), (2, 25.0), (3, 50.0)] {
        let (e, s) = tilt_run(seed, hz, true, &warm_up_then_turn(), 102.0);
        let (r, max) = (rms(&e), e.iter().fold(0.0f64, |m, v| m.max(*v)));
        eprintln!(
            "aided, seed {seed}, {hz} Hz: tilt error {r:.3}° RMS, {max:.3}° max, σ median {:.3}°",
            median(&s)
        );
        assert!(r <= 0.5, "{r}");
    }
}

#[test]
fn given_a_car_in_a_steady_turn_when_unaided_then_tilt_stays_bounded_and_its_sigma_says_so() {
    for (seed, hz) in [(4, 50.0), (5, 25.0)] {
        let (e, s) = tilt_run(seed, hz, false, &warm_up_then_turn(), 102.0);
        let (r, max) = (rms(&e), e.iter().fold(0.0f64, |m, v| m.max(*v)));
        let within =
            e.iter().zip(&s).filter(|(e, s)| **e <= 2.0 * **s).count() as f64 / e.len() as f64;
        eprintln!(
            "unaided, seed {seed}, {hz} Hz: tilt error {r:.2}° RMS, {max:.2}° max, σ median {:.2}°, {:.0} % within 2σ",
            median(&s),
            100.0 * within
        );
        // Gravity would say 16°; the gyro carries the tilt through the turn.
        assert!(max < 5.0, "{max}");
        assert!(within > 0.9, "{within}");
    }
}

#[test]
fn given_two_minutes_of_s_curves_when_aided_then_tilt_is_about_half_a_degree_and_unaided_bounded() {
    let legs = [
        (20.0, Leg::Straight),
        (
            120.0,
            Leg::SCurves {
                amplitude_deg_s: 60.0,
                period_s: 6.0,
            },
        ),
    ];
    let (e, _) = tilt_run(6, 50.0, true, &legs, 30.0);
    let (eu, su) = tilt_run(6, 50.0, false, &legs, 30.0);
    let within =
        eu.iter().zip(&su).filter(|(e, s)| **e <= 2.0 * **s).count() as f64 / eu.len() as f64;
    eprintln!("S-curves to 60°/s: tilt {:.2}° RMS aided, {:.2}° unaided ({:.0} % within 2σ, σ median {:.2}°)", rms(&e), rms(&eu), 100.0 * within, median(&su));
    assert!(rms(&e) < 0.6);
    // Unaided, two minutes of unbroken S-curves leave gravity almost unusable:
    // no better than EKF3 without GPS (3–4.4°), but bounded.
    assert!(rms(&eu) < 5.0);
}
