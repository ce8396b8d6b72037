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

mod delay;
mod ground;
mod gyro;
mod tilt;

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

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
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
