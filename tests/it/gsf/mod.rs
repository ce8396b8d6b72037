//! The compass-free yaw references against simulated truth.
//!
//! A self-contained trajectory generator: a ground vehicle on S-curves and loops (gentle, up
//! to 20°/s, and hard, up to 80°/s) and a fixed-wing orbiting at 20 m/s banked 30° in wind.
//! From the truth it makes what magbridge receives: RAW_IMU at 25 Hz (instantaneous gyro in
//! mrad/s and specific force in mG, body FRD, jittered, noisy, gyro and accelerometer
//! biases), ATTITUDE roll/pitch with a bias and noise, and GPS_RAW_INT at 5 Hz (ground speed
//! in cm/s and course in cdeg from a noisy velocity, `vel_acc` in mm/s).
//!
//! Run with `cargo test --release --test it gsf:: -- --nocapture` to see the figures.

use std::f64::consts::{PI, TAU};

use magbridge::estimator::angle::{diff, wrap_2pi, wrap_pi};
use magbridge::estimator::course_yaw::{earth_yaw_rate_rad_s, CourseSample, CourseYaw};
use magbridge::estimator::gsf_yaw::GsfYaw;

mod track;
mod yaw;

const G: f64 = 9.80665;

/// SplitMix64 with Box–Muller: deterministic and dependency-free.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn gauss(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Vehicle {
    /// Velocity along the heading (plus a small crab), body rolls and pitches on its
    /// suspension.
    Ground,
    /// Coordinated turns, nose a few degrees up, ground velocity = airspeed + wind.
    FixedWing {
        wind_ne_m_s: [f64; 2],
        pitch_rad: f64,
    },
}

/// A course: segments of (duration s, yaw rate °/s, speed m/s), blended smoothly over
/// `blend_s` at the start of each, repeated after the first `lead_in` segments.
struct Course {
    vehicle: Vehicle,
    lead_in: Vec<(f64, f64, f64)>,
    pattern: Vec<(f64, f64, f64)>,
    blend_s: f64,
    initial_yaw_rad: f64,
}

impl Course {
    fn segment_at(&self, t: f64) -> (f64, f64, f64, f64, f64) {
        // Returns (previous rate, previous speed, rate, speed, time into segment).
        let mut start = 0.0;
        // The first segment is flown from t = 0, not blended into.
        let first = self
            .lead_in
            .first()
            .or(self.pattern.first())
            .map_or((0.0, 0.0), |s| (s.1.to_radians(), s.2));
        let mut prev = first;
        let mut k = 0usize;
        loop {
            let seg = if k < self.lead_in.len() {
                self.lead_in[k]
            } else {
                self.pattern[(k - self.lead_in.len()) % self.pattern.len()]
            };
            if t < start + seg.0 {
                return (prev.0, prev.1, seg.1.to_radians(), seg.2, t - start);
            }
            prev = (seg.1.to_radians(), seg.2);
            start += seg.0;
            k += 1;
        }
    }

    /// Commanded yaw rate (rad/s) and airspeed/ground speed (m/s) at `t`.
    fn command(&self, t: f64) -> (f64, f64) {
        let (r0, v0, r1, v1, into) = self.segment_at(t.max(0.0));
        let x = (into / self.blend_s).clamp(0.0, 1.0);
        let s = 0.5 - 0.5 * (PI * x).cos();
        (r0 + (r1 - r0) * s, v0 + (v1 - v0) * s)
    }

    fn speed_rate(&self, t: f64) -> f64 {
        let h = 1e-4;
        (self.command(t + h).1 - self.command(t - h).1) / (2.0 * h)
    }

    /// Roll and pitch as functions of time (not of the integrated yaw).
    fn tilt(&self, t: f64) -> (f64, f64) {
        let (rate, speed) = self.command(t);
        match self.vehicle {
            Vehicle::Ground => {
                // Body rolls out of the turn and squats under acceleration.
                let lateral = speed * rate;
                let longitudinal = self.speed_rate(t);
                (-0.01 * lateral, 0.005 * longitudinal)
            }
            Vehicle::FixedWing { pitch_rad, .. } => ((speed * rate / G).atan(), pitch_rad),
        }
    }
}

const GROUND_CRAB_RAD: f64 = 0.3 * PI / 180.0;

fn gentle_ground() -> Course {
    Course {
        vehicle: Vehicle::Ground,
        lead_in: vec![(5.0, 0.0, 0.0)],
        pattern: vec![
            (12.0, 0.0, 8.0),
            (8.0, 12.0, 8.0),
            (8.0, -12.0, 8.0),
            (10.0, 0.0, 14.0),
            (18.0, 20.0, 6.0),
            (10.0, 0.0, 10.0),
            (12.0, -15.0, 10.0),
            (6.0, 8.0, 12.0),
            (6.0, -8.0, 12.0),
            (8.0, 0.0, 3.0),
            (15.0, -20.0, 4.0),
        ],
        blend_s: 3.0,
        initial_yaw_rad: 40_f64.to_radians(),
    }
}

fn hard_ground() -> Course {
    Course {
        vehicle: Vehicle::Ground,
        lead_in: vec![(5.0, 0.0, 0.0)],
        pattern: vec![
            (6.0, 0.0, 8.0),
            (4.0, 60.0, 5.0),
            (4.0, -60.0, 5.0),
            (3.0, 80.0, 4.0),
            (3.0, -80.0, 4.0),
            (8.0, 45.0, 7.0),
            (6.0, 0.0, 12.0),
            (5.0, -30.0, 10.0),
        ],
        blend_s: 1.0,
        initial_yaw_rad: -120_f64.to_radians(),
    }
}

fn fixed_wing_orbit() -> Course {
    let speed = 20.0;
    let rate_deg = (G * 30_f64.to_radians().tan() / speed).to_degrees();
    Course {
        vehicle: Vehicle::FixedWing {
            wind_ne_m_s: [3.0, -4.0],
            pitch_rad: 3_f64.to_radians(),
        },
        lead_in: vec![],
        pattern: vec![(1e9, rate_deg, speed)],
        blend_s: 1.0,
        initial_yaw_rad: 170_f64.to_radians(),
    }
}

fn stationary() -> Course {
    Course {
        vehicle: Vehicle::Ground,
        lead_in: vec![],
        pattern: vec![(1e9, 0.0, 0.0)],
        blend_s: 1.0,
        initial_yaw_rad: 75_f64.to_radians(),
    }
}

#[derive(Clone, Copy)]
struct Sensors {
    gps_sigma_m_s: f64,
    /// What GPS_RAW_INT reports as `vel_acc`, or `None` (field absent).
    gps_reported_accuracy_m_s: Option<f64>,
    gps_delay_s: f64,
    imu_period_s: f64,
    gyro_sigma_rad_s: f64,
    gyro_bias_rad_s: [f64; 3],
    accel_sigma_m_s2: f64,
    accel_bias_m_s2: [f64; 3],
    tilt_bias_rad: [f64; 2],
    tilt_sigma_rad: f64,
}

impl Default for Sensors {
    fn default() -> Self {
        Self {
            gps_sigma_m_s: 0.2,
            gps_reported_accuracy_m_s: Some(0.2),
            gps_delay_s: 0.1,
            imu_period_s: 0.04,
            gyro_sigma_rad_s: 0.01,
            gyro_bias_rad_s: [0.003, -0.002, 0.004],
            accel_sigma_m_s2: 0.3,
            accel_bias_m_s2: [0.05, -0.04, 0.03],
            tilt_bias_rad: [0.3_f64.to_radians(), -0.2_f64.to_radians()],
            tilt_sigma_rad: 0.1_f64.to_radians(),
        }
    }
}

/// True state at one instant.
#[derive(Clone, Copy, Debug)]
struct Truth {
    yaw_rad: f64,
    roll_rad: f64,
    pitch_rad: f64,
    body_rate_rad_s: [f64; 3],
    specific_force_m_s2: [f64; 3],
    vel_ne_m_s: [f64; 2],
}

/// z-y-x Euler body-to-NED rotation applied transposed: NED vector to body.
fn ned_to_body(v: [f64; 3], roll: f64, pitch: f64, yaw: f64) -> [f64; 3] {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    let r = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ];
    std::array::from_fn(|j| (0..3).map(|i| r[i][j] * v[i]).sum())
}

fn truth_at(course: &Course, t: f64, yaw_rad: f64) -> Truth {
    let (rate, speed) = course.command(t);
    let speed_rate = course.speed_rate(t);
    let (roll, pitch) = course.tilt(t);
    let h = 1e-4;
    let (roll_a, pitch_a) = course.tilt(t - h);
    let (roll_b, pitch_b) = course.tilt(t + h);
    let roll_rate = (roll_b - roll_a) / (2.0 * h);
    let pitch_rate = (pitch_b - pitch_a) / (2.0 * h);
    let body_rate_rad_s = [
        roll_rate - rate * pitch.sin(),
        pitch_rate * roll.cos() + rate * roll.sin() * pitch.cos(),
        -pitch_rate * roll.sin() + rate * roll.cos() * pitch.cos(),
    ];
    let (track, wind) = match course.vehicle {
        Vehicle::Ground => (yaw_rad + GROUND_CRAB_RAD, [0.0, 0.0]),
        Vehicle::FixedWing { wind_ne_m_s, .. } => (yaw_rad, wind_ne_m_s),
    };
    let (st, ct) = track.sin_cos();
    let vel_ne_m_s = [speed * ct + wind[0], speed * st + wind[1]];
    let accel_ned = [
        speed_rate * ct - speed * rate * st,
        speed_rate * st + speed * rate * ct,
        0.0,
    ];
    let specific_force_m_s2 = ned_to_body(
        [accel_ned[0], accel_ned[1], accel_ned[2] - G],
        roll,
        pitch,
        yaw_rad,
    );
    Truth {
        yaw_rad: wrap_pi(yaw_rad),
        roll_rad: roll,
        pitch_rad: pitch,
        body_rate_rad_s,
        specific_force_m_s2,
        vel_ne_m_s,
    }
}

/// What one GPS_RAW_INT carries, in its own integer units.
struct GpsRawInt {
    vel_cm_s: u16,
    cog_cdeg: u16,
    vel_acc_mm_s: Option<u32>,
}

impl GpsRawInt {
    fn velocity_ne_m_s(&self) -> [f64; 2] {
        let speed = f64::from(self.vel_cm_s) / 100.0;
        let cog = (f64::from(self.cog_cdeg) / 100.0).to_radians();
        [speed * cog.cos(), speed * cog.sin()]
    }
}

#[derive(Default, Debug)]
struct Report {
    converged_s: Option<f64>,
    sigma_below_5deg_s: Option<f64>,
    sigma_below_2deg_s: Option<f64>,
    samples: usize,
    within_2_sigma: usize,
    within_3_sigma: usize,
    sum_sq_err: f64,
    max_abs_err: f64,
    sum_sigma: f64,
    /// Largest |error| while `yaw()` reported a σ below 5°.
    worst_confident_err: f64,
    course_accepted: usize,
    course_gps_samples: usize,
    course_within_2_sigma: usize,
    course_sum_sq_err: f64,
    course_max_abs_err: f64,
    course_sum_sigma: f64,
}

impl Report {
    fn coverage_2_sigma(&self) -> f64 {
        self.within_2_sigma as f64 / self.samples.max(1) as f64
    }
    fn coverage_3_sigma(&self) -> f64 {
        self.within_3_sigma as f64 / self.samples.max(1) as f64
    }
    fn rms_deg(&self) -> f64 {
        (self.sum_sq_err / self.samples.max(1) as f64)
            .sqrt()
            .to_degrees()
    }
    fn mean_sigma_deg(&self) -> f64 {
        (self.sum_sigma / self.samples.max(1) as f64).to_degrees()
    }
    fn course_rms_deg(&self) -> f64 {
        (self.course_sum_sq_err / self.course_accepted.max(1) as f64)
            .sqrt()
            .to_degrees()
    }
    fn course_coverage(&self) -> f64 {
        self.course_within_2_sigma as f64 / self.course_accepted.max(1) as f64
    }

    fn print(&self, name: &str) {
        println!(
            "{name}: converged {:?} s, σ<5° {:?} s, σ<2° {:?} s | after convergence n={} rms {:.2}° max {:.2}° mean σ {:.2}° within 2σ {:.1}% within 3σ {:.1}% worst err at σ<5° {:.2}°",
            self.converged_s.map(|t| (t * 10.0).round() / 10.0),
            self.sigma_below_5deg_s.map(|t| (t * 10.0).round() / 10.0),
            self.sigma_below_2deg_s.map(|t| (t * 10.0).round() / 10.0),
            self.samples,
            self.rms_deg(),
            self.max_abs_err.to_degrees(),
            self.mean_sigma_deg(),
            100.0 * self.coverage_2_sigma(),
            100.0 * self.coverage_3_sigma(),
            self.worst_confident_err.to_degrees(),
        );
        println!(
            "{name}: course yaw accepted {}/{} GPS samples, rms {:.2}° max {:.2}° mean σ {:.2}° within 2σ {:.1}%",
            self.course_accepted,
            self.course_gps_samples,
            self.course_rms_deg(),
            self.course_max_abs_err.to_degrees(),
            (self.course_sum_sigma / self.course_accepted.max(1) as f64).to_degrees(),
            100.0 * self.course_coverage(),
        );
    }
}

/// Something done to the inputs at a given time, to test robustness.
#[derive(Clone, Copy)]
enum Fault {
    /// From `at_s` for `for_s`, every IMU sample carries a NaN gyro.
    NanGyro {
        at_s: f64,
        for_s: f64,
    },
    NanAccel {
        at_s: f64,
        for_s: f64,
    },
    NanAttitude {
        at_s: f64,
        for_s: f64,
    },
    /// One IMU step with this dt (0, negative, NaN, …) instead of the true one.
    BadDt {
        at_s: f64,
        dt_s: f64,
    },
    /// No IMU samples for `for_s`; the next one carries the whole gap as its dt.
    ImuGap {
        at_s: f64,
        for_s: f64,
    },
    /// No GPS for `for_s`.
    GpsOutage {
        at_s: f64,
        for_s: f64,
    },
    /// GPS velocity replaced by NaN, or offset by a glitch.
    GpsNan {
        at_s: f64,
        for_s: f64,
    },
    GpsGlitch {
        at_s: f64,
        for_s: f64,
        offset_m_s: [f64; 2],
    },
}

fn active(at_s: f64, for_s: f64, t: f64) -> bool {
    t >= at_s && t < at_s + for_s
}

struct Run {
    course: Course,
    sensors: Sensors,
    duration_s: f64,
    seed: u64,
    faults: Vec<Fault>,
    /// Statistics only count from this time on (and after convergence).
    score_from_s: f64,
}

fn run(spec: &Run, gsf: &mut GsfYaw, on_gps: &mut dyn FnMut(f64, &GsfYaw, &Truth)) -> Report {
    let mut rng = Rng(spec.seed);
    let s = spec.sensors;
    let mut course_yaw = CourseYaw::default();
    let mut report = Report::default();
    let step = 0.001;
    let ticks = (spec.duration_s / step).round() as u64;
    let mut yaw = spec.course.initial_yaw_rad;
    let mut next_imu_s = 0.0;
    let mut last_imu_s: Option<f64> = None;
    let mut next_gps_s = 0.1;
    // Delayed GPS: the truth velocity from `gps_delay_s` ago.
    let mut vel_history: std::collections::VecDeque<(f64, [f64; 2])> = Default::default();
    let mut latest_truth = truth_at(&spec.course, 0.0, yaw);
    let attitude_bias_yaw = 8_f64.to_radians();

    for tick in 0..=ticks {
        let t = tick as f64 * step;
        if tick > 0 {
            let r0 = spec.course.command(t - step).0;
            let r1 = spec.course.command(t).0;
            yaw += 0.5 * (r0 + r1) * step;
        }
        let truth = truth_at(&spec.course, t, yaw);
        vel_history.push_back((t, truth.vel_ne_m_s));
        while vel_history.len() > 2 && vel_history[1].0 <= t - s.gps_delay_s {
            vel_history.pop_front();
        }

        if t + 1e-9 >= next_imu_s {
            next_imu_s = t + s.imu_period_s + 0.004 * (rng.uniform() - 0.5) * 2.0;
            let gap = spec
                .faults
                .iter()
                .any(|f| matches!(*f, Fault::ImuGap { at_s, for_s } if active(at_s, for_s, t)));
            if !gap {
                let mut gyro: [f64; 3] = std::array::from_fn(|i| {
                    let v = truth.body_rate_rad_s[i]
                        + s.gyro_bias_rad_s[i]
                        + s.gyro_sigma_rad_s * rng.gauss();
                    (v * 1000.0).round() / 1000.0 // mrad/s
                });
                let mut force: [f64; 3] = std::array::from_fn(|i| {
                    let v = truth.specific_force_m_s2[i]
                        + s.accel_bias_m_s2[i]
                        + s.accel_sigma_m_s2 * rng.gauss();
                    (v / G * 1000.0).round() / 1000.0 * G // mG
                });
                let mut roll = truth.roll_rad + s.tilt_bias_rad[0] + s.tilt_sigma_rad * rng.gauss();
                let pitch = truth.pitch_rad + s.tilt_bias_rad[1] + s.tilt_sigma_rad * rng.gauss();
                let mut dt = last_imu_s.map_or(s.imu_period_s, |l| t - l);
                for f in &spec.faults {
                    match *f {
                        Fault::NanGyro { at_s, for_s } if active(at_s, for_s, t) => {
                            gyro[2] = f64::NAN
                        }
                        Fault::NanAccel { at_s, for_s } if active(at_s, for_s, t) => {
                            force[0] = f64::NAN
                        }
                        Fault::NanAttitude { at_s, for_s } if active(at_s, for_s, t) => {
                            roll = f64::NAN
                        }
                        Fault::BadDt { at_s, dt_s } if active(at_s, s.imu_period_s, t) => dt = dt_s,
                        _ => {}
                    }
                }
                gsf.predict(dt, gyro, force, roll, pitch);
                if let Some(rate) = earth_yaw_rate_rad_s(gyro, roll, pitch) {
                    course_yaw.push_yaw_rate(t, rate);
                }
                last_imu_s = Some(t);
                latest_truth = truth;
            }
        }

        if t + 1e-9 >= next_gps_s {
            next_gps_s += 0.2;
            let outage = spec
                .faults
                .iter()
                .any(|f| matches!(*f, Fault::GpsOutage { at_s, for_s } if active(at_s, for_s, t)));
            if outage {
                continue;
            }
            let delayed = vel_history[0].1;
            let noisy = [
                delayed[0] + s.gps_sigma_m_s * rng.gauss(),
                delayed[1] + s.gps_sigma_m_s * rng.gauss(),
            ];
            let raw = GpsRawInt {
                vel_cm_s: (noisy[0].hypot(noisy[1]) * 100.0).round().min(65534.0) as u16,
                cog_cdeg: ((wrap_2pi(noisy[1].atan2(noisy[0])).to_degrees() * 100.0).round() as u32
                    % 36000) as u16,
                vel_acc_mm_s: s
                    .gps_reported_accuracy_m_s
                    .map(|a| (a * 1000.0).round() as u32),
            };
            let mut vel = raw.velocity_ne_m_s();
            let accuracy = raw
                .vel_acc_mm_s
                .map_or(f64::NAN, |mm| f64::from(mm) / 1000.0);
            for f in &spec.faults {
                match *f {
                    Fault::GpsNan { at_s, for_s } if active(at_s, for_s, t) => {
                        vel = [f64::NAN, vel[1]]
                    }
                    Fault::GpsGlitch {
                        at_s,
                        for_s,
                        offset_m_s,
                    } if active(at_s, for_s, t) => {
                        vel = [vel[0] + offset_m_s[0], vel[1] + offset_m_s[1]];
                    }
                    _ => {}
                }
            }
            gsf.fuse_velocity(vel, accuracy);

            // Score against the truth at the instant the estimate refers to: the last IMU sample.
            let truth = latest_truth;
            let estimate = gsf.yaw();
            on_gps(t, gsf, &truth);
            if t >= spec.score_from_s {
                if let Some(e) = estimate {
                    let sigma = e.sigma_rad();
                    let err = diff(e.yaw_rad, truth.yaw_rad).abs();
                    report.converged_s.get_or_insert(t);
                    if sigma < 5_f64.to_radians() {
                        report.sigma_below_5deg_s.get_or_insert(t);
                        report.worst_confident_err = report.worst_confident_err.max(err);
                    }
                    if sigma < 2_f64.to_radians() {
                        report.sigma_below_2deg_s.get_or_insert(t);
                    }
                    report.samples += 1;
                    report.within_2_sigma += usize::from(err <= 2.0 * sigma);
                    report.within_3_sigma += usize::from(err <= 3.0 * sigma);
                    report.sum_sq_err += err * err;
                    report.max_abs_err = report.max_abs_err.max(err);
                    report.sum_sigma += sigma;
                }
            }

            let sample = CourseSample {
                speed_m_s: f64::from(raw.vel_cm_s) / 100.0,
                course_rad: (f64::from(raw.cog_cdeg) / 100.0).to_radians(),
                speed_accuracy_m_s: raw.vel_acc_mm_s.map(|mm| f64::from(mm) / 1000.0),
            };
            // The reference only gates reversing: ATTITUDE with a compass error is enough.
            let reference = truth.yaw_rad + attitude_bias_yaw;
            report.course_gps_samples += 1;
            let used = course_yaw.update(t, sample, reference).is_ok();
            if let Some(c) = course_yaw.yaw().filter(|_| used && t >= spec.score_from_s) {
                let err = diff(c.yaw_rad, truth.yaw_rad).abs();
                report.course_accepted += 1;
                report.course_within_2_sigma += usize::from(err <= 2.0 * c.sigma_rad());
                report.course_sum_sq_err += err * err;
                report.course_max_abs_err = report.course_max_abs_err.max(err);
                report.course_sum_sigma += c.sigma_rad();
            }
        }
    }
    report
}

fn run_plain(spec: &Run) -> (Report, GsfYaw) {
    let mut gsf = GsfYaw::default();
    let report = run(spec, &mut gsf, &mut |_, _, _| {});
    (report, gsf)
}

fn spec(course: Course, duration_s: f64, seed: u64) -> Run {
    Run {
        course,
        sensors: Sensors::default(),
        duration_s,
        seed,
        faults: vec![],
        score_from_s: 0.0,
    }
}
