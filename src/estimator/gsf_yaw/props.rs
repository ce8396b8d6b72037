use super::*;
use proptest::prelude::*;

fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => -20.0..20.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
        1 => -1e12..1e12f64,
    ]
}

#[derive(Debug, Clone)]
enum Input {
    Imu {
        dt_s: f64,
        gyro: [f64; 3],
        force: [f64; 3],
        roll: f64,
        pitch: f64,
    },
    Gps {
        vel: [f64; 2],
        accuracy: f64,
    },
    Reset,
}

fn input() -> impl Strategy<Value = Input> {
    let dt = prop_oneof![8 => 0.005..0.3f64, 1 => value(), 1 => 0.3..5.0f64];
    prop_oneof![
        10 => (dt, [value(), value(), value()], [value(), value(), value()], value(), value())
            .prop_map(|(dt_s, gyro, force, roll, pitch)| Input::Imu { dt_s, gyro, force, roll, pitch }),
        3 => ([value(), value()], value()).prop_map(|(vel, accuracy)| Input::Gps { vel, accuracy }),
        1 => Just(Input::Reset),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn any_input_sequence_keeps_the_estimate_finite_and_the_covariances_positive(
        inputs in prop::collection::vec(input(), 1..300)
    ) {
        let mut gsf = GsfYaw::default();
        for input in inputs {
            match input {
                Input::Imu { dt_s, gyro, force, roll, pitch } => gsf.predict(dt_s, gyro, force, roll, pitch),
                Input::Gps { vel, accuracy } => gsf.fuse_velocity(vel, accuracy),
                Input::Reset => gsf.reset(),
            }
            if let Some(e) = gsf.estimate() {
                prop_assert!(e.yaw_rad > -std::f64::consts::PI && e.yaw_rad <= std::f64::consts::PI);
                prop_assert!(e.variance_rad2.is_finite() && e.variance_rad2 > 0.0);
            }
            if let Some(models) = gsf.models.as_ref() {
                let total: f64 = models.iter().map(|m| m.weight).sum();
                prop_assert!((total - 1.0).abs() < 1e-9);
                for m in models {
                    prop_assert!(m.x.iter().all(|v| v.is_finite()));
                    prop_assert!(m.p.iter().all(|v| v.is_finite()));
                    prop_assert!((m.p - m.p.transpose()).abs().max() <= 1e-9 * m.p.abs().max().max(1.0));
                    prop_assert!((0..STATE_COUNT).all(|i| m.p[(i, i)] > 0.0));
                }
            }
        }
    }
}
