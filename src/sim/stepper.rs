//! The simulator as a stepper: one 200 Hz tick at a time, the records that
//! tick produces, and the messages a companion sends back (headings, source
//! set commands, arm requests) fed to the autopilot model, so that what the
//! autopilot reports next can follow them. [`super::simulate`] is this
//! stepper with nobody answering.

use std::collections::{BTreeMap, VecDeque};

use mavlink::dialects::ardupilotmega::{
    MavCmd, MavMessage, MavResult, MavSeverity, ATTITUDE_DATA, COMMAND_ACK_DATA, STATUSTEXT_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use nalgebra::Vector3;

use super::autopilot::{
    ArmRefusal, Attitude, CommandResult, Ekf3Status, Ekf3Yaw, GyroBias, Odometry, SitlDrift,
    StepInput, Vpe, VpeOutcome,
};
use super::kinematics::{self, tilt_compensated_heading, Geodetic};
use super::magnetometer::{Field, MagModel};
use super::scenario::ScenarioSpec;
use super::stream::Stream;
use super::telemetry::{
    self, AttitudeEstimator, Battery, EkfPosition, GpsReceiver, Imu, DT, TICK_HZ, TICK_US,
};
use super::vehicles::{Truth, Vehicle};
use super::{
    field, in_windows, start_unix_us, to_array, validate, AutopilotKind, ErrStats, GyroError,
    Schedule, SimError, SimOptions, SimSummary,
};
use crate::estimator::angle;
use crate::estimator::rng::Xoshiro256;
use crate::tlog::Frame;

/// The EKF3 model and the gyro whose bias it has to live with.
struct ModelledAutopilot {
    ekf: Ekf3Yaw,
    gyro_bias: GyroBias,
    last_attitude: Attitude,
}

/// The magnetometer on its own clock: sampled at `mag_rate_hz`, reported
/// `mag_delay_ms` late, the last vector repeated in between.
struct TimedMag {
    schedule: Schedule,
    delay_us: u64,
    /// (boot µs taken, quantised field) not yet superseded for reporting.
    queue: VecDeque<(u64, [i16; 3])>,
    reported: Option<[i16; 3]>,
}

impl TimedMag {
    /// The vector RAW_IMU carries at `boot_us`: the newest sample at least
    /// the delay old (the oldest held while none is yet).
    fn report(&mut self, boot_us: u64) -> Option<[i16; 3]> {
        let due = boot_us.saturating_sub(self.delay_us);
        while self.queue.front().is_some_and(|&(t, _)| t <= due) {
            if let Some((_, m)) = self.queue.pop_front() {
                self.reported = Some(m);
            }
        }
        self.reported
            .or_else(|| self.queue.front().map(|&(_, m)| m))
    }
}

/// What the simulator knows now, for scoring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimNow {
    /// Simulated time, s from the first record.
    pub t_s: f64,
    /// Autopilot uptime, µs (the time base of `time_usec`, and of a VPE's `usec`).
    pub boot_us: u64,
    pub true_yaw_rad: f64,
    /// GPS is out (inside an outage window).
    pub gps_out: bool,
}

/// The simulator, stepped. See the module documentation.
pub struct Simulator {
    opts: SimOptions,
    spec: ScenarioSpec,
    field: Field,
    geo: Geodetic,
    start_us: u64,
    boot0_us: u64,
    ticks: u64,
    tick: u64,
    traj_rng: Xoshiro256,
    mag_rng: Xoshiro256,
    imu_rng: Xoshiro256,
    att_rng: Xoshiro256,
    gps_rng: Xoshiro256,
    outage_rng: Xoshiro256,
    power_rng: Xoshiro256,
    jitter: Xoshiro256,
    mag: MagModel,
    imu: Imu,
    vehicle: Vehicle,
    att_est: AttitudeEstimator,
    ekf: EkfPosition,
    gps: GpsReceiver,
    battery: Battery,
    schedules: [Schedule; 6],
    outage_us: Vec<(u64, u64)>,
    autopilot: Option<ModelledAutopilot>,
    timed_mag: Option<TimedMag>,
    /// Replies to what came back, sent with the next tick's records.
    replies: Vec<MavMessage>,
    last_us: Option<u64>,
    seq: u8,
    bytes: u64,
    records: u64,
    counts: BTreeMap<String, u64>,
    raw_err: ErrStats,
    att_err: ErrStats,
    sectors: [u64; 12],
    moving_samples: u64,
    distance: f64,
    current_range: Option<[f64; 2]>,
    no_fix: u64,
    now: SimNow,
}

/// Largest compass rate accepted, Hz (the tick rate).
pub const MAX_MAG_RATE_HZ: f64 = TICK_HZ as f64;
/// Largest magnetometer delay accepted, ms.
pub const MAX_MAG_DELAY_MS: f64 = 1000.0;

impl Simulator {
    /// A simulator at its first tick.
    ///
    /// # Errors
    /// As [`super::simulate`]: options out of range.
    pub fn new(opts: &SimOptions) -> Result<Simulator, SimError> {
        Simulator::build(opts, false)
    }

    /// `perfect_mag` replaces the error model by an ideal sensor (tests of
    /// the declination).
    pub(crate) fn build(opts: &SimOptions, perfect_mag: bool) -> Result<Simulator, SimError> {
        let seconds = validate(opts)?;
        let scenario = opts.scenario;
        let spec = scenario.spec();
        let (date, start_us) = start_unix_us(&spec)?;
        let field = field(&spec, date)?;
        let geo = Geodetic::new(spec.lat_deg, spec.lon_deg, spec.alt_msl_m);

        let seed = opts.seed;
        let mut params_rng = Stream::Params.rng(seed);
        let mut mission_rng = Stream::Mission.rng(seed);
        let traj_rng = Stream::Trajectory.rng(seed);
        let mag_rng = Stream::Mag.rng(seed);
        let imu_rng = Stream::Imu.rng(seed);
        let mut att_rng = Stream::Attitude.rng(seed);
        let mut gps_rng = Stream::Gps.rng(seed);
        let outage_rng = Stream::Outage.rng(seed);
        let power_rng = Stream::Power.rng(seed);

        let mut mag_ranges = spec.mag;
        if let Some(mg) = opts.mag_drift_mgauss {
            mag_ranges.drift_sigma_mg = mg;
        }
        let mag = if perfect_mag {
            MagModel::perfect(DT)
        } else {
            MagModel::draw(&mag_ranges, &field, DT, &mut params_rng)
        };
        let imu = Imu::draw(&spec.imu, &mut params_rng);
        let vehicle = scenario.vehicle(seconds, DT, &mut mission_rng);
        let yaw_error_deg = opts
            .attitude_yaw_error_deg
            .unwrap_or(super::DEFAULT_ATTITUDE_YAW_ERROR_DEG);
        let att_est = AttitudeEstimator::new(DT, yaw_error_deg.to_radians(), &mut att_rng);
        let ekf = EkfPosition::new(DT, &mut gps_rng);
        let gps = GpsReceiver::new(DT, &mut gps_rng);
        let battery = Battery::new(spec.battery);

        let r = spec.rates;
        let schedules = [
            Schedule::new(r.heartbeat, 0),
            Schedule::new(r.sys_status, 7),
            Schedule::new(r.gps_raw_int, 3),
            Schedule::new(r.global_position_int, 4),
            Schedule::new(r.attitude, 1),
            Schedule::new(r.raw_imu, 2),
        ];
        let outage_us = opts
            .outages
            .iter()
            .map(|&(a, b)| ((a * 1e6).round() as u64, (b * 1e6).round() as u64))
            .collect();
        let autopilot = match opts.autopilot {
            AutopilotKind::Simple => None,
            AutopilotKind::Ekf3 => {
                let mut seeds = Stream::Autopilot.rng(seed);
                let params = opts.ekf3.clone().unwrap_or_else(|| scenario.ekf3_params());
                Some(ModelledAutopilot {
                    ekf: Ekf3Yaw::new(params, seeds.next_u64()),
                    gyro_bias: match opts.gyro {
                        GyroError::Sitl => GyroBias::sitl(SitlDrift::DEFAULT, seeds.next_u64()),
                        GyroError::Walk { rad_s_sqrt_s } => {
                            GyroBias::new(0.0, rad_s_sqrt_s, seeds.next_u64())
                        }
                    },
                    last_attitude: Attitude {
                        roll_rad: 0.0,
                        pitch_rad: 0.0,
                        yaw_rad: 0.0,
                        rollspeed_rad_s: 0.0,
                        pitchspeed_rad_s: 0.0,
                        yawspeed_rad_s: 0.0,
                    },
                })
            }
        };
        let timed_mag = opts.mag_rate_hz.map(|hz| {
            let period = (f64::from(TICK_HZ) / hz).round().max(1.0) as u64;
            TimedMag {
                schedule: Schedule { period, phase: 0 },
                delay_us: (opts.mag_delay_ms * 1e3).round() as u64,
                queue: VecDeque::new(),
                reported: None,
            }
        });
        let jitter = Stream::Jitter.rng(seed);
        Ok(Simulator {
            opts: opts.clone(),
            spec,
            field,
            geo,
            start_us,
            boot0_us: (spec.boot_offset_s * 1e6).round() as u64,
            ticks: (seconds * f64::from(TICK_HZ)).round().max(1.0) as u64,
            tick: 0,
            traj_rng,
            mag_rng,
            imu_rng,
            att_rng,
            gps_rng,
            outage_rng,
            power_rng,
            jitter,
            mag,
            imu,
            vehicle,
            att_est,
            ekf,
            gps,
            battery,
            schedules,
            outage_us,
            autopilot,
            timed_mag,
            replies: Vec::new(),
            last_us: None,
            seq: 0,
            bytes: 0,
            records: 0,
            counts: BTreeMap::new(),
            raw_err: ErrStats::default(),
            att_err: ErrStats::default(),
            sectors: [0; 12],
            moving_samples: 0,
            distance: 0.0,
            current_range: None,
            no_fix: 0,
            now: SimNow {
                t_s: 0.0,
                boot_us: 0,
                true_yaw_rad: 0.0,
                gps_out: false,
            },
        })
    }

    /// Ticks left to run.
    pub fn remaining_ticks(&self) -> u64 {
        self.ticks - self.tick
    }

    pub fn now(&self) -> SimNow {
        self.now
    }

    /// UNIX µs of the first record.
    pub fn start_unix_us(&self) -> u64 {
        self.start_us
    }

    /// UNIX µs minus autopilot uptime µs: the same for every record (a
    /// record's transport jitter aside).
    pub fn unix_minus_boot_us(&self) -> i64 {
        i64::try_from(self.start_us).unwrap_or(i64::MAX) - i64::try_from(self.boot0_us).unwrap_or(0)
    }

    /// The EKF3 model's state; `None` with the simple autopilot.
    pub fn autopilot_status(&self) -> Option<Ekf3Status> {
        self.autopilot.as_ref().map(|a| a.ekf.status())
    }

    /// The timestamp the next record will carry: start + sim time + a small
    /// non-negative delay (none for the very first record), never earlier
    /// than the previous one.
    fn stamp(&mut self) -> u64 {
        let delay = (self.jitter.next_f64() * 1200.0) as u64;
        let nominal = self.start_us + self.tick * TICK_US;
        match self.last_us {
            None => nominal,
            Some(last) => last.max(nominal + delay),
        }
    }

    fn emit(&mut self, name: &str, msg: &MavMessage, out: &mut Vec<(u64, Frame)>) {
        let ts = self.stamp();
        self.emit_at(ts, name, msg, out);
    }

    /// Runs one tick and appends its records to `out`; false once the run is
    /// over (nothing appended).
    pub fn step(&mut self, out: &mut Vec<(u64, Frame)>) -> bool {
        if self.tick >= self.ticks {
            return false;
        }
        let tick = self.tick;
        let truth = self.vehicle.advance(DT, &mut self.traj_rng);
        let t_s = truth.t_s;
        let out_now = in_windows(&self.opts.outages, t_s);
        self.mag.step_drift(&mut self.mag_rng);
        self.att_est
            .step(DT, out_now, &mut self.att_rng, &mut self.outage_rng);
        self.ekf
            .step(DT, out_now, &mut self.gps_rng, &mut self.outage_rng);
        self.gps.step(&mut self.gps_rng);
        self.battery.step(truth.current_a, DT);
        self.distance += truth.vel_ned_m_s.norm() * DT;
        if self.battery.has_current() {
            let c = truth.current_a;
            self.current_range = Some(match self.current_range {
                None => [c, c],
                Some([lo, hi]) => [lo.min(c), hi.max(c)],
            });
        }
        let boot_us = self.boot0_us + tick * TICK_US;
        let boot_ms = u32::try_from(boot_us / 1000).unwrap_or(u32::MAX);
        self.now = SimNow {
            t_s,
            boot_us,
            true_yaw_rad: truth.yaw(),
            gps_out: out_now,
        };

        let [hb, sys, gps_s, gpi, att, imu_s] = self.schedules;
        // Untimed, every RAW_IMU carries a fresh sample, which is also the
        // autopilot's compass sample.
        let fresh = (self.timed_mag.is_none() && imu_s.due(tick)).then(|| self.measure_mag(&truth));
        let compass = match fresh {
            Some(mq) => Some(self.heading_of(mq, &truth)),
            None => self.sample_timed_mag(tick, boot_us, &truth),
        };
        self.step_autopilot(&truth, out_now, compass);

        for msg in std::mem::take(&mut self.replies) {
            let name = match &msg {
                MavMessage::COMMAND_ACK(_) => "COMMAND_ACK",
                MavMessage::STATUSTEXT(_) => "STATUSTEXT",
                _ => "OTHER",
            };
            self.emit(name, &msg, out);
        }
        if hb.due(tick) {
            let mut shown = truth;
            if let Some(a) = &self.autopilot {
                shown.armed = a.ekf.status().armed;
            }
            let msg = MavMessage::HEARTBEAT(telemetry::heartbeat(self.spec.mav_type, &shown));
            self.emit("HEARTBEAT", &msg, out);
        }
        if sys.due(tick) {
            let measured = truth.current_a + 0.1 * self.power_rng.normal();
            let load = 180 + (self.power_rng.next_f64() * 120.0) as u16;
            let msg = MavMessage::SYS_STATUS(telemetry::sys_status(
                &self.battery,
                measured,
                out_now,
                load,
            ));
            self.emit("SYS_STATUS", &msg, out);
        }
        if gps_s.due(tick) {
            // The fix follows the record's own timestamp, so stamp first.
            let ts = self.stamp();
            let rel = ts - self.start_us;
            let fixless = self.outage_us.iter().any(|&(a, b)| rel >= a && rel < b);
            self.no_fix += u64::from(fixless);
            let data = self.gps.message(
                &truth,
                &self.geo,
                self.spec.geoid_m,
                boot_us,
                t_s,
                fixless,
                &mut self.gps_rng,
            );
            self.emit_at(ts, "GPS_RAW_INT", &MavMessage::GPS_RAW_INT(data), out);
        }
        if gpi.due(tick) {
            let yaw_est = match &self.autopilot {
                Some(a) => a.last_attitude.yaw_rad,
                None => truth.euler_rad[2] + self.att_est.errors()[2],
            };
            let data = self.ekf.message(&truth, &self.geo, boot_ms, yaw_est);
            self.emit(
                "GLOBAL_POSITION_INT",
                &MavMessage::GLOBAL_POSITION_INT(data),
                out,
            );
        }
        if att.due(tick) {
            let data = match &self.autopilot {
                Some(a) => attitude_message(&a.last_attitude, boot_ms),
                None => {
                    telemetry::attitude(&truth, self.att_est.errors(), boot_ms, &mut self.att_rng)
                }
            };
            self.att_err
                .add(angle::diff(f64::from(data.yaw), truth.yaw()).to_degrees());
            self.emit("ATTITUDE", &MavMessage::ATTITUDE(data), out);
            let data = telemetry::simstate(&truth, &self.geo);
            self.emit("SIMSTATE", &MavMessage::SIMSTATE(data), out);
        }
        if imu_s.due(tick) {
            let (acc, mut gyro) = self.imu.measure(&truth, &mut self.imu_rng);
            if let Some(a) = &self.autopilot {
                gyro += Vector3::from(a.gyro_bias.rad_s()) * 1000.0;
            }
            let mq = match (fresh, self.timed_mag.as_mut()) {
                (Some(mq), _) => mq,
                (None, Some(tm)) => tm.report(boot_us).unwrap_or([0; 3]),
                (None, None) => [0; 3],
            };
            let heading = self.heading_of(mq, &truth);
            self.raw_err
                .add(angle::diff(heading, truth.yaw()).to_degrees());
            if truth.ground_speed() > 1.0 || truth.body_rates().z.abs() > 0.2 {
                self.moving_samples += 1;
                self.sectors[angle::sector(truth.yaw(), 12)] += 1;
            }
            // IMU warm-up: 38 °C at boot towards 46 °C.
            let temp_c = 46.0 - 8.0 * (-(boot_us as f64) * 1e-6 / 300.0).exp();
            let data =
                telemetry::raw_imu(boot_us, acc, gyro, mq, telemetry::to_i16(temp_c * 100.0));
            self.emit("RAW_IMU", &MavMessage::RAW_IMU(data), out);
        }
        self.tick += 1;
        true
    }

    /// Writes a record stamped `ts` (from [`Self::stamp`]).
    fn emit_at(&mut self, ts: u64, name: &str, msg: &MavMessage, out: &mut Vec<(u64, Frame)>) {
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: self.seq,
        };
        let frame = Frame::encode(MavlinkVersion::V2, header, msg);
        self.seq = self.seq.wrapping_add(1);
        self.last_us = Some(ts);
        self.bytes += 8 + frame.as_bytes().len() as u64;
        self.records += 1;
        *self.counts.entry(name.to_string()).or_insert(0) += 1;
        out.push((ts, frame));
    }

    /// The reported field for the truth now, quantised as RAW_IMU carries it.
    fn measure_mag(&mut self, truth: &Truth) -> [i16; 3] {
        let extra: Vector3<f64> = self
            .opts
            .anomalies
            .iter()
            .map(|a| a.field_ned_mg(truth.t_s))
            .sum();
        let b_body =
            kinematics::body_to_ned(truth.euler_rad).transpose() * (self.field.ned_mg + extra);
        let m = self.mag.measure(b_body, truth.current_a, &mut self.mag_rng);
        [
            telemetry::to_i16(m.x),
            telemetry::to_i16(m.y),
            telemetry::to_i16(m.z),
        ]
    }

    /// The tilt-compensated heading of a reported field with the true roll
    /// and pitch, plus the WMM declination.
    fn heading_of(&self, mq: [i16; 3], truth: &Truth) -> f64 {
        let mf = Vector3::new(f64::from(mq[0]), f64::from(mq[1]), f64::from(mq[2]));
        let [roll, pitch, _] = truth.euler_rad;
        tilt_compensated_heading(mf, roll, pitch) + self.field.declination_rad
    }

    /// A compass sample on the magnetometer's own clock, when one is due:
    /// queued for RAW_IMU, and its heading for the autopilot, which knows
    /// its own compass timing.
    fn sample_timed_mag(&mut self, tick: u64, boot_us: u64, truth: &Truth) -> Option<f64> {
        if !self
            .timed_mag
            .as_ref()
            .is_some_and(|tm| tm.schedule.due(tick))
        {
            return None;
        }
        let mq = self.measure_mag(truth);
        if let Some(tm) = self.timed_mag.as_mut() {
            tm.queue.push_back((boot_us, mq));
        }
        Some(self.heading_of(mq, truth))
    }

    fn step_autopilot(&mut self, truth: &Truth, gps_out: bool, compass: Option<f64>) {
        let fixed_bias = self.imu.gyro_bias_mrad_s * 1e-3;
        let Some(a) = self.autopilot.as_mut() else {
            return;
        };
        let walk = a.gyro_bias.step(DT);
        let rates = truth.body_rates();
        let acc = truth.acc_ned_m_s2;
        let [roll, pitch, yaw] = truth.euler_rad;
        let input = StepInput {
            t_s: truth.t_s,
            true_roll_rad: roll,
            true_pitch_rad: pitch,
            true_yaw_rad: angle::wrap_pi(yaw),
            true_body_rates_rad_s: [rates.x, rates.y, rates.z],
            gyro_rad_s: [
                rates.x + fixed_bias.x + walk[0],
                rates.y + fixed_bias.y + walk[1],
                rates.z + fixed_bias.z + walk[2],
            ],
            compass_yaw_rad: compass,
            gps_healthy: !gps_out,
            horizontal_accel_m_s2: acc.x.hypot(acc.y),
        };
        a.last_attitude = a.ekf.step(&input);
    }

    /// An arm request now (as MAV_CMD_COMPONENT_ARM_DISARM would make):
    /// the simple autopilot always arms; the EKF3 model checks VisOdom and,
    /// refusing, sends ArduPilot's STATUSTEXT with the next records.
    ///
    /// # Errors
    /// The model's refusal.
    pub fn arm_request(&mut self) -> Result<(), ArmRefusal> {
        let Some(a) = self.autopilot.as_mut() else {
            return Ok(());
        };
        let r = a.ekf.on_arm_request();
        if let Err(why) = r {
            self.replies
                .push(statustext(MavSeverity::MAV_SEVERITY_CRITICAL, why.text()));
        }
        r
    }

    /// A message from the companion, at the current time: headings go to
    /// the autopilot model, commands are acknowledged (with the next
    /// records). Returns what became of a heading, if it was one.
    pub fn on_message(&mut self, header: &MavHeader, msg: &MavMessage) -> Option<VpeOutcome> {
        let t_s = self.now.t_s;
        match msg {
            MavMessage::VISION_POSITION_ESTIMATE(v) => {
                let a = self.autopilot.as_mut()?;
                let c = v.covariance.map(f64::from);
                let covariance = if v.covariance.iter().all(|&x| x == 0.0) {
                    // A zeroed extension is what MAVLink 2 sends when it was left out.
                    None
                } else {
                    Some(c)
                };
                Some(a.ekf.on_vpe(&Vpe {
                    t_s,
                    x_m: f64::from(v.x),
                    y_m: f64::from(v.y),
                    z_m: f64::from(v.z),
                    roll_rad: f64::from(v.roll),
                    pitch_rad: f64::from(v.pitch),
                    yaw_rad: f64::from(v.yaw),
                    covariance,
                }))
            }
            MavMessage::ODOMETRY(o) => {
                let a = self.autopilot.as_mut()?;
                Some(a.ekf.on_odometry(&Odometry {
                    t_s,
                    frame_id: o.frame_id as u8,
                    child_frame_id: o.child_frame_id as u8,
                    quality: o.quality,
                    x_m: f64::from(o.x),
                    y_m: f64::from(o.y),
                    z_m: f64::from(o.z),
                    q: o.q.map(f64::from),
                    pose_covariance: o.pose_covariance.map(f64::from),
                }))
            }
            MavMessage::COMMAND_LONG(c) => {
                let result = match c.command {
                    MavCmd::MAV_CMD_SET_EKF_SOURCE_SET => match self.autopilot.as_mut() {
                        Some(a) => match a.ekf.on_set_source_set(c.param1) {
                            CommandResult::Accepted => MavResult::MAV_RESULT_ACCEPTED,
                            CommandResult::Failed => MavResult::MAV_RESULT_FAILED,
                        },
                        None => MavResult::MAV_RESULT_ACCEPTED,
                    },
                    // The rates stay the scenario's; accepting is what
                    // ArduPilot does for the messages asked for.
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => MavResult::MAV_RESULT_ACCEPTED,
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if c.param1 == 1.0 => {
                        match self.arm_request() {
                            Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
                            Err(_) => MavResult::MAV_RESULT_FAILED,
                        }
                    }
                    _ => MavResult::MAV_RESULT_UNSUPPORTED,
                };
                self.replies.push(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result,
                    progress: 0,
                    result_param2: 0,
                    target_system: header.system_id as u8,
                    target_component: header.component_id,
                }));
                None
            }
            _ => None,
        }
    }

    /// What the run wrote and the truth behind it.
    pub fn summary(&self) -> SimSummary {
        let covered = self
            .sectors
            .iter()
            .filter(|&&n| self.moving_samples > 0 && n as f64 >= 0.02 * self.moving_samples as f64)
            .count() as u32;
        let mag = &self.mag;
        let s = mag.s;
        SimSummary {
            scenario: self.opts.scenario,
            seed: self.opts.seed,
            records: self.records,
            bytes: self.bytes,
            duration_s: self.tick as f64 / f64::from(TICK_HZ),
            start_unix_us: self.start_us,
            boot_offset_ms: self.boot0_us / 1000,
            messages: self.counts.clone(),
            laps: self.vehicle.progress(),
            distance_m: self.distance,
            heading_sectors_covered: covered,
            raw_error_rms_deg: self.raw_err.rms(),
            raw_error_max_deg: self.raw_err.max,
            raw_error_mean_deg: self.raw_err.mean(),
            attitude_yaw_error_rms_deg: self.att_err.rms(),
            attitude_yaw_error_max_deg: self.att_err.max,
            lat_deg: self.spec.lat_deg,
            lon_deg: self.spec.lon_deg,
            alt_msl_m: self.spec.alt_msl_m,
            declination_deg: self.field.declination_rad.to_degrees(),
            inclination_deg: self.field.inclination_rad.to_degrees(),
            field_ned_mgauss: to_array(self.field.ned_mg),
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
            gyro_bias_mrad_s: to_array(self.imu.gyro_bias_mrad_s),
            accel_bias_mg: to_array(self.imu.accel_bias_mg),
            current_a_range: self.current_range,
            outages: self.opts.outages.clone(),
            anomalies: self.opts.anomalies.clone(),
            gps_no_fix_records: self.no_fix,
        }
    }
}

fn attitude_message(a: &Attitude, time_boot_ms: u32) -> ATTITUDE_DATA {
    ATTITUDE_DATA {
        time_boot_ms,
        roll: a.roll_rad as f32,
        pitch: a.pitch_rad as f32,
        yaw: a.yaw_rad as f32,
        rollspeed: a.rollspeed_rad_s as f32,
        pitchspeed: a.pitchspeed_rad_s as f32,
        yawspeed: a.yawspeed_rad_s as f32,
    }
}

fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.into(),
        id: 0,
        chunk_seq: 0,
    })
}
