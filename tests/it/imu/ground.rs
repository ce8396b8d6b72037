//! The ground estimator's tilt through a GPS outage: S-curves, a shaken and
//! biased IMU ahead of the axle, a changing grade.

use super::*;

/// One sample of a ground run: the tilt errors (degrees), σ, and the speed.
struct GroundPoint {
    t_s: f64,
    roll_err_deg: f64,
    pitch_err_deg: f64,
    sigma_deg: f64,
    speed_err_m_s: f64,
    speed_sigma_m_s: f64,
    still: bool,
    truth_speed_m_s: f64,
}

struct GroundRun {
    points: Vec<GroundPoint>,
    steps: std::collections::BTreeMap<String, u64>,
    counters: String,
    biases: String,
}

/// A ground vehicle with GPS speed (5 Hz, 0.1 s late, 0.05 m/s noise,
/// reported as 0.15 m/s) until `gps_until_s`, none after.
fn ground_run(
    seed: u64,
    imu_hz: f64,
    legs: &[(f64, Leg)],
    drive: Drive,
    gps_until_s: f64,
    mut imu: Imu,
) -> GroundRun {
    let truth = Truth::with(legs, drive);
    let stream = raw_imu_stream(&truth, &mut imu, imu_hz, 0.1, seed);
    let mut rng = Rng::new(seed ^ 0x6F5);
    let mut filter = TiltFilter::new(TiltConfig::ground());
    let mut last_t: Option<f64> = None;
    let mut gps: Option<f64> = None;
    let mut next_gps_ms = 200usize;
    let mut points = Vec::new();
    let mut steps = std::collections::BTreeMap::new();
    for m in &stream {
        let dt = last_t.map_or(1.0 / imu_hz, |t0| m.t_s - t0);
        last_t = Some(m.t_s);
        while next_gps_ms <= m.i {
            let late = truth.pose(next_gps_ms - 100);
            gps = Some((late.speed * late.pitch.cos() + 0.05 * rng.normal()).abs());
            next_gps_ms += 200;
        }
        let aid = match gps {
            Some(v) if m.t_s < gps_until_s => SpeedAid::Known {
                speed_m_s: v,
                sigma_m_s: 0.15,
            },
            _ => SpeedAid::Unknown,
        };
        let step = filter.update(dt, m.gyro, m.accel, aid);
        *steps.entry(format!("{step:?}")).or_insert(0) += 1;
        let (Some(est), Some(sp)) = (filter.attitude(), filter.speed()) else {
            continue;
        };
        let p = truth.pose(m.i);
        points.push(GroundPoint {
            t_s: m.t_s,
            roll_err_deg: angle::diff(est.roll_rad, p.roll).to_degrees(),
            pitch_err_deg: (est.pitch_rad - p.pitch).to_degrees(),
            sigma_deg: est.variance_rad2.sqrt().to_degrees(),
            speed_err_m_s: sp.speed_m_s - p.speed,
            speed_sigma_m_s: sp.variance_m2_s2.sqrt(),
            still: sp.still,
            truth_speed_m_s: p.speed,
        });
    }
    let (br, [bax, bay]) = filter.ground_biases().unwrap_or((f64::NAN, [f64::NAN; 2]));
    let b = filter.bias_rad_s().unwrap_or([f64::NAN; 2]);
    let biases = format!(
        "gyro bias error p {:+.4} q {:+.4} r {:+.4} °/s, accel bias x {:+.3} (true {:+.3}) y {:+.3} (true {:+.3}) m/s²",
        (b[0] - imu.gyro_bias[0]).to_degrees(),
        (b[1] - imu.gyro_bias[1]).to_degrees(),
        (br - imu.gyro_bias[2]).to_degrees(),
        bax,
        imu.accel_bias[0],
        bay,
        imu.accel_bias[1]
    );
    let biases = format!(
        "{biases}, lever arm {:+.3} (true {:+.3}) m",
        filter.lever_arm_m().unwrap_or(f64::NAN),
        imu.lever_arm_m
    );
    GroundRun {
        points,
        steps,
        counters: format!("{:?}", filter.counters()),
        biases,
    }
}

struct Window {
    rms_deg: f64,
    max_deg: f64,
    within_2sigma: f64,
    sigma_median_deg: f64,
    speed_rms_m_s: f64,
    speed_within_2sigma: f64,
    n: usize,
}

fn window(points: &[GroundPoint], from_s: f64, to_s: f64) -> Window {
    let w: Vec<&GroundPoint> = points
        .iter()
        .filter(|p| p.t_s >= from_s && p.t_s < to_s)
        .collect();
    let worst: Vec<f64> = w
        .iter()
        .map(|p| p.roll_err_deg.abs().max(p.pitch_err_deg.abs()))
        .collect();
    let n = w.len().max(1) as f64;
    Window {
        rms_deg: rms(&worst),
        max_deg: worst.iter().fold(0.0f64, |m, v| m.max(*v)),
        within_2sigma: w
            .iter()
            .filter(|p| p.roll_err_deg.abs().max(p.pitch_err_deg.abs()) <= 2.0 * p.sigma_deg)
            .count() as f64
            / n,
        sigma_median_deg: median(&w.iter().map(|p| p.sigma_deg).collect::<Vec<_>>()),
        speed_rms_m_s: rms(&w.iter().map(|p| p.speed_err_m_s).collect::<Vec<_>>()),
        speed_within_2sigma: w
            .iter()
            .filter(|p| p.speed_err_m_s.abs() <= 2.0 * p.speed_sigma_m_s)
            .count() as f64
            / n,
        n: w.len(),
    }
}

fn describe(label: &str, w: &Window) -> String {
    format!(
        "{label}: tilt {:.3}° RMS, {:.3}° max, σ median {:.3}°, {:.1} % within 2σ; speed {:.3} m/s RMS, {:.1} % within 2σ ({} samples)",
        w.rms_deg, w.max_deg, w.sigma_median_deg, 100.0 * w.within_2sigma, w.speed_rms_m_s, 100.0 * w.speed_within_2sigma, w.n
    )
}

/// 300 s of S-curves and loops to 80°/s at 2–10 m/s with GPS speed, then a
/// 120 s outage of the same, then a minute parked: flat ground, as in SITL.
fn sitl_like_course() -> Vec<(f64, Leg)> {
    let s = |a: f64, p: f64| Leg::SCurves {
        amplitude_deg_s: a,
        period_s: p,
    };
    let turn = |r: f64| Leg::Turn { rate_deg_s: r };
    vec![
        (20.0, Leg::Straight),
        (60.0, s(80.0, 5.0)),
        (30.0, turn(40.0)),
        (60.0, s(50.0, 8.0)),
        (20.0, Leg::Straight),
        (20.0, turn(-60.0)),
        (50.0, s(30.0, 10.0)),
        (10.0, turn(80.0)),
        (30.0, s(60.0, 6.0)),
        // The outage.
        (40.0, s(60.0, 7.0)),
        (20.0, turn(-35.0)),
        (15.0, Leg::Straight),
        (30.0, s(80.0, 5.0)),
        (15.0, turn(25.0)),
        (60.0, Leg::Park),
    ]
}

fn sitl_like_drive() -> Drive {
    Drive {
        max_speed_m_s: 10.0,
        speed_wave_m_s: 6.0,
        speed_wave_period_s: 70.0,
        grade: Grade::Flat,
    }
}

#[test]
fn given_gps_speed_then_a_120_s_outage_of_s_curves_when_ground_then_tilt_holds_and_its_sigma_is_honest(
) {
    let (mut within, mut n, mut all) = (0.0, 0usize, Vec::new());
    for (seed, hz) in [(60, 50.0), (61, 25.0), (62, 50.0), (63, 50.0)] {
        let r = ground_run(
            seed,
            hz,
            &sitl_like_course(),
            sitl_like_drive(),
            300.0,
            Imu::new(seed),
        );
        let gps = window(&r.points, 30.0, 300.0);
        let out = window(&r.points, 300.0, 420.0);
        let park = window(&r.points, 430.0, 480.0);
        eprintln!(
            "seed {seed} {hz} Hz\n  {}\n  {}\n  {}\n  {} | {:?} {}",
            describe("GPS", &gps),
            describe("outage", &out),
            describe("parked", &park),
            r.biases,
            r.steps,
            r.counters
        );
        let speeds: Vec<f64> = r
            .points
            .iter()
            .filter(|p| p.t_s < 420.0)
            .map(|p| p.truth_speed_m_s)
            .collect();
        eprintln!(
            "  truth speed {:.1}..{:.1} m/s",
            speeds.iter().copied().fold(f64::INFINITY, f64::min),
            speeds.iter().copied().fold(0.0, f64::max)
        );
        within += out.within_2sigma * out.n as f64;
        n += out.n;
        all.push(out.rms_deg);
        assert!(out.rms_deg <= 0.5, "outage {}", out.rms_deg);
        assert!(out.within_2sigma >= 0.9, "{}", out.within_2sigma);
        // Parked: level, confident, and known to be parked.
        assert!(
            park.max_deg < 0.3 && park.sigma_median_deg < 0.3,
            "{}",
            describe("parked", &park)
        );
        let parked: Vec<&GroundPoint> = r.points.iter().filter(|p| p.t_s >= 430.0).collect();
        assert!(parked
            .iter()
            .all(|p| p.still && p.speed_err_m_s.abs() < 0.05));
    }
    let fraction = within / n as f64;
    eprintln!(
        "outage: {:.1} % within 2σ over all seeds; RMS per seed {all:.3?}",
        100.0 * fraction
    );
    assert!(fraction >= 0.93, "{fraction}");
}

/// Accelerometer biases of 0.05 m/s² (1σ per axis), the IMU 0.15 m ahead
/// of the rear axle, 1 m/s² of vibration while moving: what a real rover
/// adds to the SITL-like course.
#[test]
fn given_a_biased_shaken_imu_ahead_of_the_axle_when_ground_then_the_outage_still_holds() {
    let (mut within, mut n) = (0.0, 0usize);
    for (seed, hz) in [(70, 50.0), (71, 25.0), (72, 50.0)] {
        let mut imu = Imu::with_accel_bias(seed, 0.05);
        imu.lever_arm_m = 0.15;
        imu.vibration_m_s2 = 1.0;
        let r = ground_run(seed, hz, &sitl_like_course(), sitl_like_drive(), 300.0, imu);
        let out = window(&r.points, 300.0, 420.0);
        let park = window(&r.points, 430.0, 480.0);
        eprintln!(
            "real IMU, seed {seed} {hz} Hz\n  {}\n  {}\n  {}\n  {}",
            describe("GPS", &window(&r.points, 30.0, 300.0)),
            describe("outage", &out),
            describe("parked", &park),
            r.biases
        );
        within += out.within_2sigma * out.n as f64;
        n += out.n;
        assert!(out.rms_deg <= 0.5, "{}", out.rms_deg);
        assert!(park.max_deg < 0.5, "{}", park.max_deg);
    }
    let fraction = within / n as f64;
    eprintln!("real IMU outage: {:.1} % within 2σ", 100.0 * fraction);
    assert!(fraction >= 0.93, "{fraction}");
}

/// A 3° grade that turns over every 100 m (up, down, up...), S-curves and
/// loops, 200 s with GPS speed and 120 s without, then parked on the slope.
#[test]
fn given_a_changing_3_degree_grade_when_ground_then_pitch_follows_it_through_the_outage() {
    let s = |a: f64, p: f64| Leg::SCurves {
        amplitude_deg_s: a,
        period_s: p,
    };
    let legs = [
        (20.0, Leg::Straight),
        (60.0, s(60.0, 6.0)),
        (30.0, Leg::Turn { rate_deg_s: 30.0 }),
        (40.0, Leg::Straight),
        (50.0, s(40.0, 9.0)),
        // The outage.
        (40.0, s(70.0, 5.0)),
        (30.0, Leg::Straight),
        (20.0, Leg::Turn { rate_deg_s: -45.0 }),
        (30.0, s(50.0, 7.0)),
        (40.0, Leg::Park),
    ];
    let drive = Drive {
        max_speed_m_s: 8.0,
        speed_wave_m_s: 4.0,
        speed_wave_period_s: 60.0,
        grade: Grade::Slope {
            amplitude_deg: 3.0,
            half_wave_m: 100.0,
        },
    };
    let (mut within, mut n) = (0.0, 0usize);
    for (seed, hz) in [(80, 50.0), (81, 25.0), (82, 50.0)] {
        let r = ground_run(
            seed,
            hz,
            &legs,
            drive,
            200.0,
            Imu::with_accel_bias(seed, 0.05),
        );
        let out = window(&r.points, 200.0, 320.0);
        let park = window(&r.points, 330.0, 360.0);
        let pitch_rms = rms(&r
            .points
            .iter()
            .filter(|p| p.t_s >= 200.0 && p.t_s < 320.0)
            .map(|p| p.pitch_err_deg)
            .collect::<Vec<_>>());
        eprintln!(
            "slope, seed {seed} {hz} Hz\n  {}\n  {} (pitch alone {pitch_rms:.3}° RMS)\n  {}\n  {}",
            describe("GPS", &window(&r.points, 30.0, 200.0)),
            describe("outage", &out),
            describe("parked", &park),
            r.biases
        );
        within += out.within_2sigma * out.n as f64;
        n += out.n;
        assert!(out.rms_deg <= 0.5, "{}", out.rms_deg);
        assert!(park.max_deg < 0.3, "{}", park.max_deg);
    }
    let fraction = within / n as f64;
    eprintln!("slope outage: {:.1} % within 2σ", 100.0 * fraction);
    assert!(fraction >= 0.93, "{fraction}");
}

#[test]
fn given_the_air_default_when_updated_then_it_takes_the_old_aid_and_the_new_one_alike() {
    // Air keeps its behaviour: a CentripetalAid and a SpeedAid with the same speed are one input.
    let truth = Truth::new(&warm_up_then_turn());
    let mut imu = Imu::new(7);
    let stream = raw_imu_stream(&truth, &mut imu, 50.0, 0.1, 7);
    let (mut a, mut b) = (TiltFilter::default(), TiltFilter::default());
    let mut last_t: Option<f64> = None;
    for m in &stream {
        let dt = last_t.map_or(0.02, |t0| m.t_s - t0);
        last_t = Some(m.t_s);
        let v = truth.pose(m.i).speed;
        let sa = a.update(dt, m.gyro, m.accel, Some(CentripetalAid { speed_m_s: v }));
        let sb = b.update(
            dt,
            m.gyro,
            m.accel,
            SpeedAid::Known {
                speed_m_s: v,
                sigma_m_s: 0.3,
            },
        );
        assert_eq!(sa, sb);
        assert_ne!(sa, TiltStep::Invalid);
    }
    assert_eq!(a.attitude(), b.attitude());
    assert!(a.speed().is_none());
}
