//! The three IMU estimators against a self-contained vehicle simulation: a
//! ground vehicle turning at up to 80°/s, an IMU at 25–50 Hz with noise,
//! bias and scale error, and a compass read at 10 Hz, sent at 50 Hz and
//! 100 ms late, as ArduPilot's RAW_IMU carries it.

use magbridge::estimator::angle;
use magbridge::estimator::gyro_yaw::{GyroYaw, YawAt};
use magbridge::estimator::heading::{magnetic_heading, ned_to_body};
use magbridge::estimator::mag_timing::{
    DelayConfig, DelayEstimate, DelayEstimator, MagFreshness, MagSample, Unknown,
};
use magbridge::estimator::tilt::{
    CentripetalAid, SpeedAid, TiltConfig, TiltFilter, TiltStep, GRAVITY_M_S2,
};

fn deg(d: f64) -> f64 {
    d.to_radians()
}

/// SplitMix64 with Box–Muller: deterministic per seed, no dependency.
struct Rng(u64, Option<f64>);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03,
            None,
        )
    }
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        if let Some(v) = self.1.take() {
            return v;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        self.1 = Some(r * a.sin());
        r * a.cos()
    }
}

/// How the vehicle drives, second by second.
#[derive(Clone, Copy, Debug)]
enum Leg {
    /// S-curves: yaw rate `amplitude·sin(2πt/period)`.
    SCurves { amplitude_deg_s: f64, period_s: f64 },
    /// A steady turn at this rate.
    Turn { rate_deg_s: f64 },
    /// Straight, with a little steering wander.
    Straight,
    /// Stopping, then parked.
    Park,
}

/// How the driver drives and on what ground.
#[derive(Clone, Copy, Debug)]
struct Drive {
    max_speed_m_s: f64,
    /// The cruising speed dips by this much, and back, over `speed_wave_period_s`.
    speed_wave_m_s: f64,
    speed_wave_period_s: f64,
    grade: Grade,
}

#[derive(Clone, Copy, Debug)]
enum Grade {
    Flat,
    /// `amplitude·sin(2πt/period)`: rolling ground, by time.
    Rolling {
        amplitude_deg: f64,
        period_s: f64,
    },
    /// `amplitude·sin(π·distance/half_wave)`: up a slope and down again.
    Slope {
        amplitude_deg: f64,
        half_wave_m: f64,
    },
}

impl Default for Drive {
    fn default() -> Self {
        Self {
            max_speed_m_s: MAX_SPEED_M_S,
            speed_wave_m_s: 0.0,
            speed_wave_period_s: 1.0,
            grade: Grade::Rolling {
                amplitude_deg: 2.0,
                period_s: 45.0,
            },
        }
    }
}

/// The truth on a 1 ms grid: a car on rolling ground whose body rolls out
/// of turns and pitches under acceleration, moving along its nose.
struct Truth {
    yaw: Vec<f64>,
    rate: Vec<f64>,
    speed: Vec<f64>,
    distance: Vec<f64>,
    legs: Vec<(f64, Leg)>,
    grade: Grade,
}

const H: f64 = 0.001;
/// Lateral acceleration the driver keeps to, m/s².
const MAX_LATERAL_M_S2: f64 = 3.0;
const MAX_SPEED_M_S: f64 = 8.0;

#[derive(Clone, Copy, Debug)]
struct Pose {
    roll: f64,
    pitch: f64,
    yaw: f64,
    speed: f64,
}

impl Truth {
    /// Legs as `(duration, leg)`; transitions blend over a second.
    fn new(legs: &[(f64, Leg)]) -> Self {
        Self::with(legs, Drive::default())
    }

    fn with(legs: &[(f64, Leg)], drive: Drive) -> Self {
        let mut starts = Vec::new();
        let mut t0 = 0.0;
        for (d, leg) in legs {
            starts.push((t0, *leg));
            t0 += d;
        }
        let n = (t0 / H).ceil() as usize + 4;
        let mut me = Self {
            yaw: Vec::with_capacity(n),
            rate: Vec::with_capacity(n),
            speed: Vec::with_capacity(n),
            distance: Vec::with_capacity(n),
            legs: starts,
            grade: drive.grade,
        };
        let mut yaw = 0.3;
        // The driver slows for tight turns, smoothly (two lags: the
        // acceleration, and so the squat, stays continuous).
        let k = drive.max_speed_m_s / MAX_LATERAL_M_S2;
        let tau = 0.7;
        let (mut s1, mut v) = (drive.max_speed_m_s, drive.max_speed_m_s);
        let mut distance = 0.0;
        for i in 0..n {
            let t = i as f64 * H;
            let r = me.yaw_rate(t);
            if i > 0 {
                yaw += 0.5 * (me.rate[i - 1] + r) * H;
                distance += v * H;
            }
            let dip = 0.5 - 0.5 * (std::f64::consts::TAU * t / drive.speed_wave_period_s).cos();
            let cruise = drive.max_speed_m_s - drive.speed_wave_m_s * dip;
            let target = if matches!(me.leg_at(t), Leg::Park) {
                0.0
            } else {
                cruise / (1.0 + (k * r).powi(2)).sqrt()
            };
            s1 += (target - s1) / tau * H;
            v += (s1 - v) / tau * H;
            me.yaw.push(yaw);
            me.rate.push(r);
            me.speed.push(v);
            me.distance.push(distance);
        }
        me
    }

    fn leg_rate(leg: Leg, t: f64) -> f64 {
        match leg {
            Leg::SCurves {
                amplitude_deg_s,
                period_s,
            } => deg(amplitude_deg_s) * (std::f64::consts::TAU * t / period_s).sin(),
            Leg::Turn { rate_deg_s } => deg(rate_deg_s),
            Leg::Straight => deg(0.5) * (0.7 * t).sin(),
            Leg::Park => 0.0,
        }
    }

    fn leg_at(&self, t: f64) -> Leg {
        let i = self.legs.partition_point(|(s, _)| *s <= t).max(1) - 1;
        self.legs[i].1
    }

    fn yaw_rate(&self, t: f64) -> f64 {
        let i = self.legs.partition_point(|(s, _)| *s <= t).max(1) - 1;
        let (s, leg) = self.legs[i];
        let r = Self::leg_rate(leg, t - s);
        if i > 0 && t - s < 1.0 {
            // Smooth blend from the previous leg's rate.
            let (s0, l0) = self.legs[i - 1];
            let w = 0.5 - 0.5 * (std::f64::consts::PI * (t - s)).cos();
            return (1.0 - w) * Self::leg_rate(l0, t - s0) + w * r;
        }
        r
    }

    fn duration_s(&self) -> f64 {
        (self.yaw.len() - 4) as f64 * H
    }

    fn speed_at(&self, i: usize) -> f64 {
        self.speed[i.min(self.speed.len() - 1)]
    }

    fn pose(&self, i: usize) -> Pose {
        let i = i.clamp(1, self.yaw.len() - 2);
        let t = i as f64 * H;
        let speed = self.speed_at(i);
        let accel = (self.speed_at(i + 1) - self.speed_at(i - 1)) / (2.0 * H);
        let lateral = speed * self.rate[i];
        let grade = match self.grade {
            Grade::Flat => 0.0,
            Grade::Rolling {
                amplitude_deg,
                period_s,
            } => deg(amplitude_deg) * (std::f64::consts::TAU * t / period_s).sin(),
            Grade::Slope {
                amplitude_deg,
                half_wave_m,
            } => {
                let s = self.distance[i.min(self.distance.len() - 1)];
                deg(amplitude_deg) * (std::f64::consts::PI * s / half_wave_m).sin()
            }
        };
        Pose {
            // Rolls out of the turn, squats under acceleration, on a grade.
            roll: -deg(0.6) * lateral,
            pitch: -deg(0.4) * accel + grade,
            yaw: self.yaw[i],
            speed,
        }
    }

    fn velocity_ned(&self, i: usize) -> [f64; 3] {
        let p = self.pose(i);
        let (sp, cp) = p.pitch.sin_cos();
        let (sy, cy) = p.yaw.sin_cos();
        [p.speed * cp * cy, p.speed * cp * sy, -p.speed * sp]
    }

    /// Body rates (FRD, rad/s) and specific force (FRD, m/s²) at grid index `i`.
    fn imu(&self, i: usize) -> ([f64; 3], [f64; 3]) {
        let i = i.clamp(2, self.yaw.len() - 3);
        let (a, p, b) = (self.pose(i - 1), self.pose(i), self.pose(i + 1));
        let droll = (b.roll - a.roll) / (2.0 * H);
        let dpitch = (b.pitch - a.pitch) / (2.0 * H);
        let dyaw = (b.yaw - a.yaw) / (2.0 * H);
        let (sr, cr) = p.roll.sin_cos();
        let (sp, cp) = p.pitch.sin_cos();
        let rates = [
            droll - dyaw * sp,
            dpitch * cr + dyaw * sr * cp,
            -dpitch * sr + dyaw * cr * cp,
        ];
        let (va, vb) = (self.velocity_ned(i - 1), self.velocity_ned(i + 1));
        let acc = [0, 1, 2].map(|k| (vb[k] - va[k]) / (2.0 * H));
        let f_ned = [acc[0], acc[1], acc[2] - GRAVITY_M_S2];
        (rates, ned_to_body(f_ned, p.roll, p.pitch, p.yaw))
    }
}

/// A MEMS IMU as RAW_IMU reports it: samples (not averages), noisy, biased,
/// the yaw axis off in scale, quantised to mrad/s and mG.
struct Imu {
    gyro_bias: [f64; 3],
    accel_bias: [f64; 3],
    /// How far ahead of the no-slip point (a car's rear axle) the IMU sits, m.
    lever_arm_m: f64,
    /// Accelerometer vibration while moving (at 5 m/s and above), m/s² per sample.
    vibration_m_s2: f64,
    gyro_scale_z: f64,
    gyro_noise: f64,
    accel_noise: f64,
    rng: Rng,
}

impl Imu {
    fn new(seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let gyro_bias = [0, 1, 2].map(|_| deg(0.3) * rng.normal());
        Self {
            gyro_bias,
            accel_bias: [0.0; 3],
            lever_arm_m: 0.0,
            vibration_m_s2: 0.0,
            gyro_scale_z: 0.005 * rng.normal(),
            gyro_noise: 0.003,
            accel_noise: 0.08,
            rng,
        }
    }

    /// With an accelerometer bias of `sigma_m_s2` per axis (1σ).
    fn with_accel_bias(seed: u64, sigma_m_s2: f64) -> Self {
        let mut me = Self::new(seed);
        me.accel_bias = [0, 1, 2].map(|_| sigma_m_s2 * me.rng.normal());
        me
    }

    fn sample(&mut self, truth: &Truth, i: usize) -> ([f64; 3], [f64; 3]) {
        let (w, mut f) = truth.imu(i);
        if self.lever_arm_m != 0.0 {
            // Ahead of the no-slip point the IMU also moves sideways at l·r.
            let j = i.clamp(1, truth.rate.len() - 2);
            let r_dot = (truth.rate[j + 1] - truth.rate[j - 1]) / (2.0 * H);
            f[0] -= self.lever_arm_m * w[2] * w[2];
            f[1] += self.lever_arm_m * r_dot;
        }
        if self.vibration_m_s2 != 0.0 {
            let shake = self.vibration_m_s2 * (truth.speed_at(i) / 5.0).min(1.0);
            for c in f.iter_mut() {
                *c += shake * self.rng.normal();
            }
        }
        let mut g = [0.0; 3];
        for k in 0..3 {
            let scale = if k == 2 { 1.0 + self.gyro_scale_z } else { 1.0 };
            let v = w[k] * scale + self.gyro_bias[k] + self.gyro_noise * self.rng.normal();
            g[k] = (v * 1000.0).round() / 1000.0;
        }
        let mut a = [0.0; 3];
        for k in 0..3 {
            let c = f[k] + self.accel_bias[k];
            let mg = ((c + self.accel_noise * self.rng.normal()) / 9.80665e-3).round();
            a[k] = mg * 9.80665e-3;
        }
        (g, a)
    }
}

/// Canberra-like field: 580 mG at −66°.
fn earth_field_mgauss() -> [f64; 3] {
    let (i, total) = (deg(-66.0), 580.0);
    [total * i.cos(), 0.0, total * i.sin()]
}

/// What the autopilot's calibration left: a few degrees of heading-dependent error.
fn compass_reading(truth: &Truth, i: usize, rng: &mut Rng) -> [f64; 3] {
    let p = truth.pose(i);
    let b = ned_to_body(earth_field_mgauss(), p.roll, p.pitch, p.yaw);
    let hard_iron = [9.0, -6.0, 4.0];
    let soft = [[1.02, 0.01, 0.0], [0.01, 0.985, 0.0], [0.0, 0.0, 1.0]];
    let mut m = [0.0; 3];
    for r in 0..3 {
        let v: f64 = (0..3).map(|c| soft[r][c] * b[c]).sum();
        m[r] = (v + hard_iron[r] + 1.5 * rng.normal()).round();
    }
    m
}

/// One RAW_IMU message as the tests see it.
struct RawImu {
    i: usize,
    t_s: f64,
    gyro: [f64; 3],
    accel: [f64; 3],
    field: [f64; 3],
    /// When the compass read this field (truth only).
    field_read_s: f64,
}

/// RAW_IMU at `imu_hz` (± 2 ms of scheduler jitter), the compass read at
/// 10 Hz and visible only `delay_s` after it was read.
fn raw_imu_stream(
    truth: &Truth,
    imu: &mut Imu,
    imu_hz: f64,
    delay_s: f64,
    seed: u64,
) -> Vec<RawImu> {
    let mut rng = Rng::new(seed ^ 0x5555);
    let mut out = Vec::new();
    let period_ms = (1000.0 / imu_hz).round() as i64;
    let delay_ms = (delay_s * 1000.0).round() as i64;
    let compass_phase_ms = 7;
    let last = (truth.duration_s() * 1000.0) as i64 - 10;
    let mut compass: Vec<(i64, [f64; 3])> = Vec::new();
    let mut next_read = compass_phase_ms;
    let mut k = 1;
    loop {
        let jitter = (rng.uniform() * 5.0).floor() as i64 - 2;
        let ms = k * period_ms + jitter;
        k += 1;
        if ms > last {
            break;
        }
        while next_read + delay_ms <= ms {
            compass.push((
                next_read,
                compass_reading(truth, next_read as usize, &mut rng),
            ));
            next_read += 100;
        }
        let Some(&(read_ms, field)) = compass.last() else {
            continue;
        };
        let i = ms as usize;
        let (gyro, accel) = imu.sample(truth, i);
        out.push(RawImu {
            i,
            t_s: ms as f64 / 1000.0,
            gyro,
            accel,
            field,
            field_read_s: read_ms as f64 / 1000.0,
        });
    }
    out
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Tilt errors (the larger of roll and pitch, degrees) and σ over `[from_s, to_s)`.
fn tilt_run(
    seed: u64,
    imu_hz: f64,
    aided: bool,
    legs: &[(f64, Leg)],
    from_s: f64,
) -> (Vec<f64>, Vec<f64>) {
    let truth = Truth::new(legs);
    let mut imu = Imu::new(seed);
    let stream = raw_imu_stream(&truth, &mut imu, imu_hz, 0.1, seed);
    let mut filter = TiltFilter::default();
    let mut last_t: Option<f64> = None;
    let (mut errors, mut sigmas) = (Vec::new(), Vec::new());
    for m in &stream {
        let dt = last_t.map_or(1.0 / imu_hz, |t0| m.t_s - t0);
        last_t = Some(m.t_s);
        let aid = aided.then(|| CentripetalAid {
            speed_m_s: truth.pose(m.i).speed,
        });
        filter.update(dt, m.gyro, m.accel, aid);
        if m.t_s >= from_s {
            let (Some(est), p) = (filter.attitude(), truth.pose(m.i)) else {
                continue;
            };
            let e = angle::diff(est.roll_rad, p.roll)
                .abs()
                .max((est.pitch_rad - p.pitch).abs());
            errors.push(e.to_degrees());
            sigmas.push(est.variance_rad2.sqrt().to_degrees());
        }
    }
    (errors, sigmas)
}

fn warm_up_then_turn() -> Vec<(f64, Leg)> {
    vec![
        (20.0, Leg::Straight),
        (
            60.0,
            Leg::SCurves {
                amplitude_deg_s: 40.0,
                period_s: 8.0,
            },
        ),
        (20.0, Leg::Straight),
        // 8 m/s at 20°/s: 2.8 m/s² sideways, 16° if read as gravity.
        (60.0, Leg::Turn { rate_deg_s: 20.0 }),
    ]
}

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

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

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

#[test]
fn given_garbage_when_fed_to_every_estimator_then_nothing_panics_and_outputs_stay_finite() {
    let mut rng = Rng::new(99);
    let specials = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        0.0,
        -0.0,
        1e308,
        -1e308,
        1e-308,
        -1.0,
    ];
    let mut pick = |rng: &mut Rng| {
        if rng.uniform() < 0.3 {
            specials[(rng.uniform() * specials.len() as f64) as usize % specials.len()]
        } else {
            10.0 * rng.normal()
        }
    };
    let mut tilt = TiltFilter::default();
    let mut gyro = GyroYaw::default();
    let mut fresh = MagFreshness::default();
    let mut delay = DelayEstimator::new(DelayConfig::default());
    let mut t = 0.0;
    for _ in 0..20_000 {
        let dt = pick(&mut rng);
        t += if rng.uniform() < 0.9 { 0.02 } else { dt };
        let v3 = |rng: &mut Rng, pick: &mut dyn FnMut(&mut Rng) -> f64| {
            [pick(rng), pick(rng), pick(rng)]
        };
        let g = v3(&mut rng, &mut pick);
        let f = v3(&mut rng, &mut pick);
        let speed = pick(&mut rng);
        tilt.update(
            dt,
            g,
            f,
            (rng.uniform() < 0.5).then_some(CentripetalAid { speed_m_s: speed }),
        );
        let (roll, pitch) = (pick(&mut rng), pick(&mut rng));
        gyro.propagate(t, g, roll, pitch);
        gyro.observe_reference(t - 0.01, pick(&mut rng), pick(&mut rng));
        let _ = gyro.carry(
            YawAt {
                t_s: t - 1.0,
                yaw_rad: 0.0,
                variance_rad2: 1e-4,
            },
            t,
        );
        fresh.classify(t, f);
        delay.observe_reference(t, pick(&mut rng));
        delay.observe_mag(t, pick(&mut rng));
        if let Some(a) = tilt.attitude() {
            assert!(
                a.roll_rad.is_finite()
                    && a.pitch_rad.is_finite()
                    && a.variance_rad2.is_finite()
                    && a.variance_rad2 > 0.0
            );
        }
        if let Some(y) = gyro.yaw() {
            assert!(y.yaw_rad.is_finite() && y.variance_rad2.is_finite());
        }
        assert!(gyro.bias_rad_s().is_finite() && gyro.bias_variance().is_finite());
        if let Some(d) = delay.delay_s() {
            assert!(d.is_finite());
        }
    }
    eprintln!(
        "{:?} {:?} {:?} {:?}",
        tilt.counters(),
        gyro.counters(),
        fresh.counters(),
        delay.counters()
    );
}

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
