use super::*;
use crate::estimator::heading::{magnetic_heading, ned_to_body};

fn deg(d: f64) -> f64 {
    d.to_radians()
}

/// Specific force at rest at this attitude.
fn at_rest(roll: f64, pitch: f64) -> [f64; 3] {
    ned_to_body([0.0, 0.0, -GRAVITY_M_S2], roll, pitch, 0.0)
}

#[test]
fn given_a_still_tilted_vehicle_when_updated_then_it_reads_its_tilt() {
    let mut f = TiltFilter::default();
    for _ in 0..500 {
        f.update(0.02, [0.0; 3], at_rest(deg(10.0), deg(-5.0)), None);
    }
    let t = f.attitude().unwrap();
    assert!(
        (t.roll_rad - deg(10.0)).abs() < 1e-3,
        "{}",
        t.roll_rad.to_degrees()
    );
    assert!((t.pitch_rad - deg(-5.0)).abs() < 1e-3);
    assert!(t.variance_rad2 < deg(0.5).powi(2));
}

#[test]
fn given_a_constant_roll_gyro_bias_when_still_then_the_bias_is_learned() {
    let mut f = TiltFilter::default();
    let bias = deg(0.5);
    for _ in 0..(300 * 50) {
        f.update(0.02, [bias, -bias, 0.0], at_rest(0.0, 0.0), None);
    }
    let b = f.bias_rad_s().unwrap();
    assert!((b[0] - bias).abs() < deg(0.02), "{}", b[0].to_degrees());
    assert!((b[1] + bias).abs() < deg(0.02), "{}", b[1].to_degrees());
    assert!(f.attitude().unwrap().roll_rad.abs() < deg(0.1));
}

#[test]
fn given_a_sustained_forward_acceleration_when_unaided_then_gravity_is_left_out() {
    let mut f = TiltFilter::default();
    for _ in 0..(60 * 50) {
        f.update(0.02, [0.0; 3], at_rest(0.0, 0.0), None);
    }
    // 2 m/s² forward with no rotation: gravity would say 11.5° nose up.
    let mut force = at_rest(0.0, 0.0);
    force[0] += 2.0;
    for _ in 0..(5 * 50) {
        f.update(0.02, [0.0; 3], force, None);
    }
    assert!(f.attitude().unwrap().pitch_rad.abs() < deg(1.0));
    let c = f.counters();
    assert!(c.rejected + c.coasted >= 240, "{c:?}");
}

#[test]
fn given_bad_inputs_when_updated_then_nothing_changes_and_they_are_counted() {
    let mut f = TiltFilter::default();
    for _ in 0..100 {
        f.update(0.02, [0.0; 3], at_rest(deg(3.0), 0.0), None);
    }
    let before = f.attitude().unwrap();
    let nan = f64::NAN;
    let inf = f64::INFINITY;
    assert_eq!(
        f.update(0.0, [0.0; 3], at_rest(0.0, 0.0), None),
        TiltStep::Invalid
    );
    assert_eq!(
        f.update(-1.0, [0.0; 3], at_rest(0.0, 0.0), None),
        TiltStep::Invalid
    );
    assert_eq!(
        f.update(nan, [0.0; 3], at_rest(0.0, 0.0), None),
        TiltStep::Invalid
    );
    assert_eq!(
        f.update(0.02, [nan, 0.0, 0.0], at_rest(0.0, 0.0), None),
        TiltStep::Invalid
    );
    assert_eq!(
        f.update(0.02, [0.0; 3], [0.0, inf, 0.0], None),
        TiltStep::Invalid
    );
    assert_eq!(f.attitude().unwrap(), before);
    assert_eq!(f.counters().invalid, 5);
    // A non-finite speed is no aid, free fall is no gravity, a huge dt is a gap.
    let s = f.update(
        0.02,
        [0.0; 3],
        at_rest(deg(3.0), 0.0),
        Some(CentripetalAid { speed_m_s: nan }),
    );
    assert_eq!(s, TiltStep::Fused);
    assert_eq!(
        f.update(0.02, [0.0; 3], [0.0; 3], None),
        TiltStep::Propagated
    );
    assert_eq!(
        f.update(1e300, [10.0; 3], at_rest(deg(3.0), 0.0), None),
        TiltStep::Gap
    );
    assert_eq!(
        f.update(0.02, [1e3; 3], at_rest(deg(3.0), 0.0), None),
        TiltStep::Invalid
    );
    let t = f.attitude().unwrap();
    assert!(t.roll_rad.is_finite() && t.variance_rad2.is_finite() && t.variance_rad2 > 0.0);
    f.reset();
    assert!(f.attitude().is_none());
}

/// The first-order formula against levelling a field with perturbed angles.
#[test]
fn given_a_small_tilt_error_when_levelling_then_the_heading_moves_as_derived() {
    let incl = deg(-66.0);
    let h = 240.0;
    let field_ned = [h, 0.0, h * incl.tan()];
    let e = deg(0.01);
    let mut worst = 0.0f64;
    for &(roll, pitch) in &[(0.0, 0.0), (deg(15.0), deg(-10.0)), (deg(-30.0), deg(25.0))] {
        for k in 0..24 {
            let yaw = deg(f64::from(k) * 15.0 - 172.0);
            let b = ned_to_body(field_ned, roll, pitch, yaw);
            for &(dr, dp) in &[(e, 0.0), (0.0, e), (e, -e)] {
                let got = angle::diff(magnetic_heading(b, roll + dr, pitch + dp), yaw);
                let want = heading_error_from_tilt(dr, dp, pitch, yaw, incl);
                worst = worst.max((got - want).abs() / e);
            }
        }
    }
    // Second-order terms only: about a thousandth of the error itself at 0.01°.
    assert!(worst < 2e-3, "worst relative mismatch {worst}");
    // Level at −66°: a tilt σ becomes |tan I| = 2.25× as much heading σ at most.
    let s = heading_sigma_from_tilt(1.0, 0.0, 0.0, deg(30.0), incl);
    assert!((s - incl.tan().abs()).abs() < 1e-12, "{s}");
    assert!(heading_sigma_from_tilt(f64::NAN, 0.0, 0.0, 0.0, incl).is_infinite());
    assert!(heading_sigma_from_tilt(1.0, 0.0, 0.0, 0.0, deg(90.0)).is_finite());
}

fn ground() -> TiltFilter {
    TiltFilter::new(TiltConfig::ground())
}

#[test]
fn given_a_parked_tilted_ground_vehicle_when_updated_then_it_reads_tilt_speed_zero_and_rate_biases()
{
    let mut f = ground();
    let bias = [deg(0.4), deg(-0.3), deg(0.5)];
    let rest = at_rest(deg(4.0), deg(-3.0));
    for _ in 0..(120 * 50) {
        f.update(0.02, bias, rest, SpeedAid::Unknown);
    }
    let t = f.attitude().unwrap();
    assert!(
        (t.roll_rad - deg(4.0)).abs() < deg(0.1),
        "{}",
        t.roll_rad.to_degrees()
    );
    assert!(
        (t.pitch_rad - deg(-3.0)).abs() < deg(0.1),
        "{}",
        t.pitch_rad.to_degrees()
    );
    let v = f.speed().unwrap();
    assert!(
        v.still && v.speed_m_s.abs() < 0.01 && v.variance_m2_s2.sqrt() < 0.05,
        "{v:?}"
    );
    let b = f.bias_rad_s().unwrap();
    let (br, _) = f.ground_biases().unwrap();
    for (got, want) in [b[0], b[1], br].into_iter().zip(bias) {
        assert!(
            (got - want).abs() < deg(0.02),
            "{} vs {}",
            got.to_degrees(),
            want.to_degrees()
        );
    }
    assert!(f.counters().zero_speed > 5000, "{:?}", f.counters());
}

#[test]
fn given_a_ground_vehicle_cruising_straight_without_gps_when_it_looks_parked_then_its_speed_is_kept(
) {
    let mut f = ground();
    let level = at_rest(0.0, 0.0);
    for _ in 0..(20 * 50) {
        f.update(
            0.02,
            [0.0; 3],
            level,
            SpeedAid::Known {
                speed_m_s: 6.0,
                sigma_m_s: 0.1,
            },
        );
    }
    // Constant speed, no rotation, no vibration: an IMU cannot tell this from parked.
    for _ in 0..(60 * 50) {
        f.update(0.02, [0.0; 3], level, SpeedAid::Unknown);
    }
    let v = f.speed().unwrap();
    assert!((v.speed_m_s - 6.0).abs() < 0.1 && !v.still, "{v:?}");
    let c = f.counters();
    assert_eq!(c.zero_speed, 0, "{c:?}");
    assert!(c.zero_speed_refused > 2900, "{c:?}");
    assert!(f.attitude().unwrap().roll_rad.abs() < deg(0.05));
}

#[test]
fn given_a_repeated_gps_speed_when_ground_then_it_is_fused_once_per_change() {
    let mut f = ground();
    for k in 0..(10 * 50) {
        // A 5 Hz receiver read at 50 Hz: each value ten times.
        let v = 2.0 + 0.01 * f64::from(k / 10 % 2);
        let force = [0.0, 0.3 * v, -GRAVITY_M_S2];
        f.update(
            0.02,
            [0.0, 0.0, 0.3],
            force,
            SpeedAid::Known {
                speed_m_s: v,
                sigma_m_s: 0.1,
            },
        );
    }
    // Turning from the start, it starts after `max_wait_for_quiet_s` (2 s):
    // the 40 changes of the last 8 s, not the 400 samples.
    let c = f.counters();
    assert!(c.speed_fused >= 39 && c.speed_fused <= 41, "{c:?}");
    let v = f.speed().unwrap();
    assert!((v.speed_m_s - 2.005).abs() < 0.05, "{v:?}");
}

#[test]
fn given_bad_inputs_when_ground_then_nothing_panics_and_outputs_stay_finite() {
    let mut f = ground();
    for _ in 0..100 {
        f.update(0.02, [0.0; 3], at_rest(deg(3.0), 0.0), SpeedAid::Unknown);
    }
    let before = f.attitude().unwrap();
    assert_eq!(
        f.update(0.0, [0.0; 3], at_rest(0.0, 0.0), None),
        TiltStep::Invalid
    );
    assert_eq!(
        f.update(0.02, [f64::NAN, 0.0, 0.0], at_rest(0.0, 0.0), None),
        TiltStep::Invalid
    );
    assert_eq!(f.attitude().unwrap(), before);
    let nasty = [f64::NAN, f64::INFINITY, -1.0, 1e300, -1e300, 0.0];
    for (i, &a) in nasty.iter().enumerate() {
        for &b in &nasty {
            let aid = SpeedAid::Known {
                speed_m_s: a,
                sigma_m_s: b,
            };
            let dt = if i == 3 { 1e300 } else { 0.02 };
            f.update(dt, [0.1, -0.2, 0.3], [1.0, 2.0, -9.0], aid);
            f.update(0.02, [0.0; 3], [0.0; 3], aid);
            f.update(0.02, [10.0, -10.0, 30.0], [100.0, -100.0, 300.0], aid);
            let t = f.attitude().unwrap();
            let v = f.speed().unwrap();
            assert!(t.roll_rad.is_finite() && t.pitch_rad.is_finite());
            assert!(t.variance_rad2.is_finite() && t.variance_rad2 > 0.0);
            assert!(v.speed_m_s.is_finite() && v.variance_m2_s2.is_finite());
            assert!(v.variance_m2_s2 > 0.0);
        }
    }
    f.reset();
    assert!(f.attitude().is_none() && f.speed().is_none());
}

#[test]
fn given_two_tilts_when_choosing_then_the_more_certain_wins_and_says_why() {
    let own = Tilt {
        roll_rad: deg(2.0),
        pitch_rad: deg(1.0),
        variance_rad2: deg(0.3).powi(2),
    };
    let c = choose(
        Some(own),
        (deg(3.0), deg(1.0)),
        AUTOPILOT_TILT_SIGMA_WITHOUT_GPS_RAD,
    )
    .unwrap();
    assert_eq!(
        (c.source, c.reason),
        (TiltSource::Own, TiltReason::MoreCertain)
    );
    let c = choose(Some(own), (deg(2.1), deg(1.0)), deg(0.15)).unwrap();
    assert_eq!(c.source, TiltSource::Autopilot);
    let c = choose(Some(own), (deg(8.0), deg(1.0)), deg(0.15)).unwrap();
    assert_eq!(c.source, TiltSource::Autopilot);
    assert!(matches!(c.reason, TiltReason::Disagree { .. }));
    assert!((c.sigma_rad - deg(6.0)).abs() < 1e-9);
    let c = choose(None, (0.0, 0.0), deg(4.4)).unwrap();
    assert_eq!(c.reason, TiltReason::OwnUnavailable);
    let c = choose(Some(own), (f64::NAN, 0.0), deg(1.0)).unwrap();
    assert_eq!(c.reason, TiltReason::AutopilotUnavailable);
    assert!(choose(None, (f64::NAN, 0.0), 1.0).is_none());
}

/// Step `k` at 100 Hz of a drive with GPS speeds (`speed_m_s`) at 5 Hz for
/// two minutes, none after.
fn gps_speed_for_two_minutes(k: usize, speed_m_s: f64) -> SpeedAid {
    if k < 120 * 100 && k % 20 == 0 {
        SpeedAid::Known {
            speed_m_s,
            sigma_m_s: 0.1,
        }
    } else {
        SpeedAid::Unknown
    }
}

/// Ten metres a second along a level straight, 100 Hz, the vertical
/// accelerometer reading `az_bias` m/s² off: GPS speeds at 5 Hz for two
/// minutes, then none for one. The pitch at the end, degrees.
fn pitch_after_a_straight_without_gps(az_bias: f64) -> f64 {
    let mut f = ground();
    let force = [0.0, 0.0, -GRAVITY_M_S2 + az_bias];
    for k in 0..(180 * 100) {
        let aid = gps_speed_for_two_minutes(k, 10.0);
        f.update(0.01, [0.0; 3], force, aid);
    }
    f.attitude().unwrap().pitch_rad.to_degrees()
}

#[test]
fn given_a_vertical_accelerometer_bias_when_gps_is_lost_on_a_straight_then_the_pitch_holds() {
    // The no-lift constraint reads a vertical force as `−q·v`: at 10 m/s
    // a 0.08 m/s² bias (8 mG) is a pitch rate of 0.46°/s if nothing else
    // explains it. Learned as the accelerometer's while GPS holds the
    // speed, it stays out of the pitch once GPS is gone.
    let unbiased = pitch_after_a_straight_without_gps(0.0);
    let biased = pitch_after_a_straight_without_gps(0.08);
    assert!(unbiased.abs() < 0.05, "{unbiased}°");
    assert!(biased.abs() < 0.2, "{biased}°");
}

/// A straight at 11 m/s on a rough road: the body pitches 0.2° on its
/// springs at 1.9 Hz while the path stays level. GPS speed for 120 s, then
/// none for 60 s. Returns the speed error and the pitch error's RMS over
/// the last 60 s.
fn rough_straight_without_gps() -> (f64, f64) {
    let mut f = ground();
    let (amplitude, hz) = (0.2f64.to_radians(), 1.9);
    let w = std::f64::consts::TAU * hz;
    let dt = 0.01;
    let mut ms = 0.0;
    let mut n = 0;
    for k in 0..(180 * 100) {
        let t = k as f64 * dt;
        let theta = amplitude * (w * t).sin();
        let q = amplitude * w * (w * t).cos();
        let force = [GRAVITY_M_S2 * theta.sin(), 0.0, -GRAVITY_M_S2 * theta.cos()];
        let aid = gps_speed_for_two_minutes(k, 11.0);
        f.update(dt, [0.0, q, 0.0], force, aid);
        if k >= 120 * 100 {
            let e = f.attitude().unwrap().pitch_rad - theta;
            ms += e * e;
            n += 1;
        }
    }
    let speed = f.speed().unwrap().speed_m_s;
    (speed - 11.0, (ms / n as f64).sqrt().to_degrees())
}

#[test]
fn given_a_body_pitching_on_its_springs_when_gps_is_lost_then_speed_and_pitch_hold() {
    // The no-lift constraint's `−q·v` with the body's pitch rate reads
    // 0.45 m/s² of vertical force that is not there; let into the speed, it
    // took 14 m/s of it within the minute.
    let (speed_err, pitch_rms) = rough_straight_without_gps();
    assert!(speed_err.abs() < 0.5, "{speed_err} m/s");
    assert!(pitch_rms < 0.1, "{pitch_rms}°");
}
