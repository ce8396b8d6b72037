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
//!
//! Realism that is off unless asked for (so logs made before stay as they
//! were): [`SimOptions::autopilot`] = [`AutopilotKind::Ekf3`] makes ATTITUDE
//! come from an EKF3-like model ([`autopilot`]) that consumes what a
//! companion sends back, with a gyro whose bias wanders; `mag_rate_hz` and
//! `mag_delay_ms` give the magnetometer its own clock, slower than RAW_IMU
//! and late behind its `time_usec`. [`Simulator`] is the run stepped tick by
//! tick, taking messages back; [`closed_loop`] drives the real core with it.

pub mod autopilot;
pub mod closed_loop;
mod kinematics;
mod magnetometer;
mod scenario;
pub mod standin;
mod stepper;
mod stream;
mod telemetry;
mod vehicles;

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::io::Write;

use nalgebra::Vector3;
use world_magnetic_model::time::{Date, Month};
use world_magnetic_model::uom::si::angle::{degree, radian};
use world_magnetic_model::uom::si::f32::{Angle, Length};
use world_magnetic_model::uom::si::length::meter;
use world_magnetic_model::uom::si::magnetic_flux_density::nanotesla;
use world_magnetic_model::GeomagneticField;

pub use scenario::{ParseScenarioError, Scenario};
pub use stepper::{SimNow, Simulator, MAX_MAG_DELAY_MS, MAX_MAG_RATE_HZ};

use crate::tlog::{Frame, TlogWriter};
use autopilot::Ekf3Params;
use magnetometer::Field;
use scenario::ScenarioSpec;
use telemetry::TICK_HZ;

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
    /// What makes ATTITUDE (and consumes headings sent back).
    pub autopilot: AutopilotKind,
    /// ArduPilot's parameters for [`AutopilotKind::Ekf3`]; `None`: the
    /// vehicle's defaults ([`Ekf3Params::rover`] or [`Ekf3Params::copter`]).
    pub ekf3: Option<Ekf3Params>,
    /// Compass sample rate, Hz; `None`: a fresh field in every RAW_IMU.
    pub mag_rate_hz: Option<f64>,
    /// How much older the field in RAW_IMU is than its `time_usec`, ms
    /// (with `mag_rate_hz` only).
    pub mag_delay_ms: f64,
    /// The gyro's error with [`AutopilotKind::Ekf3`] (in RAW_IMU and in the
    /// model's own propagation).
    pub gyro: GyroError,
    /// σ of the simple autopilot's GPS-aided yaw error (a Gauss–Markov
    /// process of 20 s), degrees; `None`: [`DEFAULT_ATTITUDE_YAW_ERROR_DEG`].
    /// 0 makes ATTITUDE a perfect reference while GPS is healthy.
    pub attitude_yaw_error_deg: Option<f64>,
    /// σ of the magnetometer's slow drift on each axis (a Gauss–Markov
    /// process of the scenario's time constant), mG; `None`: the scenario's.
    pub mag_drift_mgauss: Option<f64>,
}

/// σ of the simple autopilot's GPS-aided yaw error, degrees.
pub const DEFAULT_ATTITUDE_YAW_ERROR_DEG: f64 = 0.4;
/// Largest `attitude_yaw_error_deg` and `mag_drift_mgauss` accepted.
pub const MAX_ATTITUDE_YAW_ERROR_DEG: f64 = 30.0;
pub const MAX_MAG_DRIFT_MGAUSS: f64 = 500.0;

/// How the simulated gyro errs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum GyroError {
    /// ArduPilot SITL's own gyro: [`autopilot::SitlDrift::DEFAULT`].
    #[default]
    Sitl,
    /// A random walk of the bias on each axis, rad/s/√s: a far harsher gyro
    /// than SITL's or a real one (e.g. [`autopilot::GyroBias::SITL_WALK_RAD_S_SQRT_S`]).
    Walk { rad_s_sqrt_s: f64 },
}

/// ArduPilot's compass rate and the lag measured in SITL's RAW_IMU.
pub const ARDUPILOT_MAG_RATE_HZ: f64 = 10.0;
pub const ARDUPILOT_MAG_DELAY_MS: f64 = 100.0;

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            scenario: Scenario::CarLoop,
            seconds: None,
            seed: 1,
            outages: Vec::new(),
            anomalies: Vec::new(),
            autopilot: AutopilotKind::Simple,
            ekf3: None,
            mag_rate_hz: None,
            mag_delay_ms: 0.0,
            gyro: GyroError::Sitl,
            attitude_yaw_error_deg: None,
            mag_drift_mgauss: None,
        }
    }
}

impl SimOptions {
    /// The same run as ArduPilot would make it: the EKF3 model's ATTITUDE,
    /// and the compass at 10 Hz, 100 ms behind RAW_IMU's time.
    pub fn ardupilot_like(mut self) -> Self {
        self.autopilot = AutopilotKind::Ekf3;
        self.mag_rate_hz = Some(ARDUPILOT_MAG_RATE_HZ);
        self.mag_delay_ms = ARDUPILOT_MAG_DELAY_MS;
        self
    }
}

/// Which autopilot the simulator plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AutopilotKind {
    /// ATTITUDE is the truth plus small slow errors and, without GPS, a
    /// gyro-like yaw drift; whatever is sent back changes nothing.
    #[default]
    Simple,
    /// [`autopilot::Ekf3Yaw`]: the compass's error as far as manoeuvring
    /// leaves it, roll and pitch drift without GPS, source sets, VPE fusion
    /// and its gate, VisOdom health and arming.
    Ekf3,
}

impl std::str::FromStr for AutopilotKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "simple" => Ok(AutopilotKind::Simple),
            "ekf3" => Ok(AutopilotKind::Ekf3),
            _ => Err(format!("{s:?}: expected ekf3 or simple")),
        }
    }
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
    #[error(
        "mag_rate_hz = {0}: must be a finite number of Hz above 0 and at most {MAX_MAG_RATE_HZ}"
    )]
    InvalidMagRate(f64),
    #[error("mag_delay_ms = {0}: must be between 0 and {MAX_MAG_DELAY_MS} ms")]
    InvalidMagDelay(f64),
    #[error("gyro_walk = {0}: must be a finite rad/s/√s between 0 and 0.01")]
    InvalidGyroWalk(f64),
    #[error(
        "attitude_yaw_error_deg = {0}: must be between 0 and {MAX_ATTITUDE_YAW_ERROR_DEG} degrees"
    )]
    InvalidAttitudeYawError(f64),
    #[error("mag_drift_mgauss = {0}: must be between 0 and {MAX_MAG_DRIFT_MGAUSS} mG")]
    InvalidMagDrift(f64),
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

/// [`simulate`], written as an ArduPilot onboard log (DataFlash `.bin`)
/// instead: the same run, each message as the records ArduPilot logs for it
/// ([`crate::binlog::BinWriter`]). The summary's `records` and `bytes` are
/// the .bin's.
///
/// # Errors
/// As [`simulate`].
pub fn simulate_bin<W: Write>(opts: &SimOptions, out: W) -> Result<(SimSummary, W), SimError> {
    let mut sim = Simulator::build(opts, false)?;
    let mut w = crate::binlog::BinWriter::new(out, sim.unix_minus_boot_us());
    let mut batch = Vec::new();
    while sim.step(&mut batch) {
        for (t, frame) in batch.drain(..) {
            // The simulator's own frames always parse.
            if let Ok(msg) = frame.parse() {
                w.write_message(t, &msg)?;
            }
        }
    }
    let mut summary = sim.summary();
    summary.records = w.records();
    summary.bytes = w.bytes();
    Ok((summary, w.finish()?))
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
    if let Some(hz) = opts.mag_rate_hz {
        if !(hz.is_finite() && hz > 0.0 && hz <= MAX_MAG_RATE_HZ) {
            return Err(SimError::InvalidMagRate(hz));
        }
    }
    if !(0.0..=MAX_MAG_DELAY_MS).contains(&opts.mag_delay_ms) {
        return Err(SimError::InvalidMagDelay(opts.mag_delay_ms));
    }
    if let GyroError::Walk { rad_s_sqrt_s } = opts.gyro {
        if !(0.0..=0.01).contains(&rad_s_sqrt_s) {
            return Err(SimError::InvalidGyroWalk(rad_s_sqrt_s));
        }
    }
    if let Some(d) = opts.attitude_yaw_error_deg {
        if !(0.0..=MAX_ATTITUDE_YAW_ERROR_DEG).contains(&d) {
            return Err(SimError::InvalidAttitudeYawError(d));
        }
    }
    if let Some(mg) = opts.mag_drift_mgauss {
        if !(0.0..=MAX_MAG_DRIFT_MGAUSS).contains(&mg) {
            return Err(SimError::InvalidMagDrift(mg));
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
    let mut sim = Simulator::build(opts, perfect_mag)?;
    let mut batch = Vec::new();
    while sim.step(&mut batch) {
        for (t, frame) in batch.drain(..) {
            out.write_frame(t, &frame)?;
        }
    }
    Ok(sim.summary())
}
