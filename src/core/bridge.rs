//! The bridge core, sans-I/O: one function takes a timestamped MAVLink message
//! and returns the messages to send. Replay, the live link and the tests drive
//! this same code, so what replay measures is what flies.
//!
//! Time inside comes from the messages (the autopilot's boot time mapped by
//! [`BootClock`]); the record or arrival time is used only for the date (the
//! magnetic model), for forced outage windows, and to bridge a reboot.

use std::collections::VecDeque;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use crate::config::Config;
use crate::core::following::FollowingCheck;
use crate::core::notices::{Facts, Narrator, Notice};
use crate::core::output::{self, Firmware, Transmit};
use crate::core::state::{BridgeState, StateError, FORMAT_VERSION};
use crate::core::telemetry::{self, BootClock, CompassId, ImuSample, MagSample, Telemetry};
use crate::estimator::ageing::Ageing;
use crate::estimator::align::{Attitude, AttitudeHistory, Lookup};
use crate::estimator::angle;
use crate::estimator::anomaly::{self, AnomalyDetector, Verdict};
use crate::estimator::base_choice::BaseChoice;
use crate::estimator::compensator::{self, CompInput, Compensator, Estimate};
use crate::estimator::fusion::HeadingFusion;
use crate::estimator::gps::{GpsFail, GpsHealth, GpsState};
use crate::estimator::heading::{self, field_is_plausible, EarthField};
use crate::estimator::inertial::Inertial;
use crate::estimator::mag_timing;
use crate::estimator::propagation::{BaseTrack, Check};
use crate::estimator::readiness::{NotReady, Readiness};
use crate::estimator::reference::TrainingReference;
use crate::estimator::reference_guard::{PositionGuard, PositionSource, ReferenceGuard};
use crate::estimator::tilt::TiltChoice;
use crate::estimator::wavelet::WaveletDenoiser;

/// A message for the autopilot.
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    pub header: MavHeader,
    pub msg: MavMessage,
}

/// One magnetometer sample as the core saw it: for reports, CSV and plots.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagEvent {
    pub t_s: f64,
    /// Raw true heading: tilt-compensated magnetic heading plus declination.
    pub raw_rad: f64,
    /// The model's prediction before it learned from this sample.
    pub compensated: Estimate,
    /// ATTITUDE yaw interpolated to the sample's time.
    pub reference_rad: f64,
    /// The roll and pitch the field was levelled with, and whose they were.
    pub tilt: TiltChoice,
    pub gps: GpsState,
    pub trained: bool,
    /// What the anomaly check made of this sample's field.
    pub anomaly: Verdict,
}

/// What the core reports to an observer (replay's evaluator, the status line).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    Mag(MagEvent),
    /// An attitude arrived (core time, yaw).
    Attitude {
        t_s: f64,
        yaw_rad: f64,
    },
    /// The simulator's true attitude arrived (evaluation only).
    Truth {
        t_s: f64,
        roll_rad: f64,
        pitch_rad: f64,
        yaw_rad: f64,
    },
    /// GPS health changed; `ready` says whether heading will be sent.
    Gps {
        t_s: f64,
        state: GpsState,
        reason: Option<GpsFail>,
        ready: Result<(), NotReady>,
    },
    /// A heading was sent.
    Sent {
        t_s: f64,
        yaw_rad: f64,
        variance_rad2: f64,
    },
    /// Input the training gate refused (each is also counted in [`Counters`]).
    Refused {
        t_s: f64,
        why: Refusal,
    },
}

/// Why the training gate refused a sample or a report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// A magnetometer sample whose magnitude is not a compass reading.
    ImplausibleField { magnitude_mgauss: f64 },
    /// An ATTITUDE whose yaw moved `unexplained_rad` more than its yaw rate says.
    AttitudeJump { unexplained_rad: f64 },
    /// A training sample inside the time around an attitude jump.
    SuspectReference,
    /// A lasting reference step, judged against the magnetometer.
    ReferenceStep { step_rad: f64, followed: bool },
    /// A GPS position `distance_m` from the previous one, `dt_s` later.
    GpsJump { distance_m: f64, dt_s: f64 },
    /// A training sample while GPS positions were jumping.
    SuspectGps,
    /// A training sample whose reference yaw was less certain than allowed.
    UncertainReference { sigma_rad: f64 },
}

/// Receives the core's events. The default does nothing.
pub trait Observer {
    fn event(&mut self, _e: &Event) {}
}

/// An observer that ignores everything.
pub struct NoObserver;
impl Observer for NoObserver {}

/// Counts of what came in and what was done with it.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Counters {
    /// Messages from the autopilot that the bridge reads.
    pub telemetry: u64,
    /// Messages from other systems or components, ignored.
    pub foreign: u64,
    /// Messages before the autopilot was identified by its heartbeat.
    pub before_autopilot: u64,
    /// Magnetometer samples of the selected compass.
    pub mag_samples: u64,
    pub mag_skipped_no_attitude: u64,
    pub mag_skipped_no_declination: u64,
    pub mag_skipped_invalid: u64,
    pub training_samples: u64,
    pub training_rejected: u64,
    /// Samples with GPS healthy not trained on: their field was anomalous.
    pub training_skipped_anomaly: u64,
    /// Magnetometer samples whose variance was inflated, or whose heading
    /// was withheld, for a magnetic anomaly.
    pub anomaly_inflated: u64,
    pub anomaly_stopped: u64,
    pub sent: u64,
    /// ODOMETRY keep-alives sent (ArduPilot, before the heading is earned).
    pub keepalive_sent: u64,
    /// STATUSTEXT notices and NAMED_VALUE_FLOAT values sent.
    pub notices_sent: u64,
    pub values_sent: u64,
    pub reboots: u32,
    /// Magnetometer samples skipped because the field's magnitude is not a
    /// compass reading (near zero, or far beyond the Earth's field).
    pub mag_skipped_implausible_field: u64,
    /// ATTITUDE yaw increments that the autopilot's own yaw rate does not
    /// explain (a glitch, or a reset of its yaw).
    pub attitude_jumps: u64,
    /// Training samples refused because the reference yaw around them jumped
    /// (or a lasting step was still being judged).
    pub training_skipped_attitude_jump: u64,
    /// Lasting reference steps the magnetometer agreed with (followed), and
    /// those it did not (taken out of the reference from then on).
    pub reference_steps_followed: u64,
    pub reference_steps_ignored: u64,
    /// GPS positions (GPS_RAW_INT or GLOBAL_POSITION_INT) further from the
    /// previous one than the vehicle could have gone: not used.
    pub gps_position_jumps: u64,
    /// Training samples refused because GPS positions were jumping.
    pub training_skipped_gps_jump: u64,
    /// Magnetometer vectors identical to the previous one: the compass had
    /// not been read again, not a new sample.
    pub mag_repeated: u64,
    /// Training samples refused because the reference yaw (ATTITUDE with the
    /// compass-free yaws) was less certain than `training.max_reference_sigma_deg`.
    pub training_skipped_reference_sigma: u64,
}

/// A magnetometer sample waiting for an attitude that brackets it.
#[derive(Debug, Clone, Copy)]
struct PendingMag {
    /// When the field was measured: its stamp less the magnetometer's delay.
    t_s: f64,
    stamp_s: f64,
    field: [f64; 3],
}

/// The sans-I/O bridge.
pub struct Bridge {
    cfg: Config,
    clock: BootClock,
    autopilot: Option<(u8, u8)>,
    raw_imu_seen: bool,
    attitudes: AttitudeHistory,
    latest_attitude: Option<telemetry::AttitudeSample>,
    latest_attitude_t_s: f64,
    pending: VecDeque<PendingMag>,
    gps: GpsHealth,
    position: Option<(f64, f64, f64)>,
    earth: Option<(EarthField, f64, f64, f64)>,
    current_a: Option<f64>,
    model: Box<dyn Compensator>,
    readiness: Readiness,
    denoisers: Option<[WaveletDenoiser; 3]>,
    fusion: HeadingFusion,
    /// How fast the model's error grows untrained, measured while training.
    ageing: Ageing,
    anomaly: AnomalyDetector,
    /// The newest sample's field was anomalous beyond the stop margin: no heading.
    anomaly_stop: bool,
    next_send_s: f64,
    sequence: u8,
    reset_counter: u8,
    first_recv_us: Option<u64>,
    recv_us: u64,
    forced_outages: Vec<(f64, f64)>,
    counters: Counters,
    /// The compass whose samples the model is trained on.
    compass_in_use: Option<CompassId>,
    /// A restored state's vehicle and compass, until the first heartbeat and
    /// magnetometer sample confirm them (or, differing, make it start fresh).
    expect_system_id: Option<u8>,
    expect_compass: Option<CompassId>,
    /// Whether ATTITUDE's yaw is fit to train on.
    reference: ReferenceGuard,
    /// Whether GPS positions were jumping (then the yaw is not trained on).
    positions: PositionGuard,
    /// The yaw the fused heading is carried with.
    /// The autopilot's firmware, from its heartbeat.
    firmware: Option<Firmware>,
    narrator: Narrator,
    following: FollowingCheck,
    /// σ of the last heading sent, degrees.
    last_sigma_deg: Option<f64>,
    /// A heading went out in an outage while handling the current message.
    sent_in_outage: bool,
    /// The attitude time last given to the following check.
    followed_attitude_t_s: f64,
    base: BaseTrack,
    /// Whether ATTITUDE or the gyro carries the fused heading while GPS is healthy.
    base_choice: BaseChoice,
    /// Tilt, gyro yaw, compass-free yaws and the magnetometer's timing.
    inertial: Inertial,
    /// ATTITUDE checked against the compass-free yaws: what is trained on.
    training: TrainingReference,
}

impl Bridge {
    /// A fresh bridge with an untrained model.
    pub fn new(cfg: &Config) -> Self {
        Bridge {
            cfg: cfg.clone(),
            clock: BootClock::default(),
            autopilot: (cfg.input.system_id != 0 && cfg.input.component_id != 0)
                .then_some((cfg.input.system_id, cfg.input.component_id)),
            raw_imu_seen: false,
            attitudes: AttitudeHistory::new(cfg.input.max_attitude_age_s),
            latest_attitude: None,
            latest_attitude_t_s: f64::NEG_INFINITY,
            pending: VecDeque::with_capacity(Self::MAX_PENDING),
            gps: GpsHealth::new(&cfg.gps),
            position: None,
            earth: None,
            current_a: None,
            model: compensator::build(&cfg.compensator),
            readiness: Readiness::new(&cfg.readiness),
            // The window is checked when the config is validated.
            denoisers: if cfg.input.wavelet {
                let w = cfg.input.wavelet_window;
                match (
                    WaveletDenoiser::new(w),
                    WaveletDenoiser::new(w),
                    WaveletDenoiser::new(w),
                ) {
                    (Ok(x), Ok(y), Ok(z)) => Some([x, y, z]),
                    _ => None,
                }
            } else {
                None
            },
            fusion: HeadingFusion::new(cfg.output.fusion_tau_s),
            ageing: Ageing::default(),
            anomaly: AnomalyDetector::new(&cfg.anomaly),
            anomaly_stop: false,
            next_send_s: f64::NEG_INFINITY,
            sequence: 0,
            reset_counter: 0,
            first_recv_us: None,
            recv_us: 0,
            forced_outages: Vec::new(),
            counters: Counters::default(),
            compass_in_use: None,
            expect_system_id: None,
            expect_compass: None,
            reference: ReferenceGuard::default(),
            positions: PositionGuard::default(),
            firmware: None,
            narrator: Narrator::default(),
            following: FollowingCheck::default(),
            last_sigma_deg: None,
            sent_in_outage: false,
            followed_attitude_t_s: f64::NEG_INFINITY,
            base: BaseTrack::default(),
            base_choice: BaseChoice::default(),
            inertial: Inertial::new(
                cfg.input.mag_delay_ms.map(|ms| ms * 1e-3),
                cfg.training.gps_velocity_delay_ms * 1e-3,
            ),
            training: TrainingReference::new(&cfg.training),
        }
    }

    /// What the bridge learned and needs to produce a heading without GPS.
    pub fn snapshot(&self) -> BridgeState {
        BridgeState {
            version: FORMAT_VERSION,
            saved_unix_s: self.recv_us as f64 * 1e-6,
            system_id: self.autopilot.map(|a| a.0).or(self.expect_system_id),
            compass: self.compass_in_use.or(self.expect_compass),
            model: self.model.save(),
            readiness: self.readiness.clone(),
            position: self.position,
            earth: self.earth,
            reset_counter: self.reset_counter,
        }
    }

    /// A bridge that goes on from a saved state: a ready model sends heading
    /// as soon as a magnetometer sample arrives while GPS is not healthy. The
    /// state is for one vehicle and one compass; it is dropped (the bridge
    /// starts fresh, with a log line) when the autopilot's heartbeat or the
    /// first magnetometer sample shows another.
    ///
    /// # Errors
    /// Another format version, or a model that does not fit `cfg`.
    pub fn restore(cfg: &Config, st: BridgeState) -> Result<Bridge, StateError> {
        if st.version != FORMAT_VERSION {
            return Err(StateError::WrongVersion(st.version));
        }
        let model = compensator::restore(&cfg.compensator, st.model)?;
        let mut b = Bridge::new(cfg);
        b.model = model;
        b.readiness = st.readiness.reconfigured(&cfg.readiness);
        b.position = st
            .position
            .filter(|&(lat, lon, alt)| lat.abs() <= 90.0 && lon.abs() <= 180.0 && alt.is_finite());
        b.earth = st
            .earth
            .filter(|e| e.0.declination_rad.is_finite() && e.1.is_finite() && e.2.is_finite());
        b.reset_counter = st.reset_counter;
        b.expect_system_id = st.system_id;
        b.expect_compass = st.compass;
        b.check_vehicle();
        Ok(b)
    }

    /// Drops a restored state trained on another autopilot.
    fn check_vehicle(&mut self) {
        let (Some(want), Some((have, _))) = (self.expect_system_id, self.autopilot) else {
            return;
        };
        self.expect_system_id = None;
        if want != have {
            self.forget(&format!(
                "saved state is for system id {want}, the autopilot is {have}"
            ));
        }
    }

    /// Starts fresh: the model, readiness and the place it was learned at.
    fn forget(&mut self, why: &str) {
        tracing::warn!("{why}: starting fresh");
        self.reset_model();
        self.position = None;
        self.earth = None;
        self.expect_system_id = None;
        self.expect_compass = None;
    }

    const MAX_PENDING: usize = 64;

    /// GPS counts as lost inside these windows (seconds from the first
    /// record), whatever GPS_RAW_INT says: how logs with good GPS test outages.
    pub fn set_forced_outages(&mut self, windows: Vec<(f64, f64)>) {
        self.forced_outages = windows;
    }

    pub fn counters(&self) -> Counters {
        Counters {
            reboots: self.clock.reboots,
            ..self.counters.clone()
        }
    }

    /// The autopilot's (system, component) id, once its heartbeat is seen
    /// (or as configured): where commands go and whose system id we adopt.
    pub fn autopilot(&self) -> Option<(u8, u8)> {
        self.autopilot
    }

    pub fn gps_state(&self) -> GpsState {
        self.gps.state()
    }

    pub fn readiness(&self) -> Result<(), NotReady> {
        self.readiness.verdict()
    }

    /// RMS of the recent pre-update innovations, degrees.
    pub fn innovation_rms_deg(&self) -> Option<f64> {
        self.readiness.innovation_rms_rad().map(f64::to_degrees)
    }

    /// What the model has learned about the magnetometer, if it models the field.
    pub fn calibration(&self) -> Option<compensator::field::Calibration> {
        self.model.calibration()
    }

    /// What is known of the magnetometer's delay behind its stamp.
    pub fn mag_delay(&self) -> mag_timing::DelayEstimate {
        self.inertial.mag_delay()
    }

    /// The magnetometer delay in use, ms.
    pub fn mag_delay_ms(&self) -> f64 {
        self.inertial.mag_delay_ms()
    }

    pub fn model_name(&self) -> &'static str {
        self.model.name()
    }

    /// Seconds from the first record to `recv_us`.
    pub fn log_time_s(&self, recv_us: u64) -> f64 {
        recv_us.saturating_sub(self.first_recv_us.unwrap_or(recv_us)) as f64 * 1e-6
    }

    /// Core time now (the newest message time).
    pub fn now_s(&self) -> f64 {
        self.clock.now_s()
    }

    fn forced(&self) -> bool {
        let s = self.log_time_s(self.recv_us);
        self.forced_outages.iter().any(|&(a, b)| s >= a && s < b)
    }

    /// Feeds one message received at `recv_us` (UNIX µs: the tlog record time
    /// or the arrival time) and appends what should be sent to `out`.
    pub fn handle(
        &mut self,
        recv_us: u64,
        header: &MavHeader,
        msg: &MavMessage,
        out: &mut Vec<Outgoing>,
        obs: &mut dyn Observer,
    ) {
        self.first_recv_us.get_or_insert(recv_us);
        self.recv_us = recv_us;
        let tel = telemetry::from_mavlink(header, msg);
        let imu = telemetry::imu_from_mavlink(msg);
        if tel.is_none() && imu.is_none() {
            return;
        }
        if let Some(Telemetry::Heartbeat(hb)) = &tel {
            if self.autopilot.is_none()
                && hb.is_autopilot
                && (self.cfg.input.system_id == 0 || self.cfg.input.system_id == hb.system_id)
                && (self.cfg.input.component_id == 0
                    || self.cfg.input.component_id == hb.component_id)
            {
                self.autopilot = Some((hb.system_id, hb.component_id));
                self.firmware = Some(if hb.is_ardupilot {
                    Firmware::ArduPilot
                } else if hb.is_px4 {
                    Firmware::Px4
                } else {
                    Firmware::Other
                });
                self.inertial.set_vehicle(hb.vehicle);
                self.check_vehicle();
            }
        }
        match self.autopilot {
            None => {
                self.counters.before_autopilot += 1;
                return;
            }
            Some((s, c)) if header.system_id != s as u32 || header.component_id != c => {
                self.counters.foreign += 1;
                return;
            }
            Some(_) => {}
        }
        self.counters.telemetry += 1;
        if let Some((id, imu)) = imu {
            self.on_imu(id, imu);
        }
        match tel {
            None | Some(Telemetry::Heartbeat(_)) => {}
            Some(Telemetry::Attitude(a)) => self.on_attitude(a, obs),
            Some(Telemetry::Mag(m)) => self.on_mag(m, obs),
            Some(Telemetry::Gps(g)) => {
                let forced = self.forced();
                let was = self.gps.state();
                let verdict = self.gps.on_report(self.clock.now_s(), &g, forced);
                let reference = self.latest_attitude.map(|a| a.yaw_rad);
                self.inertial.on_gps(self.clock.now_s(), &g, reference);
                if g.fix_type >= 2 && (g.lat_deg != 0.0 || g.lon_deg != 0.0) {
                    self.on_position(PositionSource::GpsRaw, g.lat_deg, g.lon_deg, g.alt_m, obs);
                }
                self.gps_changed(was, verdict.err(), obs);
            }
            Some(Telemetry::Position(p)) => {
                if p.lat_deg != 0.0 || p.lon_deg != 0.0 {
                    self.on_position(
                        PositionSource::GlobalPosition,
                        p.lat_deg,
                        p.lon_deg,
                        p.alt_m,
                        obs,
                    );
                }
            }
            Some(Telemetry::Battery { current_a }) => self.current_a = Some(current_a),
            Some(Telemetry::Truth(t)) => obs.event(&Event::Truth {
                t_s: self.clock.now_s(),
                roll_rad: t.roll_rad,
                pitch_rad: t.pitch_rad,
                yaw_rad: t.yaw_rad,
            }),
        }
        let was = self.gps.state();
        let reason = self.gps.on_time(self.clock.now_s(), self.forced());
        self.gps_changed(was, reason, obs);
        self.maybe_send(out, obs);
        self.narrate(out);
    }

    fn gps_changed(&mut self, was: GpsState, reason: Option<GpsFail>, obs: &mut dyn Observer) {
        let now = self.gps.state();
        if now == was {
            return;
        }
        let ready = self.readiness.verdict();
        let t_s = self.clock.now_s();
        match (now, &ready) {
            (GpsState::Lost, Ok(())) => {
                tracing::info!(t_s, ?reason, "GPS lost: sending compensated heading");
            }
            (GpsState::Lost, Err(why)) => {
                tracing::warn!(
                    t_s,
                    ?reason,
                    "GPS lost: no heading output, model not ready: {why}"
                );
            }
            (GpsState::Healthy, _) => tracing::info!(t_s, "GPS healthy: training"),
            _ => {}
        }
        if now == GpsState::Healthy {
            // Output stops; the next outage starts sending at once.
            self.next_send_s = f64::NEG_INFINITY;
        }
        self.switch_base(now == GpsState::Healthy);
        obs.event(&Event::Gps {
            t_s,
            state: now,
            reason,
            ready,
        });
    }

    /// The fused heading's track follows ATTITUDE while GPS is healthy and
    /// the gyro from the moment it is not (the autopilot may then be fusing
    /// what we send), each hand-over continuous at the newest ATTITUDE.
    fn switch_base(&mut self, healthy: bool) {
        let t_s = self.clock.now_s();
        let forced = self.forced();
        self.inertial.set_gps_healthy(t_s, healthy, forced);
        let Some(att) = self.latest_attitude else {
            return;
        };
        self.base_choice.reset();
        let (t_att, inertial) = (self.latest_attitude_t_s, &self.inertial);
        if healthy {
            self.base
                .to_attitude(t_att, att.yaw_rad, |a, t| inertial.carry(a, t));
        } else if self.cfg.output.carry == crate::config::Carry::Gyro {
            self.base.to_gyro(t_att, att.yaw_rad);
        }
    }

    /// While GPS is healthy, hands the fused heading's track to the gyro
    /// when ATTITUDE's yaw changes are the worse (it keeps the compass's
    /// error), and back when they are not; each hand-over is continuous.
    fn choose_base(&mut self, t_s: f64, compensated_rad: f64, attitude_yaw_rad: f64) {
        let inertial = &self.inertial;
        self.base_choice
            .observe(t_s, compensated_rad, attitude_yaw_rad, |a, b| {
                inertial.gyro_increment(a, b)
            });
        match (self.base_choice.gyro_preferred(), self.base.on_gyro()) {
            (true, false) => {
                tracing::info!(
                    t_s,
                    scores_deg = ?self.base_choice.scores_deg(),
                    "the gyro carries the heading: ATTITUDE's yaw turns with the compass"
                );
                self.base.to_gyro(t_s, attitude_yaw_rad);
            }
            (false, true) => {
                tracing::info!(t_s, "ATTITUDE carries the heading again");
                self.base
                    .to_attitude(t_s, attitude_yaw_rad, |a, t| inertial.carry(a, t));
            }
            _ => {}
        }
    }

    /// RAW_IMU's gyro and accelerometer (HIGHRES_IMU's on PX4 without one).
    fn on_imu(&mut self, id: CompassId, imu: ImuSample) {
        let wanted = id == CompassId::RawImu || (self.px4() && !self.raw_imu_seen);
        let Some(boot_s) = imu.boot_s.filter(|_| wanted) else {
            return;
        };
        let t_s = self.clock.map(boot_s, self.recv_us);
        let tilt = self.latest_attitude.map(|a| (a.roll_rad, a.pitch_rad));
        self.inertial.on_imu(t_s, &imu, tilt);
        let inertial = &self.inertial;
        self.base.maintain(t_s, |a, t| inertial.carry(a, t));
    }

    fn on_attitude(&mut self, a: telemetry::AttitudeSample, obs: &mut dyn Observer) {
        let t_s = self.clock.map(a.boot_s, self.recv_us);
        if ![a.roll_rad, a.pitch_rad, a.yaw_rad]
            .iter()
            .all(|v| v.is_finite())
        {
            return;
        }
        let hold_s = self.cfg.input.max_attitude_age_s;
        let jump = self
            .reference
            .on_attitude(t_s, a.yaw_rad, a.euler_yaw_rate_rad_s, hold_s);
        // The fused heading is carried with motion, not with the autopilot's
        // corrections: checked against the gyro without GPS, and at a jump
        // (a reset of its yaw) always; the gyro alone while the autopilot
        // realigns on a GPS that came back.
        let check = if self.gps.returning() {
            Check::Gyro
        } else if self.gps.state() != GpsState::Healthy || jump.is_some() {
            Check::Bounded
        } else {
            Check::Follow
        };
        self.base
            .propagation
            .on_attitude(t_s, a.yaw_rad, a.euler_yaw_rate_rad_s, check);
        if let Some(jump) = jump {
            self.counters.attitude_jumps += 1;
            let ready = self.readiness.verdict().is_ok();
            self.reference.on_jump(jump, ready);
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::AttitudeJump {
                    unexplained_rad: jump,
                },
            });
        }
        self.attitudes.push(Attitude {
            t_s,
            roll_rad: a.roll_rad,
            pitch_rad: a.pitch_rad,
            yaw_rad: a.yaw_rad,
        });
        self.latest_attitude = Some(a);
        self.latest_attitude_t_s = t_s;
        obs.event(&Event::Attitude {
            t_s,
            yaw_rad: a.yaw_rad,
        });
        self.drain_pending(false, obs);
    }

    fn on_mag(&mut self, m: MagSample, obs: &mut dyn Observer) {
        if m.compass == telemetry::CompassId::RawImu {
            self.raw_imu_seen = true;
        }
        if !telemetry::compass_matches(
            self.cfg.input.compass,
            m.compass,
            self.px4(),
            self.raw_imu_seen,
        ) {
            return;
        }
        if self.compass_in_use != Some(m.compass) {
            if let Some(want) = self.expect_compass.take() {
                if want != m.compass {
                    self.forget(&format!(
                        "saved state is for compass {want:?}, this one is {:?}",
                        m.compass
                    ));
                }
            }
            self.compass_in_use = Some(m.compass);
        }
        let stamp_s = match m.boot_s {
            Some(b) => self.clock.map(b, self.recv_us),
            None => self.clock.now_s(),
        };
        match self.inertial.classify_mag(stamp_s, m.field_body_mgauss) {
            mag_timing::MagSample::Repeat => {
                self.counters.mag_repeated += 1;
                return;
            }
            mag_timing::MagSample::Invalid => {
                self.counters.mag_samples += 1;
                self.counters.mag_skipped_invalid += 1;
                return;
            }
            // Held: the same field for long, a still vehicle: a sample.
            mag_timing::MagSample::Fresh | mag_timing::MagSample::Held => {}
        }
        self.counters.mag_samples += 1;
        let t_s = self.inertial.mag_time_s(stamp_s);
        let mut field = m.field_body_mgauss;
        if let Some(d) = self.denoisers.as_mut() {
            for (v, den) in field.iter_mut().zip(d.iter_mut()) {
                *v = den.push(*v);
            }
        }
        if self.pending.len() == Self::MAX_PENDING {
            self.drain_pending(true, obs);
        }
        self.pending.push_back(PendingMag {
            t_s,
            stamp_s,
            field,
        });
        self.drain_pending(false, obs);
    }

    /// Processes waiting samples that an attitude now brackets; with `force`,
    /// or once a sample has waited longer than the allowed attitude age, the
    /// newest attitude is used if it is recent enough, else the sample is skipped.
    fn drain_pending(&mut self, force: bool, obs: &mut dyn Observer) {
        let max_age = self.cfg.input.max_attitude_age_s;
        while let Some(p) = self.pending.front().copied() {
            let waited_out = force || self.clock.now_s() - p.t_s > max_age;
            let att = match self.attitudes.at(p.t_s) {
                Lookup::Found(a) => Some(a),
                Lookup::NotYet if waited_out => self.attitudes.nearest_recent(p.t_s),
                Lookup::NotYet => return,
                Lookup::TooOld => None,
            };
            self.pending.pop_front();
            match att {
                Some(a) => self.process_mag(p, a, obs),
                None => self.counters.mag_skipped_no_attitude += 1,
            }
        }
    }

    fn earth_field(&mut self) -> Option<EarthField> {
        let (lat, lon, alt) = self.position?;
        let unix_s = self.recv_us as f64 * 1e-6;
        let stale = match &self.earth {
            None => true,
            Some((_, elat, elon, eunix)) => {
                heading::distance_m(*elat, *elon, lat, lon) > 5_000.0
                    || (unix_s - eunix).abs() > 30.0 * 86_400.0
            }
        };
        if stale {
            if let Some(f) = heading::earth_field(lat, lon, alt, unix_s) {
                if f.date_clamped && self.earth.is_none() {
                    tracing::info!(
                        "log date outside the World Magnetic Model's validity: date clamped"
                    );
                }
                self.earth = Some((f, lat, lon, unix_s));
            }
        }
        self.earth.as_ref().map(|e| e.0)
    }

    fn process_mag(&mut self, p: PendingMag, att: Attitude, obs: &mut dyn Observer) {
        let wmm = self.earth_field();
        let declination = match (self.cfg.heading.declination_deg, wmm) {
            (Some(d), _) => d.to_radians(),
            (None, Some(f)) => f.declination_rad,
            (None, None) => {
                self.counters.mag_skipped_no_declination += 1;
                return;
            }
        };
        let magnitude = p.field.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !field_is_plausible(magnitude, wmm.map(|f| f.ned_mgauss)) {
            self.counters.mag_skipped_implausible_field += 1;
            obs.event(&Event::Refused {
                t_s: p.t_s,
                why: Refusal::ImplausibleField {
                    magnitude_mgauss: magnitude,
                },
            });
            return;
        }
        // Levelled with our tilt or the autopilot's, whichever is more
        // certain now; a tilt less certain than training's adds its heading
        // error at this inclination to the sample's variance.
        let Some(tilt) = self
            .inertial
            .tilt_choice(p.t_s, (att.roll_rad, att.pitch_rad))
        else {
            self.counters.mag_skipped_invalid += 1;
            return;
        };
        let (roll, pitch) = (tilt.roll_rad, tilt.pitch_rad);
        let magnetic = heading::magnetic_heading(p.field, roll, pitch);
        let raw = angle::wrap_pi(magnetic + declination);
        if !raw.is_finite() {
            self.counters.mag_skipped_invalid += 1;
            return;
        }
        self.inertial.observe_mag_heading(p.stamp_s, raw);
        let tilt_variance_rad2 = wmm.map_or(0.0, |f| {
            Inertial::tilt_heading_variance_rad2(&tilt, magnetic, f.inclination_rad)
        });
        // A configured declination overrides the WMM's: turn the horizontal
        // field to it, so field models and the raw heading agree on north.
        let earth_ned = wmm.map(|f| {
            let [n, e, d] = f.ned_mgauss;
            let horizontal = n.hypot(e);
            [
                horizontal * declination.cos(),
                horizontal * declination.sin(),
                d,
            ]
        });
        let x = CompInput {
            t_s: p.t_s,
            raw_heading_rad: raw,
            roll_rad: roll,
            pitch_rad: pitch,
            field_body_mgauss: p.field,
            current_a: self.current_a,
            declination_rad: declination,
            earth_field_ned_mgauss: earth_ned,
        };
        let mut compensated = self.model.predict(&x);
        compensated.variance_rad2 += tilt_variance_rad2;
        let predicted = self.model.predicted_uncertainty(&x);
        match self.readiness.at_input(compensated.heading_rad, &predicted) {
            Some(Ok(())) => tracing::info!(t_s = p.t_s, "model ready at this heading and attitude"),
            Some(Err(why)) => tracing::warn!(t_s = p.t_s, "heading withheld: {why}"),
            None => {}
        }
        let gps = self.gps.state();
        let departure = earth_ned.and_then(|ned| {
            let cal = self.model.calibration();
            anomaly::departure(p.field, roll, pitch, self.current_a, ned, cal.as_ref())
        });
        let verdict = self
            .anomaly
            .assess(p.t_s, departure, gps == GpsState::Healthy);
        // The heading error an anomalous field can cause is not noise: it
        // is added after the fusion, not averaged by it.
        let mut anomaly_variance_rad2 = 0.0;
        match verdict {
            Verdict::Normal => {}
            Verdict::Inflate {
                extra_variance_rad2,
            } => {
                self.counters.anomaly_inflated += 1;
                anomaly_variance_rad2 = extra_variance_rad2;
            }
            Verdict::Stop => self.counters.anomaly_stopped += 1,
        }
        self.anomaly_stop = verdict == Verdict::Stop;
        let healthy = gps == GpsState::Healthy;
        if healthy && verdict != Verdict::Normal {
            self.counters.training_skipped_anomaly += 1;
        }
        let reference = if healthy && verdict == Verdict::Normal {
            self.training_reference(p.t_s, att.yaw_rad, &compensated, obs)
        } else {
            None
        };
        let trained = reference.is_some();
        let mut outcome_accepted = false;
        if let Some(reference) = reference {
            if self.readiness.settled() {
                self.ageing
                    .on_trained(p.t_s, &x, reference, self.model.as_ref());
                self.fusion.set_growth_rad2_s(self.ageing.rate_rad2_s());
            }
            let outcome = self.model.train(&x, reference);
            outcome_accepted = outcome.accepted;
            if outcome.accepted {
                self.counters.training_samples += 1;
                self.readiness.record(reference, outcome.innovation_rad);
            } else {
                self.counters.training_rejected += 1;
            }
        }
        // A stopped sample's heading is not believed: the fusion keeps what
        // it had, and nothing is sent until the field is normal again.
        if !self.anomaly_stop {
            // Scored and switched only on samples the training gate let
            // through: a glitching ATTITUDE is neither judged nor anchored on.
            if trained {
                self.choose_base(p.t_s, compensated.heading_rad, att.yaw_rad);
            }
            let inertial = &self.inertial;
            let base = self
                .base
                .yaw(p.t_s, att.yaw_rad, |a, t| inertial.carry(a, t));
            self.fusion.update(
                p.t_s,
                &compensated,
                base,
                trained && outcome_accepted,
                self.readiness.verdict().is_ok(),
                anomaly_variance_rad2,
            );
        }
        compensated.variance_rad2 += anomaly_variance_rad2;
        obs.event(&Event::Mag(MagEvent {
            t_s: p.t_s,
            raw_rad: raw,
            compensated,
            reference_rad: att.yaw_rad,
            tilt,
            gps,
            trained,
            anomaly: verdict,
        }));
    }

    /// The training gate: the reference to train a sample at `t_s` on, or
    /// `None` (counted, with an event) when GPS positions were jumping or the
    /// attitude's yaw is suspect around this time.
    fn training_reference(
        &mut self,
        t_s: f64,
        yaw_rad: f64,
        predicted: &Estimate,
        obs: &mut dyn Observer,
    ) -> Option<f64> {
        if self.positions.suspect(t_s) {
            self.counters.training_skipped_gps_jump += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::SuspectGps,
            });
            return None;
        }
        let (reference, judged) = self
            .reference
            .reference(t_s, yaw_rad, predicted.heading_rad);
        if let Some((step_rad, followed)) = judged {
            if followed {
                self.counters.reference_steps_followed += 1;
            } else {
                self.counters.reference_steps_ignored += 1;
            }
            tracing::warn!(
                t_s,
                step_deg = step_rad.to_degrees(),
                followed,
                "the autopilot's yaw stepped without turning: {}",
                if followed {
                    "the magnetometer agrees with the new yaw, following it"
                } else {
                    "the magnetometer does not agree, training on the yaw without the step"
                }
            );
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::ReferenceStep { step_rad, followed },
            });
        }
        let Some(attitude_yaw) = reference else {
            self.counters.training_skipped_attitude_jump += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::SuspectReference,
            });
            return None;
        };
        let free = self.inertial.compass_free_at(t_s);
        let r = self.training.combine(attitude_yaw, &free);
        if !(r.sigma_rad() <= self.cfg.training.max_reference_sigma_deg.to_radians()) {
            self.counters.training_skipped_reference_sigma += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::UncertainReference {
                    sigma_rad: r.sigma_rad(),
                },
            });
            return None;
        }
        self.inertial.learn_gyro(t_s, r.yaw_rad, r.variance_rad2);
        Some(r.yaw_rad)
    }

    /// A position reported by `source`: used unless it jumped (see
    /// [`PositionGuard`]), which is counted and stops training for a while.
    fn on_position(
        &mut self,
        source: PositionSource,
        lat_deg: f64,
        lon_deg: f64,
        alt_m: f64,
        obs: &mut dyn Observer,
    ) {
        let t_s = self.clock.now_s();
        if let Err(jump) = self.positions.check(source, t_s, lat_deg, lon_deg) {
            self.counters.gps_position_jumps += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::GpsJump {
                    distance_m: jump.distance_m,
                    dt_s: jump.dt_s,
                },
            });
            return;
        }
        self.position = Some((lat_deg, lon_deg, alt_m));
    }

    fn maybe_send(&mut self, out: &mut Vec<Outgoing>, obs: &mut dyn Observer) {
        let gps = self.gps.state();
        let now = self.clock.now_s();
        if now < self.next_send_s {
            return;
        }
        let earned = self.readiness.verdict().is_ok() && !self.anomaly_stop;
        let heading = if earned { self.heading_now(now) } else { None };
        let firmware = self.firmware;
        let send = output::decide(
            self.cfg.output.send,
            firmware,
            gps == GpsState::Healthy,
            heading.is_some(),
        );
        if send == Transmit::Nothing {
            return;
        }
        let period = 1.0 / self.cfg.output.rate_hz;
        self.next_send_s = if now - self.next_send_s > period {
            now + period
        } else {
            self.next_send_s + period
        };
        if self.autopilot.is_none() {
            return;
        }
        let boot_us = (self.clock.to_boot_s(now).max(0.0) * 1e6) as u64;
        let msg = match (send, heading) {
            (Transmit::Heading, Some((att, yaw, var))) => {
                let encoding = output::encoding_for(self.cfg.output.covariance, firmware);
                output::vision_position_estimate(
                    boot_us,
                    att.roll_rad,
                    att.pitch_rad,
                    yaw,
                    var,
                    self.reset_counter,
                    encoding,
                )
            }
            _ => {
                let attitude = self
                    .latest_attitude
                    .map(|a| (a.roll_rad, a.pitch_rad, a.yaw_rad));
                let keepalive = output::odometry_keepalive(boot_us, attitude, self.reset_counter);
                self.push_out(out, keepalive);
                self.counters.keepalive_sent += 1;
                return;
            }
        };
        let Some((_, yaw, var)) = heading else {
            return;
        };
        self.push_out(out, msg);
        self.counters.sent += 1;
        self.last_sigma_deg = Some(var.max(0.0).sqrt().to_degrees());
        self.following.on_sent(now, yaw, var);
        if gps != GpsState::Healthy {
            self.sent_in_outage = true;
            // PX4 has no source sets: it fuses our yaw as soon as it gets it.
            if firmware != Some(Firmware::ArduPilot) {
                self.following.start(now);
            }
        }
        obs.event(&Event::Sent {
            t_s: now,
            yaw_rad: yaw,
            variance_rad2: var,
        });
    }

    /// The fused heading carried to `now` and the attitude it goes out with.
    fn heading_now(&self, now: f64) -> Option<(telemetry::AttitudeSample, f64, f64)> {
        let att = self.latest_attitude?;
        // The newest attitude, carried to now with its yaw rate; a rate no
        // gyro measures (NaN, ±∞, beyond 2000°/s) carries nothing: the yaw
        // goes out as it was at the ATTITUDE's time.
        let dt = (now - self.latest_attitude_t_s).clamp(0.0, self.cfg.input.max_attitude_age_s);
        let rate = Some(att.yaw_rate_rad_s)
            .filter(|r| r.abs() <= MAX_GYRO_RATE_RAD_S)
            .unwrap_or(0.0);
        let inertial = &self.inertial;
        let yaw_now = self
            .base
            .yaw(now, att.yaw_rad + rate * dt, |a, t| inertial.carry(a, t));
        let (yaw, var) = self.fusion.heading(now, yaw_now)?;
        Some((att, yaw, var))
    }

    fn push_out(&mut self, out: &mut Vec<Outgoing>, msg: MavMessage) {
        let Some((sys, _)) = self.autopilot else {
            return;
        };
        out.push(Outgoing {
            header: MavHeader {
                system_id: sys as u32,
                component_id: self.cfg.output.component_id,
                sequence: self.sequence,
            },
            msg,
        });
        self.sequence = self.sequence.wrapping_add(1);
    }

    /// The following check fed with the newest attitude, and what the
    /// ground station is told (notices, values).
    fn narrate(&mut self, out: &mut Vec<Outgoing>) {
        let now = self.clock.now_s();
        if self.gps.state() == GpsState::Healthy && self.following.running() {
            self.following.stop();
        }
        if self.latest_attitude_t_s > self.followed_attitude_t_s {
            self.followed_attitude_t_s = self.latest_attitude_t_s;
            if let Some(a) = self.latest_attitude {
                self.following
                    .on_attitude(self.latest_attitude_t_s, a.yaw_rad);
            }
        }
        let facts = Facts {
            ready: self.readiness.verdict(),
            gps: self.gps.state(),
            heading_sent_in_outage: std::mem::take(&mut self.sent_in_outage),
            sigma_deg: self.last_sigma_deg,
            innovation_rms_deg: self.innovation_rms_deg(),
            anomaly_stop: self.anomaly_stop,
            following: self.following.verdict(),
            mag_delay_ms: Some(self.mag_delay_ms()),
        };
        self.narrator.observe(now, &facts);
        if !self.cfg.output.notices || self.autopilot.is_none() {
            return;
        }
        let boot_ms = (self.clock.to_boot_s(now).max(0.0) * 1e3) as u32;
        let mut msgs = Vec::new();
        self.narrator.poll(now, boot_ms, &facts, &mut msgs);
        for m in msgs {
            match m {
                MavMessage::STATUSTEXT(_) => self.counters.notices_sent += 1,
                _ => self.counters.values_sent += 1,
            }
            self.push_out(out, m);
        }
    }

    /// The autopilot acknowledged (or never acknowledged) the EKF source set
    /// `set`: told to the ground station; after the switch to the outage set
    /// the following check starts.
    pub fn on_source_set(&mut self, set: u8, acknowledged: bool) {
        let now = self.clock.now_s();
        self.narrator.source_set(now, set, acknowledged);
        if acknowledged && set == self.cfg.output.source_set_outage {
            self.following.start(now);
        } else if set == self.cfg.output.source_set_gps {
            self.following.stop();
        }
    }

    /// Queues a notice for the ground station (e.g. a setup finding).
    pub fn tell(&mut self, notice: Notice) {
        self.narrator.tell(self.clock.now_s(), notice);
    }

    /// Whether the autopilot's yaw follows what we send, once judged.
    pub fn autopilot_following(&self) -> Option<bool> {
        self.following.verdict()
    }

    /// The autopilot's firmware, once its heartbeat is seen.
    pub fn firmware(&self) -> Option<Firmware> {
        self.firmware
    }

    fn px4(&self) -> bool {
        self.firmware == Some(Firmware::Px4)
    }

    /// Forgets the learned model (a reset): the heading may jump, so the
    /// reset counter the autopilot sees moves on.
    pub fn reset_model(&mut self) {
        self.model = compensator::build(&self.cfg.compensator);
        self.readiness = Readiness::new(&self.cfg.readiness);
        self.fusion.reset();
        self.ageing = Ageing::default();
        self.fusion.set_growth_rad2_s(None);
        self.reset_counter = self.reset_counter.wrapping_add(1);
    }
}

/// A gyro's full scale (2000°/s): a yaw rate beyond it is not a measurement.
const MAX_GYRO_RATE_RAD_S: f64 = 34.9;

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA, RAW_IMU_DATA,
    };

    fn header(sys: u32, comp: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: 0,
        }
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GROUND_ROVER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn attitude(boot_ms: u32, yaw: f32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: boot_ms,
            yaw,
            ..Default::default()
        })
    }

    fn raw_imu(boot_us: u64) -> MavMessage {
        MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: boot_us,
            xmag: 200,
            ymag: 10,
            zmag: 400,
            ..Default::default()
        })
    }

    #[test]
    fn given_a_reboot_when_boot_time_restarts_then_the_clock_goes_on() {
        let mut b = Bridge::new(&Config::default());
        let (mut out, ap) = (Vec::new(), header(1, 1));
        let mut recv = 1_700_000_000_000_000u64;
        b.handle(recv, &ap, &heartbeat(), &mut out, &mut NoObserver);
        for i in 0..50u32 {
            recv += 100_000;
            b.handle(
                recv,
                &ap,
                &attitude(100_000 + i * 100, 0.5),
                &mut out,
                &mut NoObserver,
            );
        }
        let before = b.now_s();
        // Reboot: boot time back to 0.2 s, a second of records later.
        recv += 1_000_000;
        b.handle(recv, &ap, &attitude(200, 0.5), &mut out, &mut NoObserver);
        b.handle(recv, &ap, &raw_imu(250_000), &mut out, &mut NoObserver);
        assert_eq!(b.counters().reboots, 1);
        assert!(
            b.now_s() > before && b.now_s() - before < 1.5,
            "{} {before}",
            b.now_s()
        );
        // Not ready: no heading, only ArduPilot's keep-alive and the values.
        assert!(
            out.iter().all(|o| matches!(
                o.msg,
                MavMessage::ODOMETRY(_) | MavMessage::NAMED_VALUE_FLOAT(_)
            )),
            "{out:?}"
        );
        assert!(out.iter().any(|o| matches!(o.msg, MavMessage::ODOMETRY(_))));
    }

    #[test]
    fn only_the_autopilot_is_believed() {
        let mut b = Bridge::new(&Config::default());
        let mut out = Vec::new();
        // A ground station's traffic before and after the autopilot's heartbeat.
        b.handle(
            1,
            &header(255, 190),
            &attitude(1000, 1.0),
            &mut out,
            &mut NoObserver,
        );
        b.handle(2, &header(1, 1), &heartbeat(), &mut out, &mut NoObserver);
        b.handle(
            3,
            &header(255, 190),
            &attitude(2000, 1.0),
            &mut out,
            &mut NoObserver,
        );
        b.handle(
            4,
            &header(1, 2),
            &raw_imu(2_000_000),
            &mut out,
            &mut NoObserver,
        );
        let c = b.counters();
        assert_eq!((c.before_autopilot, c.foreign, c.mag_samples), (1, 2, 0));
    }
}
