//! The magnetometer's delay behind its time stamp, found from turning.

use super::*;

struct DelayRun {
    estimate: DelayEstimate,
    fresh: u64,
    reads: usize,
    messages: usize,
    repeat_fraction: f64,
    rate_hz: f64,
    /// The true age of the field at its first appearance, mean (s).
    true_age_s: f64,
}

fn delay_run(seed: u64, legs: &[(f64, Leg)], delay_s: f64) -> DelayRun {
    let truth = Truth::new(legs);
    let mut imu = Imu::new(seed);
    let stream = raw_imu_stream(&truth, &mut imu, 50.0, delay_s, seed);
    let mut tilt = TiltFilter::default();
    let mut gyro = GyroYaw::default();
    let mut fresh = MagFreshness::default();
    let mut delay = DelayEstimator::new(DelayConfig::default());
    let mut last_t: Option<f64> = None;
    let mut reads = std::collections::BTreeSet::new();
    let mut ages = Vec::new();
    // The tilt of the last second: each field is levelled with the tilt at its own time.
    let mut tilts: std::collections::VecDeque<(f64, f64, f64)> = std::collections::VecDeque::new();
    for m in &stream {
        let dt = last_t.map_or(0.02, |t0| m.t_s - t0);
        last_t = Some(m.t_s);
        // Learned while GPS is good: the tilt is aided by its speed.
        tilt.update(
            dt,
            m.gyro,
            m.accel,
            Some(CentripetalAid {
                speed_m_s: truth.pose(m.i).speed,
            }),
        );
        let Some(att) = tilt.attitude() else {
            continue;
        };
        gyro.propagate(m.t_s, m.gyro, att.roll_rad, att.pitch_rad);
        if let Some(y) = gyro.integrated_yaw_rad() {
            delay.observe_reference(m.t_s, y);
        }
        tilts.push_back((m.t_s, att.roll_rad, att.pitch_rad));
        while tilts.front().is_some_and(|(t, _, _)| m.t_s - t > 1.0) {
            tilts.pop_front();
        }
        reads.insert((m.field_read_s * 1000.0).round() as i64);
        if fresh.classify(m.t_s, m.field) == MagSample::Fresh {
            ages.push(m.t_s - m.field_read_s);
            let sampled = delay.sample_time_s(m.t_s, 0.1);
            let (_, roll, pitch) = tilts
                .iter()
                .copied()
                .min_by(|a, b| (a.0 - sampled).abs().total_cmp(&(b.0 - sampled).abs()))
                .unwrap_or((m.t_s, att.roll_rad, att.pitch_rad));
            delay.observe_mag(m.t_s, magnetic_heading(m.field, roll, pitch));
        }
    }
    DelayRun {
        estimate: delay.estimate(),
        fresh: fresh.counters().fresh,
        reads: reads.len(),
        messages: stream.len(),
        repeat_fraction: fresh.repeat_fraction().unwrap_or(f64::NAN),
        rate_hz: fresh.rate_hz().unwrap_or(f64::NAN),
        true_age_s: ages.iter().sum::<f64>() / ages.len().max(1) as f64,
    }
}

#[test]
fn given_60_s_of_s_curves_when_the_compass_lags_100_ms_then_the_delay_is_found() {
    for (seed, amplitude, period) in [
        (30, 80.0, 5.0),
        (31, 50.0, 6.0),
        (32, 30.0, 8.0),
        (33, 60.0, 4.0),
    ] {
        let legs = [
            (5.0, Leg::Straight),
            (
                60.0,
                Leg::SCurves {
                    amplitude_deg_s: amplitude,
                    period_s: period,
                },
            ),
        ];
        let r = delay_run(seed, &legs, 0.1);
        eprintln!(
            "S-curves ±{amplitude}°/s / {period} s: {:?}; true age at first appearance {:.1} ms; {} fresh of {} reads, {} messages, {:.0} % repeats, compass {:.2} Hz",
            r.estimate,
            1000.0 * r.true_age_s,
            r.fresh,
            r.reads,
            r.messages,
            100.0 * r.repeat_fraction,
            r.rate_hz
        );
        let DelayEstimate::Estimated { delay_s, .. } = r.estimate else {
            panic!("no estimate: {:?}", r.estimate);
        };
        // The nominal delay, and the field's true age at its first appearance
        // (up to one RAW_IMU period more): what pairing needs.
        assert!((delay_s - 0.1).abs() <= 0.02, "{delay_s}");
        assert!(
            (delay_s - r.true_age_s).abs() <= 0.01,
            "{delay_s} vs {}",
            r.true_age_s
        );
        // Repeats dropped: one fresh sample per compass read (a read identical
        // to the one before, to the mG, is rare and also dropped).
        assert!(
            r.fresh as usize <= r.reads && r.fresh as usize + 3 >= r.reads,
            "{} vs {}",
            r.fresh,
            r.reads
        );
        assert!((r.repeat_fraction - 0.8).abs() < 0.01);
        assert!((r.rate_hz - 10.0).abs() < 0.2);
    }
}

#[test]
fn given_other_delays_when_turning_then_each_is_found() {
    for (seed, d) in [(40, 0.04), (41, 0.13), (42, 0.0), (43, 0.2)] {
        let legs = [
            (5.0, Leg::Straight),
            (
                60.0,
                Leg::SCurves {
                    amplitude_deg_s: 60.0,
                    period_s: 5.0,
                },
            ),
        ];
        let r = delay_run(seed, &legs, d);
        eprintln!(
            "delay {:.0} ms: {:?}, true age {:.1} ms",
            1000.0 * d,
            r.estimate,
            1000.0 * r.true_age_s
        );
        let DelayEstimate::Estimated { delay_s, .. } = r.estimate else {
            panic!("no estimate: {:?}", r.estimate);
        };
        assert!(
            (delay_s - r.true_age_s).abs() <= 0.015,
            "{delay_s} vs {}",
            r.true_age_s
        );
    }
}

#[test]
fn given_gentle_s_curves_when_the_lag_is_pointed_at_but_not_yet_sure_then_it_is_provisional_and_near(
) {
    let legs = [
        (5.0, Leg::Straight),
        (
            20.0,
            Leg::SCurves {
                amplitude_deg_s: 15.0,
                period_s: 6.0,
            },
        ),
    ];
    let r = delay_run(60, &legs, 0.1);
    eprintln!(
        "20 s of gentle S-curves: {:?}, true age {:.1} ms",
        r.estimate,
        1000.0 * r.true_age_s
    );
    let DelayEstimate::Provisional {
        delay_s, sigma_s, ..
    } = r.estimate
    else {
        panic!("not provisional: {:?}", r.estimate);
    };
    assert!((0.01..=0.02).contains(&sigma_s), "{sigma_s}");
    assert!(
        (delay_s - r.true_age_s).abs() <= 2.0 * sigma_s,
        "{delay_s} vs {}",
        r.true_age_s
    );
}

#[test]
fn given_only_straight_driving_or_a_steady_turn_when_estimating_then_the_delay_is_unknown() {
    let straight = delay_run(50, &[(120.0, Leg::Straight)], 0.1);
    eprintln!("straight: {:?}", straight.estimate);
    assert!(matches!(
        straight.estimate,
        DelayEstimate::Unknown(Unknown::NotEnoughTurning { .. })
    ));
    let steady = delay_run(
        51,
        &[
            (5.0, Leg::Straight),
            (120.0, Leg::Turn { rate_deg_s: 30.0 }),
        ],
        0.1,
    );
    eprintln!("steady turn: {:?}", steady.estimate);
    assert!(
        matches!(steady.estimate, DelayEstimate::Unknown(_)),
        "{:?}",
        steady.estimate
    );
}
