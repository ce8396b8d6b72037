//! The training and the prediction step of each compensator model, ns per
//! sample: a tumbling vehicle (roll ±17°, pitch ±11°, turning 0.3 rad/s) with
//! hard and soft iron and a current, 50 Hz; each model is trained on 20 000
//! samples first so that it is measured converged, then timed on the next
//! ones in turn.

use criterion::{criterion_group, criterion_main, Criterion};
use magbridge::config::{CompensatorConfig, ModelKind};
use magbridge::estimator::compensator::{build, CompInput};
use magbridge::estimator::{angle, heading};

const NED: [f64; 3] = [240.0, 50.0, -520.0];

fn samples(n: usize) -> Vec<(CompInput, f64)> {
    (0..n)
        .map(|k| {
            let t = k as f64 * 0.02;
            let yaw = angle::wrap_pi(0.3 * t);
            let (roll, pitch) = (0.3 * (0.7 * t).sin(), 0.2 * (0.4 * t).cos());
            let b = heading::ned_to_body(NED, roll, pitch, yaw);
            let m = [b[0] * 1.05 + 60.0, b[1] * 0.96 - 40.0, b[2] + 20.0];
            let decl = NED[1].atan2(NED[0]);
            let x = CompInput {
                t_s: t,
                raw_heading_rad: angle::wrap_pi(heading::magnetic_heading(m, roll, pitch) + decl),
                roll_rad: roll,
                pitch_rad: pitch,
                field_body_mgauss: m,
                current_a: Some(10.0),
                declination_rad: decl,
                earth_field_ned_mgauss: Some(NED),
            };
            (x, yaw)
        })
        .collect()
}

fn bench_models(c: &mut Criterion) {
    let warm = 20_000;
    let inputs = samples(warm + 100_000);
    let mut g = c.benchmark_group("model");
    for &kind in ModelKind::ALL {
        let cfg = CompensatorConfig {
            model: kind,
            ..CompensatorConfig::default()
        };
        let mut model = build(&cfg);
        for (x, r) in &inputs[..warm] {
            model.train(x, *r);
        }
        let name = model.name();
        let timed = &inputs[warm..];
        let mut k = 0;
        g.bench_function(format!("{name}/predict"), |b| {
            b.iter(|| {
                k = (k + 1) % timed.len();
                model.predict(&timed[k].0)
            })
        });
        let mut k = 0;
        g.bench_function(format!("{name}/train"), |b| {
            b.iter(|| {
                k = (k + 1) % timed.len();
                let (x, r) = &timed[k];
                model.train(x, *r)
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_models);
criterion_main!(benches);
