//! The bridge core, sans-I/O: one function takes a timestamped MAVLink message
//! and returns the messages to send. Replay, the live link and the tests drive
//! this same code, so what replay measures is what flies.
//!
//! Time inside comes from the messages (the autopilot's boot time mapped by
//! [`BootClock`]); the record or arrival time is used only for the date (the
//! magnetic model), for forced outage windows, and to bridge a reboot.

mod attitude;
mod events;
mod gps;
mod mag;
mod send;
#[cfg(test)]
mod tests;

pub use events::{Counters, Event, MagEvent, NoObserver, Observer, Outgoing, Refusal};
use mag::PendingMag;

use std::collections::{BTreeMap, VecDeque};

use mavlink::dialects::ardupilotmega::{MavMessage, MavParamType};
use mavlink::MavHeader;

use crate::config::Config;
use crate::core::following::FollowingCheck;
use crate::core::notices::{Narrator, Notice};
use crate::core::output::Firmware;
use crate::core::state::{BridgeState, StateError, FORMAT_VERSION};
use crate::core::telemetry::{self, BootClock, CompassId, Telemetry};
use crate::estimator::ageing::Ageing;
use crate::estimator::align::AttitudeHistory;
use crate::estimator::anomaly::AnomalyDetector;
use crate::estimator::base_choice::BaseChoice;
use crate::estimator::compensator::{self, Compensator};
use crate::estimator::fusion::{HeadingFusion, IronDrift};
use crate::estimator::gps::{GpsHealth, GpsState};
use crate::estimator::heading::EarthField;
use crate::estimator::inertial::Inertial;
use crate::estimator::mag_timing;
use crate::estimator::propagation::BaseTrack;
use crate::estimator::readiness::{NotReady, Readiness};
use crate::estimator::reference::TrainingReference;
use crate::estimator::reference_guard::{PositionGuard, PositionSource, ReferenceGuard};
use crate::estimator::wavelet::WaveletDenoiser;

/// The autopilot's parameters kept: its compass calibration.
const COMPASS_PARAM_PREFIX: &str = "COMPASS_";
/// ArduPilot has about 70 `COMPASS_*` parameters; a flood of names is not kept.
const MAX_COMPASS_PARAMS: usize = 128;

/// The hard iron's assumed stability, from the `[output]` settings.
fn iron_drift(cfg: &Config) -> IronDrift {
    IronDrift {
        sigma_mg: cfg.output.iron_drift_mg,
        tau_s: cfg.output.iron_drift_tau_s,
    }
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
    /// The autopilot's `COMPASS_*` parameters as it reported them.
    compass_params: BTreeMap<String, f64>,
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
            fusion: {
                let mut f = HeadingFusion::new(cfg.output.fusion_tau_s);
                f.set_iron_drift(iron_drift(cfg));
                f
            },
            ageing: Ageing::default(),
            anomaly: AnomalyDetector::new(&cfg.anomaly),
            anomaly_stop: false,
            next_send_s: f64::NEG_INFINITY,
            sequence: 0,
            reset_counter: 0,
            compass_params: BTreeMap::new(),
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
            base: BaseTrack::new(cfg.output.fusion_tau_s),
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
            compass_params: self.compass_params.clone(),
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
        b.compass_params = st.compass_params;
        b.compass_params
            .retain(|n, v| n.starts_with(COMPASS_PARAM_PREFIX) && v.is_finite());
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
                if g.fix_type >= 2 && (g.lat_deg != 0.0 || g.lon_deg != 0.0) {
                    self.on_position(PositionSource::GpsRaw, g.lat_deg, g.lon_deg, g.alt_m, obs);
                }
                self.gps_changed(was, verdict.err(), obs);
                // After the verdict on this report: the one that loses the
                // fix (speed 0, course 0) is not a velocity.
                let reference = self.latest_attitude.map(|a| a.yaw_rad);
                self.inertial.on_gps(self.clock.now_s(), &g, reference);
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
            Some(Telemetry::Param {
                name,
                param_type,
                value,
            }) => self.on_param(&name, param_type, value),
        }
        let was = self.gps.state();
        let reason = self.gps.on_time(self.clock.now_s(), self.forced());
        self.gps_changed(was, reason, obs);
        self.maybe_send(out, obs);
        self.narrate(out);
    }

    /// A parameter the autopilot reported: its compass calibration is kept
    /// (with the state) for `magbridge params`.
    fn on_param(&mut self, name: &str, param_type: MavParamType, value: f32) {
        let value =
            crate::core::check::decode(self.firmware.unwrap_or(Firmware::Other), param_type, value);
        if !name.starts_with(COMPASS_PARAM_PREFIX) || !value.is_finite() {
            return;
        }
        if self.compass_params.len() < MAX_COMPASS_PARAMS || self.compass_params.contains_key(name)
        {
            self.compass_params.insert(name.to_string(), value);
        }
    }

    /// The autopilot's `COMPASS_*` parameters heard so far.
    pub fn compass_params(&self) -> &BTreeMap<String, f64> {
        &self.compass_params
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

    /// Takes the settings that may change while running (a parameter set
    /// from the ground station): the output's, but for our component id,
    /// and readiness's thresholds. The model and what is read stay.
    pub fn reconfigure(&mut self, cfg: &Config) {
        let component_id = self.cfg.output.component_id;
        self.cfg.output = cfg.output.clone();
        self.cfg.output.component_id = component_id;
        self.fusion.set_tau_s(cfg.output.fusion_tau_s);
        self.fusion.set_iron_drift(iron_drift(cfg));
        self.base.set_tau_s(cfg.output.fusion_tau_s);
        self.cfg.readiness = cfg.readiness.clone();
        self.readiness = self.readiness.clone().reconfigured(&cfg.readiness);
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
        self.fusion.set_ageing(None);
        self.reset_counter = self.reset_counter.wrapping_add(1);
    }
}
