//! Simulator: writes ArduPilot-like telemetry logs (`.tlog`) with ground
//! truth, for testing compensators without a vehicle.
//!
//! A run steps a physically consistent truth trajectory at 200 Hz (position,
//! velocity, acceleration, ZYX attitude and its rates, battery current) for
//! one of four [`Scenario`]s, and from it emits what an ArduPilot autopilot
//! streams to a ground station: HEARTBEAT, SYS_STATUS, GPS_RAW_INT,
//! GLOBAL_POSITION_INT, ATTITUDE, SIMSTATE (the truth) and RAW_IMU, whose
//! magnetometer carries a seeded error model (see `magnetometer`). The field
//! is the World Magnetic Model's at the scenario's place and date.
//!
//! Same options, same bytes: all randomness comes from an in-crate PRNG
//! seeded by [`SimOptions::seed`], one independent stream per subsystem, so
//! that, for example, adding an outage window changes the GPS and attitude
//! messages but not the magnetometer samples.
//!
//! Time: the first record is at the scenario's start date (UNIX µs); record
//! timestamps add the simulated time and a small non-negative transport
//! jitter and never go backwards. Message times (`time_usec`,
//! `time_boot_ms`) are autopilot uptime. Outage windows are in seconds from
//! the first record, compared against each GPS record's own timestamp: a
//! GPS_RAW_INT record has fix_type 1 exactly when its timestamp lies in
//! `[start, end)` of a window, and 3 otherwise.

mod kinematics;
mod magnetometer;
mod scenario;
pub mod standin;
mod stream;
mod telemetry;
mod vehicles;

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::io::Write;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion};
use nalgebra::Vector3;
use world_magnetic_model::time::{Date, Month};
use world_magnetic_model::uom::si::angle::{degree, radian};
use world_magnetic_model::uom::si::f32::{Angle, Length};
use world_magnetic_model::uom::si::length::meter;
use world_magnetic_model::uom::si::magnetic_flux_density::nanotesla;
use world_magnetic_model::GeomagneticField;

pub use scenario::{ParseScenarioError, Scenario};

use crate::estimator::angle;
use crate::estimator::rng::Xoshiro256;
use crate::tlog::{Frame, TlogWriter};
use kinematics::{tilt_compensated_heading, Geodetic};
use magnetometer::{Field, MagModel};
use scenario::ScenarioSpec;
use stream::Stream;
use telemetry::{AttitudeEstimator, Battery, EkfPosition, GpsReceiver, Imu, DT, TICK_HZ, TICK_US};

/// Longest run accepted, s.
pub const MAX_SECONDS: f64 = 86_400.0;

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    pub scenario: Scenario,
    /// Length of the run, s; `None` for the scenario's default (600 s).
    pub seconds: Option<f64>,
    pub seed: u64,
    /// GPS outage windows `(start, end)`, seconds from the first record.
    pub outages: Vec<(f64, f64)>,
    /// Local field disturbances (a steel bridge, another vehicle).
    pub anomalies: Vec<Anomaly>,
}

/// A local disturbance of the Earth's field: an extra field vector, fixed in
/// NED, pointing north-east and up (`ANOMALY_DIRECTION_NED`), that rises and
/// falls as `strength · sin²(π (t − start) / (end − start))` over the window
/// (seconds of simulated time), like a vehicle passing under a steel bridge.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Anomaly {
    pub start_s: f64,
    pub end_s: f64,
    /// Peak strength of the extra field, mG.
    pub strength_mgauss: f64,
}

/// Unit direction of an anomaly's extra field: north-east, 45° up. Both
/// its heading effect (east) and what makes it visible (magnitude and
/// inclination) are there.
pub const ANOMALY_DIRECTION_NED: [f64; 3] = [0.5, 0.5, -std::f64::consts::FRAC_1_SQRT_2];

impl Anomaly {
    /// The extra field at `t_s`, NED, mG.
    fn field_ned_mg(&self, t_s: f64) -> Vector3<f64> {
        if !(t_s >= self.start_s && t_s < self.end_s) {
            return Vector3::zeros();
        }
        let phase = std::f64::consts::PI * (t_s - self.start_s) / (self.end_s - self.start_s);
        Vector3::from(ANOMALY_DIRECTION_NED) * self.strength_mgauss * phase.sin().powi(2)
    }

    /// `START:END:MG` (seconds, seconds, milligauss).
    ///
    /// # Errors
    /// A part that is not a number, or out of range.
    pub fn parse(s: &str) -> Result<Anomaly, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let [a, b, mg] = parts[..] else {
            return Err(format!(
                "{s:?}: expected START:END:MG (seconds, seconds, milligauss), e.g. 300:330:150"
            ));
        };
        let num = |v: &str, what: &str| {
            v.trim()
                .parse::<f64>()
                .map_err(|_| format!("{s:?}: {what} {v:?} is not a number"))
        };
        let an = Anomaly {
            start_s: num(a, "START")?,
            end_s: num(b, "END")?,
            strength_mgauss: num(mg, "MG")?,
        };
        an.check().map_err(|reason| format!("{s:?}: {reason}"))?;
        Ok(an)
    }

    fn check(&self) -> Result<(), &'static str> {
        if !(self.start_s.is_finite() && self.end_s.is_finite() && self.start_s >= 0.0) {
            return Err("START must be a finite number of seconds ≥ 0");
        }
        if self.end_s <= self.start_s {
            return Err("END must be after START");
        }
        if !(0.0..=10_000.0).contains(&self.strength_mgauss) {
            return Err("MG must be between 0 and 10000 milligauss");
        }
        Ok(())
    }
}

/// What a run wrote and the truth behind it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimSummary {
    pub scenario: Scenario,
    pub seed: u64,
    /// Records written by this run.
    pub records: u64,
    /// Bytes written by this run (timestamps included).
    pub bytes: u64,
    pub duration_s: f64,
    /// UNIX time of the first record, µs.
    pub start_unix_us: u64,
    /// Autopilot uptime at the first record, ms.
    pub boot_offset_ms: u64,
    /// Records per message name.
    pub messages: BTreeMap<String, u64>,
    /// Track laps (car-loop), figure-eights (figure8), survey legs flown
    /// (copter-survey), or full turns of course (plane-orbit).
    pub laps: f64,
    pub distance_m: f64,
    /// Of twelve 30° yaw sectors, how many hold ≥ 2 % of the RAW_IMU samples
    /// taken while moving.
    pub heading_sectors_covered: u32,
    /// Raw heading error over all RAW_IMU samples: the tilt-compensated
    /// heading of the reported field (with the TRUE roll and pitch) plus the
    /// WMM declination, minus the true yaw. Mean included in the RMS.
    pub raw_error_rms_deg: f64,
    pub raw_error_max_deg: f64,
    pub raw_error_mean_deg: f64,
    /// Same statistics of ATTITUDE.yaw against the truth (outage drift included).
    pub attitude_yaw_error_rms_deg: f64,
    pub attitude_yaw_error_max_deg: f64,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_msl_m: f64,
    pub declination_deg: f64,
    pub inclination_deg: f64,
    /// WMM field, north/east/down, mG.
    pub field_ned_mgauss: [f64; 3],
    /// Hard iron h in m = S·B + h + c·I + drift + noise, mG (body axes).
    pub hard_iron_mgauss: [f64; 3],
    /// The full matrix S, row-major: I + soft iron, with the mounting
    /// misalignment and axis non-orthogonality folded in. An ellipsoid fit
    /// recovers S only up to a rotation (compare S·Sᵀ); the mounting part is
    /// also given on its own in `mount_error_deg`.
    pub soft_iron: [[f64; 3]; 3],
    /// Mounting roll, pitch, yaw error, degrees (a positive yaw error reads
    /// the heading high).
    pub mount_error_deg: [f64; 3],
    /// c in mG per A, body axes; zero where there is no current path.
    pub current_mgauss_per_a: [f64; 3],
    /// White noise per axis, mG.
    pub mag_noise_mgauss: f64,
    /// Drift σ per axis, mG, and the largest |drift| reached per axis.
    pub mag_drift_sigma_mgauss: f64,
    pub mag_drift_max_mgauss: [f64; 3],
    /// The level 360° sweep of the final error model (what its scaling aimed at).
    pub sweep_error_peak_deg: f64,
    pub sweep_error_rms_deg: f64,
    pub gyro_bias_mrad_s: [f64; 3],
    pub accel_bias_mg: [f64; 3],
    /// True battery current range, A; `None` where SYS_STATUS reports −1.
    pub current_a_range: Option<[f64; 2]>,
    pub outages: Vec<(f64, f64)>,
    pub anomalies: Vec<Anomaly>,
    /// GPS_RAW_INT records with fix_type 1.
    pub gps_no_fix_records: u64,
}

/// Why a run could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("seconds = {0}: must be a finite number between 0.005 and {MAX_SECONDS}")]
    InvalidDuration(f64),
    #[error("outages[{index}] = ({start}, {end}): {reason}")]
    InvalidOutage {
        index: usize,
        start: f64,
        end: f64,
        reason: &'static str,
    },
    #[error("anomalies[{index}] = {start}:{end}:{strength_mgauss}: {reason}")]
    InvalidAnomaly {
        index: usize,
        start: f64,
        end: f64,
        strength_mgauss: f64,
        reason: &'static str,
    },
    #[error("start date of the scenario: {0}")]
    Date(String),
    #[error("world magnetic model at {lat_deg}°, {lon_deg}°: {source}")]
    Field {
        lat_deg: f64,
        lon_deg: f64,
        #[source]
        source: world_magnetic_model::Error,
    },
    #[error("writing the tlog: {0}")]
    Io(#[from] std::io::Error),
}

/// One simulated run as tlog records, in memory: what the stand-in
/// autopilot plays and what tests and benches replay.
///
/// # Errors
/// As [`simulate`].
pub fn records(opts: &SimOptions) -> Result<Vec<(u64, Frame)>, SimError> {
    let mut w = TlogWriter::new(Vec::new());
    simulate(opts, &mut w)?;
    let bytes = w.finish()?;
    Ok(crate::tlog::TlogReader::new(&bytes[..])
        .filter_map(Result::ok)
        .map(|r| (r.time_usec, r.frame))
        .collect())
}

/// Writes one simulated run to `out` and returns what it wrote and the truth
/// behind it.
///
/// # Errors
/// [`SimError::InvalidDuration`] or [`SimError::InvalidOutage`] for bad
/// options, [`SimError::Io`] when `out` fails; `Date`/`Field` would mean a
/// scenario outside the magnetic model's validity (not reachable from options).
pub fn simulate<W: Write>(
    opts: &SimOptions,
    out: &mut TlogWriter<W>,
) -> Result<SimSummary, SimError> {
    run(opts, false, out)
}

fn validate(opts: &SimOptions) -> Result<f64, SimError> {
    let seconds = opts
        .seconds
        .unwrap_or_else(|| opts.scenario.default_seconds());
    if !seconds.is_finite() || !(1.0 / TICK_HZ as f64..=MAX_SECONDS).contains(&seconds) {
        return Err(SimError::InvalidDuration(seconds));
    }
    for (index, &(start, end)) in opts.outages.iter().enumerate() {
        let bad = |reason| SimError::InvalidOutage {
            index,
            start,
            end,
            reason,
        };
        if !start.is_finite() || !end.is_finite() {
            return Err(bad("both ends must be finite"));
        }
        if start < 0.0 {
            return Err(bad("start must be ≥ 0 s"));
        }
        if end <= start {
            return Err(bad("end must be after start"));
        }
    }
    for (index, a) in opts.anomalies.iter().enumerate() {
        a.check().map_err(|reason| SimError::InvalidAnomaly {
            index,
            start: a.start_s,
            end: a.end_s,
            strength_mgauss: a.strength_mgauss,
            reason,
        })?;
    }
    Ok(seconds)
}

/// UNIX µs of the scenario's first record.
fn start_unix_us(spec: &ScenarioSpec) -> Result<(Date, u64), SimError> {
    let (y, m, d, sod) = spec.start;
    let month = Month::try_from(m).map_err(|e| SimError::Date(e.to_string()))?;
    let date = Date::from_calendar_date(y, month, d).map_err(|e| SimError::Date(e.to_string()))?;
    // Julian day 2440588 is 1970-01-01.
    let days = i64::from(date.to_julian_day()) - 2_440_588;
    let secs = days * 86_400 + i64::from(sod);
    let us = u64::try_from(secs)
        .map_err(|_| SimError::Date(format!("{date} is before 1970")))?
        .saturating_mul(1_000_000);
    Ok((date, us))
}

/// The WMM field at the scenario's home and date.
fn field(spec: &ScenarioSpec, date: Date) -> Result<Field, SimError> {
    let f = GeomagneticField::new(
        Length::new::<meter>(spec.alt_msl_m as f32),
        Angle::new::<degree>(spec.lat_deg as f32),
        Angle::new::<degree>(spec.lon_deg as f32),
        date,
    )
    .map_err(|source| SimError::Field {
        lat_deg: spec.lat_deg,
        lon_deg: spec.lon_deg,
        source,
    })?;
    // 1 mG = 100 nT.
    let mg = |b: world_magnetic_model::uom::si::f32::MagneticFluxDensity| {
        f64::from(b.get::<nanotesla>()) / 100.0
    };
    Ok(Field {
        ned_mg: Vector3::new(mg(f.x()), mg(f.y()), mg(f.z())),
        declination_rad: f64::from(f.declination().get::<radian>()),
        inclination_rad: f64::from(f.inclination().get::<radian>()),
    })
}

/// Counts of one message stream: sent every `period` ticks, `phase` ticks in.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    period: u64,
    phase: u64,
}

impl Schedule {
    fn new(rate_hz: u32, phase: u64) -> Self {
        let period = u64::from(TICK_HZ / rate_hz.clamp(1, TICK_HZ));
        Schedule {
            period,
            phase: phase % period,
        }
    }

    fn due(&self, tick: u64) -> bool {
        tick % self.period == self.phase
    }
}

/// Writes records with their timestamps and sequence numbers, and counts.
struct Recorder<'a, W: Write> {
    out: &'a mut TlogWriter<W>,
    start_us: u64,
    last_us: Option<u64>,
    seq: u8,
    bytes: u64,
    records: u64,
    counts: BTreeMap<String, u64>,
    jitter: Xoshiro256,
}

impl<W: Write> Recorder<'_, W> {
    /// The timestamp the next record will carry: start + sim time + a small
    /// non-negative delay (none for the very first record), never earlier
    /// than the previous one.
    fn stamp(&mut self, tick: u64) -> u64 {
        let delay = (self.jitter.next_f64() * 1200.0) as u64;
        let nominal = self.start_us + tick * TICK_US;
        match self.last_us {
            None => nominal,
            Some(last) => last.max(nominal + delay),
        }
    }

    fn write(&mut self, time_us: u64, name: &str, msg: &MavMessage) -> Result<(), SimError> {
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: self.seq,
        };
        let frame = Frame::encode(MavlinkVersion::V2, header, msg);
        self.out.write_frame(time_us, &frame)?;
        self.seq = self.seq.wrapping_add(1);
        self.last_us = Some(time_us);
        self.bytes += 8 + frame.as_bytes().len() as u64;
        self.records += 1;
        *self.counts.entry(name.to_string()).or_insert(0) += 1;
        Ok(())
    }
}

/// Running mean, RMS and max of an angle error in degrees.
#[derive(Debug, Default, Clone, Copy)]
struct ErrStats {
    n: u64,
    sum: f64,
    sum2: f64,
    max: f64,
}

impl ErrStats {
    fn add(&mut self, e_deg: f64) {
        self.n += 1;
        self.sum += e_deg;
        self.sum2 += e_deg * e_deg;
        self.max = self.max.max(e_deg.abs());
    }

    fn mean(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.sum / self.n as f64
        }
    }

    fn rms(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sum2 / self.n as f64).sqrt()
        }
    }
}

fn in_windows(windows: &[(f64, f64)], t_s: f64) -> bool {
    windows.iter().any(|&(a, b)| t_s >= a && t_s < b)
}

fn to_array(v: Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The whole run; `perfect_mag` replaces the error model by an ideal sensor
/// (tests of the declination).
fn run<W: Write>(
    opts: &SimOptions,
    perfect_mag: bool,
    out: &mut TlogWriter<W>,
) -> Result<SimSummary, SimError> {
    let seconds = validate(opts)?;
    let scenario = opts.scenario;
    let spec = scenario.spec();
    let (date, start_us) = start_unix_us(&spec)?;
    let field = field(&spec, date)?;
    let geo = Geodetic::new(spec.lat_deg, spec.lon_deg, spec.alt_msl_m);

    let seed = opts.seed;
    let mut params_rng = Stream::Params.rng(seed);
    let mut mission_rng = Stream::Mission.rng(seed);
    let mut traj_rng = Stream::Trajectory.rng(seed);
    let mut mag_rng = Stream::Mag.rng(seed);
    let mut imu_rng = Stream::Imu.rng(seed);
    let mut att_rng = Stream::Attitude.rng(seed);
    let mut gps_rng = Stream::Gps.rng(seed);
    let mut outage_rng = Stream::Outage.rng(seed);
    let mut power_rng = Stream::Power.rng(seed);

    let mut mag = if perfect_mag {
        MagModel::perfect(DT)
    } else {
        MagModel::draw(&spec.mag, &field, DT, &mut params_rng)
    };
    let imu = Imu::draw(&spec.imu, &mut params_rng);
    let mut vehicle = scenario.vehicle(seconds, DT, &mut mission_rng);
    let mut att_est = AttitudeEstimator::new(DT, &mut att_rng);
    let mut ekf = EkfPosition::new(DT, &mut gps_rng);
    let mut gps = GpsReceiver::new(DT, &mut gps_rng);
    let mut battery = Battery::new(spec.battery);

    let r = spec.rates;
    let hb = Schedule::new(r.heartbeat, 0);
    let sys = Schedule::new(r.sys_status, 7);
    let gps_s = Schedule::new(r.gps_raw_int, 3);
    let gpi = Schedule::new(r.global_position_int, 4);
    let att = Schedule::new(r.attitude, 1);
    let imu_s = Schedule::new(r.raw_imu, 2);

    let outage_us: Vec<(u64, u64)> = opts
        .outages
        .iter()
        .map(|&(a, b)| ((a * 1e6).round() as u64, (b * 1e6).round() as u64))
        .collect();
    let boot0_us = (spec.boot_offset_s * 1e6).round() as u64;
    let records_before = out.records();
    let mut rec = Recorder {
        out,
        start_us,
        last_us: None,
        seq: 0,
        bytes: 0,
        records: 0,
        counts: BTreeMap::new(),
        jitter: Stream::Jitter.rng(seed),
    };

    let ticks = (seconds * f64::from(TICK_HZ)).round().max(1.0) as u64;
    let mut raw_err = ErrStats::default();
    let mut att_err = ErrStats::default();
    let mut sectors = [0u64; 12];
    let mut moving_samples = 0u64;
    let mut distance = 0.0;
    let mut current_range: Option<[f64; 2]> = None;
    let mut no_fix = 0u64;
    let decl = field.declination_rad;

    for tick in 0..ticks {
        let truth = vehicle.advance(DT, &mut traj_rng);
        let t_s = truth.t_s;
        let out_now = in_windows(&opts.outages, t_s);
        mag.step_drift(&mut mag_rng);
        att_est.step(DT, out_now, &mut att_rng, &mut outage_rng);
        ekf.step(DT, out_now, &mut gps_rng, &mut outage_rng);
        gps.step(&mut gps_rng);
        battery.step(truth.current_a, DT);
        distance += truth.vel_ned_m_s.norm() * DT;
        if battery.has_current() {
            let c = truth.current_a;
            current_range = Some(match current_range {
                None => [c, c],
                Some([lo, hi]) => [lo.min(c), hi.max(c)],
            });
        }
        let boot_us = boot0_us + tick * TICK_US;
        let boot_ms = u32::try_from(boot_us / 1000).unwrap_or(u32::MAX);

        if hb.due(tick) {
            let ts = rec.stamp(tick);
            let msg = MavMessage::HEARTBEAT(telemetry::heartbeat(spec.mav_type, &truth));
            rec.write(ts, "HEARTBEAT", &msg)?;
        }
        if sys.due(tick) {
            let ts = rec.stamp(tick);
            let measured = truth.current_a + 0.1 * power_rng.normal();
            let load = 180 + (power_rng.next_f64() * 120.0) as u16;
            let msg =
                MavMessage::SYS_STATUS(telemetry::sys_status(&battery, measured, out_now, load));
            rec.write(ts, "SYS_STATUS", &msg)?;
        }
        if gps_s.due(tick) {
            let ts = rec.stamp(tick);
            let rel = ts - start_us;
            let fixless = outage_us.iter().any(|&(a, b)| rel >= a && rel < b);
            no_fix += u64::from(fixless);
            let data = gps.message(
                &truth,
                &geo,
                spec.geoid_m,
                boot_us,
                t_s,
                fixless,
                &mut gps_rng,
            );
            rec.write(ts, "GPS_RAW_INT", &MavMessage::GPS_RAW_INT(data))?;
        }
        if gpi.due(tick) {
            let ts = rec.stamp(tick);
            let yaw_est = truth.euler_rad[2] + att_est.errors()[2];
            let data = ekf.message(&truth, &geo, boot_ms, yaw_est);
            rec.write(
                ts,
                "GLOBAL_POSITION_INT",
                &MavMessage::GLOBAL_POSITION_INT(data),
            )?;
        }
        if att.due(tick) {
            let ts = rec.stamp(tick);
            let data = telemetry::attitude(&truth, att_est.errors(), boot_ms, &mut att_rng);
            att_err.add(angle::diff(f64::from(data.yaw), truth.yaw()).to_degrees());
            rec.write(ts, "ATTITUDE", &MavMessage::ATTITUDE(data))?;
            let ts = rec.stamp(tick);
            let data = telemetry::simstate(&truth, &geo);
            rec.write(ts, "SIMSTATE", &MavMessage::SIMSTATE(data))?;
        }
        if imu_s.due(tick) {
            let ts = rec.stamp(tick);
            let (acc, gyro) = imu.measure(&truth, &mut imu_rng);
            let extra: Vector3<f64> = opts.anomalies.iter().map(|a| a.field_ned_mg(t_s)).sum();
            let b_body =
                kinematics::body_to_ned(truth.euler_rad).transpose() * (field.ned_mg + extra);
            let m = mag.measure(b_body, truth.current_a, &mut mag_rng);
            let mq = [
                telemetry::to_i16(m.x),
                telemetry::to_i16(m.y),
                telemetry::to_i16(m.z),
            ];
            let mf = Vector3::new(f64::from(mq[0]), f64::from(mq[1]), f64::from(mq[2]));
            let [roll, pitch, _] = truth.euler_rad;
            let heading = tilt_compensated_heading(mf, roll, pitch) + decl;
            raw_err.add(angle::diff(heading, truth.yaw()).to_degrees());
            if truth.ground_speed() > 1.0 || truth.body_rates().z.abs() > 0.2 {
                moving_samples += 1;
                sectors[angle::sector(truth.yaw(), 12)] += 1;
            }
            // IMU warm-up: 38 °C at boot towards 46 °C.
            let temp_c = 46.0 - 8.0 * (-(boot_us as f64) * 1e-6 / 300.0).exp();
            let data =
                telemetry::raw_imu(boot_us, acc, gyro, mq, telemetry::to_i16(temp_c * 100.0));
            rec.write(ts, "RAW_IMU", &MavMessage::RAW_IMU(data))?;
        }
    }

    let covered = sectors
        .iter()
        .filter(|&&n| moving_samples > 0 && n as f64 >= 0.02 * moving_samples as f64)
        .count() as u32;
    let s = mag.s;
    let summary = SimSummary {
        scenario,
        seed,
        records: rec.out.records() - records_before,
        bytes: rec.bytes,
        duration_s: ticks as f64 / f64::from(TICK_HZ),
        start_unix_us: start_us,
        boot_offset_ms: boot0_us / 1000,
        messages: rec.counts,
        laps: vehicle.progress(),
        distance_m: distance,
        heading_sectors_covered: covered,
        raw_error_rms_deg: raw_err.rms(),
        raw_error_max_deg: raw_err.max,
        raw_error_mean_deg: raw_err.mean(),
        attitude_yaw_error_rms_deg: att_err.rms(),
        attitude_yaw_error_max_deg: att_err.max,
        lat_deg: spec.lat_deg,
        lon_deg: spec.lon_deg,
        alt_msl_m: spec.alt_msl_m,
        declination_deg: field.declination_rad.to_degrees(),
        inclination_deg: field.inclination_rad.to_degrees(),
        field_ned_mgauss: to_array(field.ned_mg),
        hard_iron_mgauss: to_array(mag.hard_mg),
        soft_iron: [
            [s[(0, 0)], s[(0, 1)], s[(0, 2)]],
            [s[(1, 0)], s[(1, 1)], s[(1, 2)]],
            [s[(2, 0)], s[(2, 1)], s[(2, 2)]],
        ],
        mount_error_deg: mag.mount_deg,
        current_mgauss_per_a: to_array(mag.current_mg_per_a),
        mag_noise_mgauss: mag.noise_mg,
        mag_drift_sigma_mgauss: mag.drift_sigma_mg,
        mag_drift_max_mgauss: mag.drift_max_mg,
        sweep_error_peak_deg: mag.sweep_peak_deg,
        sweep_error_rms_deg: mag.sweep_rms_deg,
        gyro_bias_mrad_s: to_array(imu.gyro_bias_mrad_s),
        accel_bias_mg: to_array(imu.accel_bias_mg),
        current_a_range: current_range,
        outages: opts.outages.clone(),
        anomalies: opts.anomalies.clone(),
        gps_no_fix_records: no_fix,
    };
    Ok(summary)
}
