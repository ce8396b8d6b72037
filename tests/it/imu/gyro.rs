//! The gyro-carried yaw: a bias learned with GPS, carried through an outage.

use super::*;

/// The error of the reference the autopilot gives while GPS is good: about a
/// degree, depending on the heading (its compass), plus noise.
fn reference_error(yaw: f64, rng: &mut Rng) -> f64 {
    deg(0.8) * (yaw + 0.4).sin() + deg(0.3) * (2.0 * yaw).cos() + deg(0.2) * rng.normal()
}

struct GyroOutage {
    within_2sigma: usize,
    points: usize,
    bias_error_deg_s: f64,
    bias_sigma_deg_s: f64,
    scale_error: f64,
    end_error_deg: f64,
    end_sigma_deg: f64,
    rms_deg: f64,
}

fn gyro_outage(seed: u64, imu_hz: f64) -> GyroOutage {
    let legs = [
        (20.0, Leg::Straight),
        (
            120.0,
            Leg::SCurves {
                amplitude_deg_s: 80.0,
                period_s: 5.0,
            },
        ),
        (40.0, Leg::Turn { rate_deg_s: 30.0 }),
        (
            60.0,
            Leg::SCurves {
                amplitude_deg_s: 40.0,
                period_s: 9.0,
            },
        ),
        (60.0, Leg::Turn { rate_deg_s: -25.0 }),
        // The outage: S-curves, a loop and straight.
        (
            50.0,
            Leg::SCurves {
                amplitude_deg_s: 60.0,
                period_s: 7.0,
            },
        ),
        (30.0, Leg::Turn { rate_deg_s: 40.0 }),
        (45.0, Leg::Straight),
    ];
    let outage_start = 300.0;
    let outage_end = 420.0;
    let truth = Truth::new(&legs);
    let mut imu = Imu::new(seed);
    let stream = raw_imu_stream(&truth, &mut imu, imu_hz, 0.1, seed);
    let mut rng = Rng::new(seed ^ 0xABCD);
    let mut tilt = TiltFilter::default();
    let mut gyro = GyroYaw::default();
    let mut anchor: Option<YawAt> = None;
    let mut last_t: Option<f64> = None;
    let mut next_check = outage_start + 1.0;
    let (mut within, mut points, mut errors) = (0, 0, Vec::new());
    let mut end = (0.0, 0.0);
    for m in &stream {
        let dt = last_t.map_or(1.0 / imu_hz, |t0| m.t_s - t0);
        last_t = Some(m.t_s);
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
        let yaw_true = truth.pose(m.i).yaw;
        if m.t_s < outage_start {
            // ATTITUDE at 10 Hz while GPS is good.
            if m.i % 100 < 20 {
                gyro.observe_reference(
                    m.t_s,
                    angle::wrap_pi(yaw_true + reference_error(yaw_true, &mut rng)),
                    deg(1.0).powi(2),
                );
            }
            continue;
        }
        // At the outage the core's heading is the truth to within a degree.
        let a = *anchor.get_or_insert(YawAt {
            t_s: m.t_s,
            yaw_rad: angle::wrap_pi(yaw_true + deg(0.5) * rng.normal()),
            variance_rad2: deg(0.5).powi(2),
        });
        if m.t_s >= next_check && m.t_s <= outage_end {
            next_check += 1.0;
            let Some(now) = gyro.carry(a, m.t_s) else {
                continue;
            };
            let e = angle::diff(now.yaw_rad, yaw_true);
            points += 1;
            within += usize::from(e.abs() <= 2.0 * now.variance_rad2.sqrt());
            errors.push(e.to_degrees());
            end = (e.to_degrees(), now.variance_rad2.sqrt().to_degrees());
        }
    }
    GyroOutage {
        within_2sigma: within,
        points,
        bias_error_deg_s: (gyro.bias_rad_s() - imu.gyro_bias[2]).to_degrees(),
        bias_sigma_deg_s: gyro.bias_variance().sqrt().to_degrees(),
        scale_error: gyro.scale_error() - imu.gyro_scale_z,
        end_error_deg: end.0,
        end_sigma_deg: end.1,
        rms_deg: rms(&errors),
    }
}

#[test]
fn given_a_bias_learned_with_gps_when_carrying_yaw_through_a_120_s_outage_then_its_sigma_holds() {
    let (mut within, mut points) = (0, 0);
    let mut bias_errors = Vec::new();
    for seed in 10..22u64 {
        let hz = if seed % 3 == 0 { 25.0 } else { 50.0 };
        let o = gyro_outage(seed, hz);
        eprintln!(
            "seed {seed} {hz} Hz: bias off {:+.4}°/s (σ {:.4}), scale off {:+.4} %, outage {:.2}° RMS, end {:+.2}° (σ {:.2}°), {}/{} within 2σ",
            o.bias_error_deg_s,
            o.bias_sigma_deg_s,
            100.0 * o.scale_error,
            o.rms_deg,
            o.end_error_deg,
            o.end_sigma_deg,
            o.within_2sigma,
            o.points
        );
        within += o.within_2sigma;
        points += o.points;
        bias_errors.push(o.bias_error_deg_s);
        assert!(o.points >= 115);
        // A 0.3°/s bias (1σ) learned to about a hundredth of a degree per second, within its σ.
        assert!(
            o.bias_error_deg_s.abs() < 0.02 && o.bias_error_deg_s.abs() < 3.0 * o.bias_sigma_deg_s
        );
    }
    let fraction = within as f64 / points as f64;
    eprintln!(
        "within 2σ: {:.1} % of {points}; bias error RMS {:.4}°/s",
        100.0 * fraction,
        rms(&bias_errors)
    );
    assert!(fraction >= 0.93, "{fraction}");
}
