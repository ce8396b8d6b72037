//! Given/when/then tests of the EKF3 model against the figures measured on
//! ArduPilot SITL. Each drives the model with a small seeded course: S-curves
//! on a slowly turning base heading (so every heading is visited), a compass
//! whose error has a constant, a first and a second heading harmonic, and a
//! gyro with a bias random walk.

use super::*;
use crate::estimator::angle::{diff, wrap_pi};
use crate::estimator::rng::SplitMix64;

mod external_nav;

const DT: f64 = 0.02;

fn deg(d: f64) -> f64 {
    d * DEG
}

/// A ground course: yaw rate `drift + amp · sin(2π t / period)`.
#[derive(Debug, Clone, Copy)]
struct Course {
    speed_m_s: f64,
    amp_rad_s: f64,
    period_s: f64,
    drift_rad_s: f64,
}

/// S-curves and loops, turn rates up to 87°/s.
const HARD: Course = Course {
    speed_m_s: 3.0,
    amp_rad_s: 87.0 * DEG,
    period_s: 6.0,
    drift_rad_s: 6.0 * DEG,
};

/// Slow S-curves and steady turns, ≤ 20°/s.
const GENTLE: Course = Course {
    speed_m_s: 3.0,
    amp_rad_s: 16.0 * DEG,
    period_s: 24.0,
    drift_rad_s: 4.0 * DEG,
};

/// Level, no turning: for the step responses.
const STILL: Course = Course {
    speed_m_s: 0.0,
    amp_rad_s: 0.0,
    period_s: 10.0,
    drift_rad_s: 0.0,
};

impl Course {
    fn yaw_rate(&self, t: f64) -> f64 {
        self.drift_rad_s + self.amp_rad_s * (std::f64::consts::TAU * t / self.period_s).sin()
    }

    fn yaw(&self, t: f64) -> f64 {
        let w = std::f64::consts::TAU / self.period_s;
        wrap_pi(0.3 + self.drift_rad_s * t + self.amp_rad_s / w * (1.0 - (w * t).cos()))
    }
}

/// Compass error `c0 + a1 sin(ψ + φ1) + a2 sin(2ψ + φ2)` plus white noise:
/// 9.6° RMS, 19° peak, 2.8° RMS of it in the second harmonic.
#[derive(Debug, Clone, Copy)]
struct Compass {
    c0: f64,
    a1: f64,
    a2: f64,
    noise: f64,
}

const COMPASS_10: Compass = Compass {
    c0: 2.0 * DEG,
    a1: 13.0 * DEG,
    a2: 4.0 * DEG,
    noise: 0.3 * DEG,
};

impl Compass {
    fn error(&self, yaw: f64) -> f64 {
        self.c0 + self.a1 * (yaw + 0.7).sin() + self.a2 * (2.0 * yaw - 1.1).sin()
    }
}

/// Running RMS / max / mean of an error, degrees.
#[derive(Debug, Default, Clone, Copy)]
struct Stats {
    n: u64,
    sum: f64,
    sum_abs: f64,
    sum2: f64,
    max: f64,
}

impl Stats {
    fn add(&mut self, e_rad: f64) {
        let e = e_rad.to_degrees();
        self.n += 1;
        self.sum += e;
        self.sum_abs += e.abs();
        self.sum2 += e * e;
        self.max = self.max.max(e.abs());
    }
    fn rms(&self) -> f64 {
        (self.sum2 / self.n.max(1) as f64).sqrt()
    }
    fn mean_abs(&self) -> f64 {
        self.sum_abs / self.n.max(1) as f64
    }
}

/// The course, the sensors and the model, stepped at 50 Hz; the compass at
/// 10 Hz.
struct Sim {
    ekf: Ekf3Yaw,
    gyro: GyroBias,
    course: Course,
    compass: Compass,
    rng: SplitMix64,
    t: f64,
    k: u64,
    gps: bool,
}

impl Sim {
    fn new(params: Ekf3Params, course: Course, seed: u64) -> Sim {
        Sim {
            ekf: Ekf3Yaw::new(params, seed),
            gyro: GyroBias::new(deg(0.3), GyroBias::SITL_WALK_RAD_S_SQRT_S, seed ^ 0x5eed),
            course,
            compass: COMPASS_10,
            rng: SplitMix64::new(seed ^ 0xc0),
            t: 0.0,
            k: 0,
            gps: true,
        }
    }

    fn true_yaw(&self) -> f64 {
        self.course.yaw(self.t)
    }

    fn step(&mut self) -> Attitude {
        self.t += DT;
        self.k += 1;
        let c = self.course;
        let rate = c.yaw_rate(self.t);
        let yaw = c.yaw(self.t);
        let bias = self.gyro.step(DT);
        let rates = [0.0, 0.0, rate];
        let compass = (self.k % 5 == 0).then(|| {
            wrap_pi(yaw + self.compass.error(yaw) + self.compass.noise * self.rng.normal())
        });
        let input = StepInput {
            t_s: self.t,
            true_roll_rad: 0.0,
            true_pitch_rad: 0.0,
            true_yaw_rad: yaw,
            true_body_rates_rad_s: rates,
            gyro_rad_s: [rates[0] + bias[0], rates[1] + bias[1], rates[2] + bias[2]],
            compass_yaw_rad: compass,
            gps_healthy: self.gps,
            horizontal_accel_m_s2: c.speed_m_s * rate.abs(),
        };
        self.ekf.step(&input)
    }

    fn vpe(&mut self, yaw: f64, cov: Option<[f64; 21]>) -> VpeOutcome {
        self.ekf.on_vpe(&Vpe {
            t_s: self.t,
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: yaw,
            covariance: cov,
        })
    }

    /// Runs for `seconds`; `send` gives the VPE yaw (None: nothing) at
    /// 10 Hz from the true yaw and the time; `each` sees the yaw error.
    fn run(
        &mut self,
        seconds: f64,
        mut send: impl FnMut(f64, f64) -> Option<f64>,
        mut each: impl FnMut(f64, f64, &Attitude),
    ) {
        let n = (seconds / DT).round() as u64;
        for _ in 0..n {
            if self.k % 5 == 0 {
                if let Some(y) = send(self.true_yaw(), self.t) {
                    self.vpe(y, None);
                }
            }
            let a = self.step();
            each(self.t, diff(a.yaw_rad, self.true_yaw()), &a);
        }
    }

    fn drive(&mut self, seconds: f64) {
        self.run(seconds, |_, _| None, |_, _, _| {});
    }

    fn yaw_stats(&mut self, seconds: f64) -> Stats {
        let mut s = Stats::default();
        self.run(seconds, |_, _| None, |_, e, _| s.add(e));
        s
    }
}

fn truth_vpe(yaw: f64, _t: f64) -> Option<f64> {
    Some(yaw)
}

/// Arms with a VPE stream going (VisOdom healthy), then waits past the
/// rover's 5 s until it counts as flying.
fn arm_and_fly(sim: &mut Sim) {
    sim.run(1.0, truth_vpe, |_, _, _| {});
    assert_eq!(sim.ekf.on_arm_request(), Ok(()));
    sim.run(6.0, truth_vpe, |_, _, _| {});
    assert!(sim.ekf.status().in_flight);
}

// ---------- set 1 with GPS: the compass's error, less what GPS observes ----------

#[test]
fn given_hard_s_curves_with_gps_when_driving_10_min_then_yaw_is_about_1_2_deg_rms_off() {
    let mut rms = Vec::new();
    for seed in 1..=4 {
        let mut sim = Sim::new(Ekf3Params::rover(), HARD, seed);
        sim.drive(300.0);
        let s = sim.yaw_stats(300.0);
        rms.push(s.rms());
        assert!(s.max < 5.0, "seed {seed}: max {:.2}", s.max);
    }
    let mean = rms.iter().sum::<f64>() / rms.len() as f64;
    eprintln!("hard, GPS, last 5 min: RMS per seed {rms:.2?}, mean {mean:.2} (SITL 1.14–1.36)");
    assert!((1.0..=1.5).contains(&mean), "mean RMS {mean:.2}");
}

#[test]
fn given_gentle_driving_with_gps_when_driving_10_min_then_yaw_keeps_most_of_the_compass_error() {
    let mut sim = Sim::new(Ekf3Params::rover(), GENTLE, 3);
    sim.drive(300.0);
    let s = sim.yaw_stats(300.0);
    eprintln!(
        "gentle, GPS, last 5 min: {:.2} RMS / {:.2} max (SITL 6.5 / 10.5)",
        s.rms(),
        s.max
    );
    assert!((5.0..=8.0).contains(&s.rms()), "RMS {:.2}", s.rms());
    assert!((8.0..=13.5).contains(&s.max), "max {:.2}", s.max);
}

#[test]
fn given_learned_biases_when_gps_is_lost_on_set_1_then_yaw_follows_the_corrected_compass() {
    let mut rover = Vec::new();
    let mut copter = Vec::new();
    for seed in 1..=3 {
        for (params, out) in [
            (Ekf3Params::rover(), &mut rover),
            (Ekf3Params::copter(), &mut copter),
        ] {
            let mut sim = Sim::new(params, HARD, seed);
            sim.drive(600.0);
            sim.gps = false;
            let s = sim.yaw_stats(120.0);
            assert!(!sim.ekf.status().gps_aided);
            out.push(s.rms());
        }
    }
    let m = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "outage on set 1: rover {rover:.2?} (SITL 3.05), copter {copter:.2?} (SITL 1.21); compass {:.1} RMS",
        compass_rms()
    );
    assert!((2.2..=3.8).contains(&m(&rover)), "rover {:.2}", m(&rover));
    assert!(
        (0.6..=1.8).contains(&m(&copter)),
        "copter {:.2}",
        m(&copter)
    );
}

fn compass_rms() -> f64 {
    let mut s = Stats::default();
    for i in 0..3600 {
        s.add(COMPASS_10.error(deg(i as f64 / 10.0)));
    }
    s.rms()
}

// ---------- roll and pitch ----------

fn max_tilt_error(params: Ekf3Params, seed: u64, gps: bool) -> f64 {
    let mut sim = Sim::new(params, HARD, seed);
    sim.drive(120.0);
    sim.gps = gps;
    let mut m: f64 = 0.0;
    sim.run(
        120.0,
        |_, _| None,
        |_, _, a| {
            m = m.max(a.roll_rad.abs()).max(a.pitch_rad.abs());
        },
    );
    m.to_degrees()
}

#[test]
fn given_no_velocity_source_when_120_s_pass_then_roll_and_pitch_wander_by_degrees() {
    let with: Vec<f64> = (1..=4)
        .map(|s| max_tilt_error(Ekf3Params::rover(), s, true))
        .collect();
    let rover: Vec<f64> = (1..=4)
        .map(|s| max_tilt_error(Ekf3Params::rover(), s, false))
        .collect();
    let copter: Vec<f64> = (1..=4)
        .map(|s| max_tilt_error(Ekf3Params::copter(), s, false))
        .collect();
    eprintln!(
        "max tilt error: GPS {with:.2?} (0.15), rover {rover:.2?} (4.4), copter {copter:.2?} (3.1)"
    );
    assert!(with.iter().all(|&m| m < 0.25));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        (3.0..=6.0).contains(&mean(&rover)),
        "rover {:.2}",
        mean(&rover)
    );
    assert!(
        (2.0..=4.5).contains(&mean(&copter)),
        "copter {:.2}",
        mean(&copter)
    );
}

// ---------- robustness ----------

#[test]
fn given_garbage_inputs_when_stepping_then_nothing_panics_and_the_output_stays_finite() {
    let mut rng = SplitMix64::new(99);
    let pick = |rng: &mut SplitMix64| -> f64 {
        match rng.next_u64() % 8 {
            0 => f64::NAN,
            1 => f64::INFINITY,
            2 => f64::NEG_INFINITY,
            3 => 1e300,
            4 => -1e-300,
            _ => rng.uniform(-10.0, 10.0),
        }
    };
    let mut params = Ekf3Params::rover();
    params.viso_yaw_m_nse = f64::NAN;
    params.tuning.observability_tau_s = -1.0;
    params.tuning.unaided_tilt_tau_s = f64::INFINITY;
    let mut ekf = Ekf3Yaw::new(params, 5);
    let mut t = 0.0;
    for i in 0..20_000 {
        t += match i % 97 {
            0 => -1.0,
            1 => 0.0,
            2 => 1e6,
            _ => 0.02,
        };
        let input = StepInput {
            t_s: if i % 211 == 0 { f64::NAN } else { t },
            true_roll_rad: pick(&mut rng),
            true_pitch_rad: pick(&mut rng),
            true_yaw_rad: pick(&mut rng),
            true_body_rates_rad_s: [pick(&mut rng), pick(&mut rng), pick(&mut rng)],
            gyro_rad_s: [pick(&mut rng), pick(&mut rng), pick(&mut rng)],
            compass_yaw_rad: (i % 3 == 0).then(|| pick(&mut rng)),
            gps_healthy: i % 2 == 0,
            horizontal_accel_m_s2: pick(&mut rng),
        };
        let a = ekf.step(&input);
        assert!(a.yaw_rad.is_finite() && a.roll_rad.is_finite() && a.pitch_rad.is_finite());
        assert!(a.rollspeed_rad_s.is_finite() && a.yawspeed_rad_s.is_finite());
        if i % 4 == 0 {
            let mut cov = [0.0; 21];
            for c in &mut cov {
                *c = pick(&mut rng);
            }
            ekf.on_vpe(&Vpe {
                t_s: if i % 8 == 0 { pick(&mut rng) } else { t },
                x_m: pick(&mut rng),
                y_m: pick(&mut rng),
                z_m: pick(&mut rng),
                roll_rad: pick(&mut rng),
                pitch_rad: pick(&mut rng),
                yaw_rad: pick(&mut rng),
                covariance: (i % 3 != 0).then_some(cov),
            });
        }
        if i % 500 == 0 {
            ekf.on_set_source_set((rng.next_u64() % 5) as f32);
            let _ = ekf.on_arm_request();
        }
        let st = ekf.status();
        assert!(st.yaw_variance_rad2.is_finite() && st.yaw_variance_rad2 > 0.0);
        assert!(st.gyro_bias_estimate_rad_s.is_finite());
        assert!((0.0..1.0).contains(&st.observability));
    }
    assert!(ekf.status().bad_steps > 0 && ekf.status().long_gaps > 0);
}

#[test]
fn given_the_same_seed_when_run_twice_then_the_attitude_is_identical() {
    let run = || {
        let mut sim = Sim::new(Ekf3Params::rover(), HARD, 11);
        let mut out = Vec::new();
        sim.run(30.0, |_, _| None, |_, _, a| out.push(a.yaw_rad));
        sim.ekf.on_set_source_set(2.0);
        sim.run(30.0, truth_vpe, |_, _, a| out.push(a.yaw_rad));
        out
    };
    assert_eq!(run(), run());
}

/// Prints the step response and the gate figures for a grid of the two
/// process noises (noise-free course and sensors). Run by hand:
/// `cargo test --release calibrate -- --ignored --nocapture`.
#[test]
#[ignore]
fn calibrate_external_yaw_filter() {
    for qa in [1e-5, 1.5e-5, 2e-5, 3e-5] {
        for qb in [1e-8, 2e-8, 3e-8, 5e-8] {
            let run = |nse: f64| {
                let mut p = Ekf3Params::rover();
                p.viso_yaw_m_nse = nse;
                p.tuning.yaw_process_var_rate = qa;
                p.tuning.bias_process_var_rate = qb;
                let mut sim = Sim::new(p, STILL, 1);
                sim.compass = Compass {
                    c0: 0.0,
                    a1: 0.0,
                    a2: 0.0,
                    noise: 0.0,
                };
                sim.gyro = GyroBias::new(0.0, 0.0, 1);
                sim.drive(120.0);
                sim.gps = false;
                sim.ekf.on_set_source_set(2.0);
                arm_and_fly(&mut sim);
                sim.run(60.0, truth_vpe, |_, _, _| {});
                let sd = sim.ekf.status().yaw_variance_rad2.sqrt().to_degrees();
                let t0 = sim.t;
                let (mut t63, mut t2, mut peak, mut acc) = (f64::NAN, 0.0, 0.0_f64, f64::NAN);
                let n = (90.0 / DT) as u64;
                for _ in 0..n {
                    if sim.k % 5 == 0 {
                        let y = wrap_pi(sim.true_yaw() + deg(20.0));
                        if sim.vpe(y, None) == VpeOutcome::Fused && acc.is_nan() {
                            acc = sim.t - t0;
                        }
                    }
                    let a = sim.step();
                    let e = diff(a.yaw_rad, sim.true_yaw());
                    if t63.is_nan() && e >= 0.632 * deg(20.0) {
                        t63 = sim.t - t0;
                    }
                    if t2 == 0.0 && (e - deg(20.0)).abs() <= deg(2.0) {
                        t2 = sim.t - t0;
                    }
                    peak = peak.max(e - deg(20.0));
                }
                (t63, t2, peak.to_degrees(), acc, sd)
            };
            let a = run(0.2);
            let b = run(0.05);
            eprintln!(
                "qa {qa:.0e} qb {qb:.0e}: 0.2 t63 {:.1} t2 {:.1} over {:.2} sd {:.2} | 0.05 accept {:.1} t63 {:.1} sd {:.2}",
                a.0, a.1, a.2, a.4, b.3, b.0, b.4
            );
        }
    }
}
