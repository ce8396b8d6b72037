//! The bridge core, sans-I/O: one function takes a timestamped MAVLink message
//! and returns the messages to send. Replay, the live link and the tests drive
//! this same code, so what replay measures is what flies.
//!
//! Time inside comes from the messages (the autopilot's boot time mapped by
//! [`BootClock`]); the record or arrival time is used only for the date (the
//! magnetic model), for forced outage windows, and to bridge a reboot.

use std::collections::VecDeque;

use mavlink::dialects::ardupilotmega::{MavMessage, VISION_POSITION_ESTIMATE_DATA};
use mavlink::MavHeader;

use crate::config::{Config, SendPolicy};
use crate::core::state::{BridgeState, StateError, FORMAT_VERSION};
use crate::core::telemetry::{self, BootClock, CompassId, MagSample, Telemetry};
use crate::estimator::ageing::Ageing;
use crate::estimator::align::{Attitude, AttitudeHistory, Lookup};
use crate::estimator::angle;
use crate::estimator::anomaly::{self, AnomalyDetector, Verdict};
use crate::estimator::compensator::{self, CompInput, Compensator, Estimate};
use crate::estimator::gps::{GpsFail, GpsHealth, GpsState};
use crate::estimator::heading::{self, EarthField};
use crate::estimator::propagation::{Check, YawPropagation};
use crate::estimator::readiness::{NotReady, Readiness};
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
}

/// Carries a heading between magnetometer samples with the autopilot's yaw.
///
/// The autopilot's ATTITUDE.yaw is right over seconds (gyro-integrated) but
/// drifts without GPS; the compensated magnetometer heading does not drift
/// but is noisy and has heading-dependent residuals. The filter tracks their
/// difference, the offset `o = ψ_mag − ψ_att`, and its rate (the autopilot's
/// yaw drift) with a critically damped alpha-beta filter of time constant
/// `tau_s`: the offset is the mean of the samples' `z` weighted by their
/// inverse variance and by `e^(−age/τ)` (α = w / Σw; for samples of equal
/// variance α = 1 − e^(−dt/τ)), so that an anomalous sample, or one of a
/// model still learning, counts for less; β = α²/(2 − α) / 10, α at most
/// the equal-variance one: the rate is learned ten times slower than the
/// offset, so that heading-dependent residuals met while turning are not
/// taken for drift. The output `ψ_att + o` (ψ_att: the propagated yaw, see
/// [`crate::estimator::propagation`]) is continuous between magnetometer samples,
/// averages their noise and heading-dependent residuals over τ, and
/// follows a constant drift without lag.
///
/// Variance: the model's own per-sample variance, scaled by how much the
/// fusion lowers the error. While training, the offset is the fused output's
/// error against the reference and `z` the per-sample one; their mean
/// squares over the last `VARIANCE_WINDOW_S` give the ratio (scored once the
/// model is ready). Since the last training sample the variance grows at the
/// rate [`Ageing`] measured on frozen copies of the model, and at least by
/// `STALE_SIGMA_RAD_PER_S` per second (iron drifts, the model does not know
/// it).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct HeadingFusion {
    tau_s: f64,
    offset_rad: Option<f64>,
    /// d(offset)/dt, rad/s: minus the autopilot's yaw drift.
    rate_rad_s: f64,
    last_t_s: f64,
    variance_rad2: f64,
    /// Mean squares over training of the fused error and the per-sample one, rad².
    fused_ms_rad2: f64,
    sample_ms_rad2: f64,
    /// Training samples scored into the means.
    scored: u32,
    /// Σ of the fused samples' inverse variances, each decayed over τ.
    weight_sum: f64,
    /// Growth of the error variance with time since the last training
    /// sample, rad²/s, as [`Ageing`] measured it.
    growth_rad2_s: Option<f64>,
    last_trained_t_s: Option<f64>,
    extra_variance_rad2: f64,
}

/// Memory of the fused/per-sample variance ratio, seconds.
const VARIANCE_WINDOW_S: f64 = 120.0;
/// Least growth of the heading's standard deviation with time since the
/// last training sample: 0.1° a minute.
const STALE_SIGMA_RAD_PER_S: f64 = 0.1 * std::f64::consts::PI / 180.0 / 60.0;

/// Largest yaw drift the fusion follows, rad/s: a gyro worse than 0.5°/s is
/// broken, and a bound keeps one wild sample from sending the output spinning.
const MAX_DRIFT_RAD_S: f64 = 0.5 * std::f64::consts::PI / 180.0;

impl HeadingFusion {
    fn new(tau_s: f64) -> Self {
        HeadingFusion {
            tau_s,
            offset_rad: None,
            rate_rad_s: 0.0,
            last_t_s: f64::NEG_INFINITY,
            variance_rad2: 0.0,
            fused_ms_rad2: 0.0,
            sample_ms_rad2: 0.0,
            scored: 0,
            weight_sum: 0.0,
            growth_rad2_s: None,
            last_trained_t_s: None,
            extra_variance_rad2: 0.0,
        }
    }

    /// The share of the per-sample variance left after fusion, in (0, 1].
    fn variance_ratio(&self) -> f64 {
        if self.sample_ms_rad2 > 0.0 && self.fused_ms_rad2.is_finite() {
            (self.fused_ms_rad2 / self.sample_ms_rad2).clamp(0.05, 1.0)
        } else {
            1.0
        }
    }

    /// `trained`: `attitude_yaw_rad` is the GPS-aided reference the model
    /// just trained on.
    /// `extra_variance_rad2`: a systematic part (a field anomaly) that the
    /// fusion cannot average away.
    fn update(
        &mut self,
        t_s: f64,
        est: &Estimate,
        attitude_yaw_rad: f64,
        trained: bool,
        ready: bool,
        extra_variance_rad2: f64,
    ) {
        // Errors are scored once the model is ready: before, they are those
        // of a model still learning, and would hold the means up for minutes.
        let scored = trained && ready;
        let z = angle::diff(est.heading_rad, attitude_yaw_rad);
        if !z.is_finite() {
            return;
        }
        match self.offset_rad {
            Some(prev) if self.tau_s > 0.0 && t_s > self.last_t_s => {
                let dt = t_s - self.last_t_s;
                let predicted = prev + self.rate_rad_s * dt;
                let nu = angle::diff(z, predicted);
                // An average over τ weighted by inverse variance: a sample
                // with a systematic error on top (an anomaly) counts for
                // less, and so do those of a model still learning, which
                // the ready model's samples soon outweigh.
                let w = 1.0 / (est.variance_rad2 + extra_variance_rad2.max(0.0)).max(1e-12);
                let alpha_tau = 1.0 - (-dt / self.tau_s).exp();
                self.weight_sum = self.weight_sum * (1.0 - alpha_tau) + w;
                let alpha = (w / self.weight_sum).clamp(0.0, 1.0);
                // The rate is learned at τ's pace at most.
                let a = alpha.min(alpha_tau);
                let beta = 0.1 * a * a / (2.0 - a);
                self.offset_rad = Some(angle::wrap_pi(predicted + alpha * nu));
                self.rate_rad_s =
                    (self.rate_rad_s + beta * nu / dt).clamp(-MAX_DRIFT_RAD_S, MAX_DRIFT_RAD_S);
            }
            Some(_) if self.tau_s > 0.0 => {}
            _ => {
                self.offset_rad = Some(z);
                self.rate_rad_s = 0.0;
                self.weight_sum =
                    1.0 / (est.variance_rad2 + extra_variance_rad2.max(0.0)).max(1e-12);
            }
        }
        if scored {
            if let Some(o) = self.offset_rad {
                let dt = self.last_trained_t_s.map_or(0.0, |p| (t_s - p).max(0.0));
                // A mean over the first samples, then one over the window.
                self.scored = self.scored.saturating_add(1);
                let w = (1.0 / f64::from(self.scored)).max(1.0 - (-dt / VARIANCE_WINDOW_S).exp());
                self.fused_ms_rad2 += w * (o * o - self.fused_ms_rad2);
                self.sample_ms_rad2 += w * (z * z - self.sample_ms_rad2);
            }
        }
        if trained {
            self.last_trained_t_s = Some(t_s);
        }
        // What an anomaly put into the offset leaves it with τ.
        let kept = if self.tau_s > 0.0 && t_s > self.last_t_s {
            self.extra_variance_rad2 * (-(t_s - self.last_t_s) / self.tau_s).exp()
        } else if self.tau_s > 0.0 {
            self.extra_variance_rad2
        } else {
            0.0
        };
        self.extra_variance_rad2 = extra_variance_rad2.max(kept);
        self.last_t_s = self.last_t_s.max(t_s);
        self.variance_rad2 = est.variance_rad2;
    }

    fn reset(&mut self) {
        self.offset_rad = None;
        self.rate_rad_s = 0.0;
        self.last_t_s = f64::NEG_INFINITY;
    }

    /// Heading at a time when the autopilot's yaw is `attitude_yaw_rad`, with its variance.
    fn heading(&self, t_s: f64, attitude_yaw_rad: f64) -> Option<(f64, f64)> {
        let o = self.offset_rad?;
        // The autopilot's yaw drifts without GPS: grow the variance with the
        // age of the newest magnetometer sample (0.5°/s, generous for a gyro).
        let age = (t_s - self.last_t_s).max(0.0);
        let drift = (0.5f64.to_radians() * age).powi(2);
        let stale = self.last_trained_t_s.map_or(0.0, |t| {
            let a = (t_s - t).max(0.0);
            (STALE_SIGMA_RAD_PER_S * a)
                .powi(2)
                .max(self.growth_rad2_s.unwrap_or(0.0) * a)
        });
        Some((
            angle::wrap_pi(attitude_yaw_rad + o + self.rate_rad_s * age),
            self.variance_rad2 * self.variance_ratio() + self.extra_variance_rad2 + drift + stale,
        ))
    }
}

/// A magnetometer sample waiting for an attitude that brackets it.
#[derive(Debug, Clone, Copy)]
struct PendingMag {
    t_s: f64,
    field: [f64; 3],
}

/// Judges ATTITUDE's yaw as a training reference. A yaw increment between two
/// ATTITUDEs that the autopilot's own rates (the yaw angle's rate from
/// `yawspeed` and `pitchspeed` at that roll and pitch, integrated by the
/// trapezoid rule) do not explain is a jump of the reference, not of the
/// vehicle: a glitch, or a reset of the autopilot's yaw. The time around it
/// is suspect (no training). A jump that is not undone is a lasting step; a
/// ready model's predictions (the magnetometer's view) then decide whether
/// the step is followed (the autopilot corrected its yaw towards the
/// magnetometer) or taken out of the reference from then on (it did not: the
/// vehicle did not turn, the gyro and the magnetometer agree on that).
#[derive(Debug, Clone, Default)]
struct ReferenceGuard {
    /// The previous ATTITUDE: core time, yaw, yaw rate.
    last: Option<(f64, f64, f64)>,
    /// Core-time windows (from, to) around jumps: no training inside.
    suspect: VecDeque<(f64, f64)>,
    /// Steps taken out of ATTITUDE.yaw before it is trained on, rad.
    correction_rad: f64,
    /// A lasting step being judged.
    judging: Option<StepJudgement>,
}

#[derive(Debug, Clone, Copy)]
struct StepJudgement {
    step_rad: f64,
    votes: u32,
    /// Squared disagreement of the model with the reference with the step
    /// followed, and with it taken out.
    se_follow: f64,
    se_ignore: f64,
}

impl ReferenceGuard {
    /// Increments over longer gaps are not judged: the rate may have changed.
    const MAX_DT_S: f64 = 1.0;
    /// Unexplained yaw allowed: this, plus half the increment the rate explains.
    const TOLERANCE_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;
    /// Magnetometer samples a lasting step is judged on.
    const VOTES: u32 = 20;
    const MAX_WINDOWS: usize = 16;

    /// An ATTITUDE at core time `t_s`: the unexplained part of its yaw
    /// increment when that is a jump. `hold_s` extends the suspect time past
    /// it (samples may use an attitude up to that old).
    fn on_attitude(&mut self, t_s: f64, yaw: f64, rate: f64, hold_s: f64) -> Option<f64> {
        let last = self.last.replace((t_s, yaw, rate));
        let (t0, yaw0, rate0) = last?;
        let dt = t_s - t0;
        if !(dt > 0.0 && dt <= Self::MAX_DT_S && rate.is_finite() && rate0.is_finite()) {
            return None;
        }
        let explained = 0.5 * (rate + rate0) * dt;
        let unexplained = angle::diff(angle::diff(yaw, yaw0), explained);
        if unexplained.abs() <= Self::TOLERANCE_RAD + 0.5 * explained.abs() {
            return None;
        }
        if self.suspect.len() == Self::MAX_WINDOWS {
            self.suspect.pop_front();
        }
        self.suspect.push_back((t0, t_s + hold_s));
        Some(unexplained)
    }

    /// A jump of `step` rad: judged while `ready` (there is a model to judge
    /// with), else followed at once. A jump that undoes the one being judged
    /// (a glitch) ends the judgement.
    fn on_jump(&mut self, step: f64, ready: bool) {
        let pending = self.judging.map_or(0.0, |j| j.step_rad);
        let total = angle::wrap_pi(pending + step);
        self.judging = (ready && total.abs() > Self::TOLERANCE_RAD).then_some(StepJudgement {
            step_rad: total,
            votes: 0,
            se_follow: 0.0,
            se_ignore: 0.0,
        });
    }

    fn suspect(&mut self, t_s: f64) -> bool {
        while self.suspect.front().is_some_and(|w| w.1 < t_s - 60.0) {
            self.suspect.pop_front();
        }
        self.suspect.iter().any(|&(a, b)| t_s > a && t_s <= b)
    }

    /// The reference to train on for a sample at `t_s` whose attitude yaw is
    /// `yaw` and whose prediction (before training) is `predicted`; `None`
    /// while the reference is suspect or a step is being judged. A finished
    /// judgement is returned as `(step, followed)`.
    fn reference(
        &mut self,
        t_s: f64,
        yaw: f64,
        predicted: f64,
    ) -> (Option<f64>, Option<(f64, bool)>) {
        if self.suspect(t_s) {
            return (None, None);
        }
        let Some(mut j) = self.judging else {
            return (Some(angle::wrap_pi(yaw - self.correction_rad)), None);
        };
        if predicted.is_finite() {
            let follow = angle::diff(yaw - self.correction_rad, predicted);
            let ignore = angle::diff(yaw - self.correction_rad - j.step_rad, predicted);
            j.se_follow += follow * follow;
            j.se_ignore += ignore * ignore;
            j.votes += 1;
        }
        if j.votes < Self::VOTES {
            self.judging = Some(j);
            return (None, None);
        }
        self.judging = None;
        let followed = j.se_follow <= j.se_ignore;
        if !followed {
            self.correction_rad = angle::wrap_pi(self.correction_rad + j.step_rad);
        }
        (None, Some((j.step_rad, followed)))
    }
}

/// The last position report: core time, latitude, longitude (degrees).
#[derive(Debug, Clone, Copy)]
struct Fix {
    t_s: f64,
    lat_deg: f64,
    lon_deg: f64,
}

/// The sans-I/O bridge.
pub struct Bridge {
    cfg: Config,
    clock: BootClock,
    autopilot: Option<(u8, u8)>,
    px4: bool,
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
    /// The previous position report of each source (GPS_RAW_INT,
    /// GLOBAL_POSITION_INT), to tell a jump.
    last_fix: [Option<Fix>; 2],
    /// No training on samples up to this core time: GPS positions were jumping.
    gps_suspect_until_s: f64,
    /// The yaw the fused heading is carried with.
    propagation: YawPropagation,
}

impl Bridge {
    /// A fresh bridge with an untrained model.
    pub fn new(cfg: &Config) -> Self {
        Bridge {
            cfg: cfg.clone(),
            clock: BootClock::default(),
            autopilot: (cfg.input.system_id != 0 && cfg.input.component_id != 0)
                .then_some((cfg.input.system_id, cfg.input.component_id)),
            px4: false,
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
            last_fix: [None; 2],
            gps_suspect_until_s: f64::NEG_INFINITY,
            propagation: YawPropagation::default(),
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
        let Some(tel) = telemetry::from_mavlink(header, msg) else {
            return;
        };
        if let Telemetry::Heartbeat(hb) = &tel {
            if self.autopilot.is_none()
                && hb.is_autopilot
                && (self.cfg.input.system_id == 0 || self.cfg.input.system_id == hb.system_id)
                && (self.cfg.input.component_id == 0
                    || self.cfg.input.component_id == hb.component_id)
            {
                self.autopilot = Some((hb.system_id, hb.component_id));
                self.px4 = hb.is_px4;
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
        match tel {
            Telemetry::Heartbeat(_) => {}
            Telemetry::Attitude(a) => self.on_attitude(a, obs),
            Telemetry::Mag(m) => self.on_mag(m, obs),
            Telemetry::Gps(g) => {
                let forced = self.forced();
                let was = self.gps.state();
                let verdict = self.gps.on_report(self.clock.now_s(), &g, forced);
                if g.fix_type >= 2 && (g.lat_deg != 0.0 || g.lon_deg != 0.0) {
                    self.on_position(0, g.lat_deg, g.lon_deg, g.alt_m, obs);
                }
                self.gps_changed(was, verdict.err(), obs);
            }
            Telemetry::Position(p) => {
                if p.lat_deg != 0.0 || p.lon_deg != 0.0 {
                    self.on_position(1, p.lat_deg, p.lon_deg, p.alt_m, obs);
                }
            }
            Telemetry::Battery { current_a } => self.current_a = Some(current_a),
            Telemetry::Truth(t) => obs.event(&Event::Truth {
                t_s: self.clock.now_s(),
                yaw_rad: t.yaw_rad,
            }),
        }
        let was = self.gps.state();
        let reason = self.gps.on_time(self.clock.now_s(), self.forced());
        self.gps_changed(was, reason, obs);
        self.maybe_send(out, obs);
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
        obs.event(&Event::Gps {
            t_s,
            state: now,
            reason,
            ready,
        });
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
        self.propagation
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
            self.px4,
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
        self.counters.mag_samples += 1;
        let t_s = match m.boot_s {
            Some(b) => self.clock.map(b, self.recv_us),
            None => self.clock.now_s(),
        };
        if !m.field_body_mgauss.iter().all(|v| v.is_finite()) {
            self.counters.mag_skipped_invalid += 1;
            return;
        }
        let mut field = m.field_body_mgauss;
        if let Some(d) = self.denoisers.as_mut() {
            for (v, den) in field.iter_mut().zip(d.iter_mut()) {
                *v = den.push(*v);
            }
        }
        if self.pending.len() == Self::MAX_PENDING {
            self.drain_pending(true, obs);
        }
        self.pending.push_back(PendingMag { t_s, field });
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
        let raw = angle::wrap_pi(
            heading::magnetic_heading(p.field, att.roll_rad, att.pitch_rad) + declination,
        );
        if !raw.is_finite() {
            self.counters.mag_skipped_invalid += 1;
            return;
        }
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
            roll_rad: att.roll_rad,
            pitch_rad: att.pitch_rad,
            field_body_mgauss: p.field,
            current_a: self.current_a,
            declination_rad: declination,
            earth_field_ned_mgauss: earth_ned,
        };
        let mut compensated = self.model.predict(&x);
        let gps = self.gps.state();
        let departure = earth_ned.and_then(|ned| {
            let cal = self.model.calibration();
            anomaly::departure(
                p.field,
                att.roll_rad,
                att.pitch_rad,
                self.current_a,
                ned,
                cal.as_ref(),
            )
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
            if self.readiness.verdict().is_ok() {
                self.ageing
                    .on_trained(p.t_s, &x, reference, self.model.as_ref());
                self.fusion.growth_rad2_s = self.ageing.rate_rad2_s();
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
            self.fusion.update(
                p.t_s,
                &compensated,
                self.propagation.yaw(att.yaw_rad),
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
        if t_s <= self.gps_suspect_until_s {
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
        if reference.is_none() {
            self.counters.training_skipped_attitude_jump += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::SuspectReference,
            });
        }
        reference
    }

    /// A position reported by `source` (0 GPS_RAW_INT, 1 GLOBAL_POSITION_INT):
    /// used unless it is further from that source's previous report than the
    /// vehicle could have gone (a GPS that claims a fix while jumping). A jump
    /// also stops training for [`GPS_JUMP_HOLD_S`]. A position that stays
    /// where it jumped to is taken at its second report.
    fn on_position(
        &mut self,
        source: usize,
        lat_deg: f64,
        lon_deg: f64,
        alt_m: f64,
        obs: &mut dyn Observer,
    ) {
        let t_s = self.clock.now_s();
        let fix = Fix {
            t_s,
            lat_deg,
            lon_deg,
        };
        let Some(slot) = self.last_fix.get_mut(source) else {
            return;
        };
        if let Some(last) = slot.replace(fix) {
            let dt_s = (t_s - last.t_s).max(0.0);
            let distance_m = heading::distance_m(last.lat_deg, last.lon_deg, lat_deg, lon_deg);
            if !(distance_m <= MAX_SPEED_M_S * dt_s + POSITION_SLACK_M) {
                self.counters.gps_position_jumps += 1;
                self.gps_suspect_until_s = t_s + GPS_JUMP_HOLD_S;
                obs.event(&Event::Refused {
                    t_s,
                    why: Refusal::GpsJump { distance_m, dt_s },
                });
                return;
            }
        }
        self.position = Some((lat_deg, lon_deg, alt_m));
    }

    fn maybe_send(&mut self, out: &mut Vec<Outgoing>, obs: &mut dyn Observer) {
        let gps = self.gps.state();
        let wanted = match self.cfg.output.send {
            SendPolicy::Always => true,
            SendPolicy::Outage => gps != GpsState::Healthy,
        };
        if !wanted || self.readiness.verdict().is_err() || self.anomaly_stop {
            return;
        }
        let now = self.clock.now_s();
        if now < self.next_send_s {
            return;
        }
        let Some(att) = self.latest_attitude else {
            return;
        };
        // The newest attitude, carried to now with its yaw rate; a rate no
        // gyro measures (NaN, ±∞, beyond 2000°/s) carries nothing: the yaw
        // goes out as it was at the ATTITUDE's time.
        let dt = (now - self.latest_attitude_t_s).clamp(0.0, self.cfg.input.max_attitude_age_s);
        let rate = Some(att.yaw_rate_rad_s)
            .filter(|r| r.abs() <= MAX_GYRO_RATE_RAD_S)
            .unwrap_or(0.0);
        let yaw_now = self.propagation.yaw(att.yaw_rad + rate * dt);
        let Some((yaw, var)) = self.fusion.heading(now, yaw_now) else {
            return;
        };
        let period = 1.0 / self.cfg.output.rate_hz;
        self.next_send_s = if now - self.next_send_s > period {
            now + period
        } else {
            self.next_send_s + period
        };
        let Some((sys, _)) = self.autopilot else {
            return;
        };
        let boot_us = (self.clock.to_boot_s(now).max(0.0) * 1e6) as u64;
        out.push(Outgoing {
            header: MavHeader {
                system_id: sys as u32,
                component_id: self.cfg.output.component_id,
                sequence: self.sequence,
            },
            msg: vision_position_estimate(
                boot_us,
                att.roll_rad,
                att.pitch_rad,
                yaw,
                var,
                self.reset_counter,
            ),
        });
        self.sequence = self.sequence.wrapping_add(1);
        self.counters.sent += 1;
        obs.event(&Event::Sent {
            t_s: now,
            yaw_rad: yaw,
            variance_rad2: var,
        });
    }

    /// Forgets the learned model (a reset): the heading may jump, so the
    /// reset counter the autopilot sees moves on.
    pub fn reset_model(&mut self) {
        self.model = compensator::build(&self.cfg.compensator);
        self.readiness = Readiness::new(&self.cfg.readiness);
        self.fusion.reset();
        self.ageing = Ageing::default();
        self.fusion.growth_rad2_s = None;
        self.reset_counter = self.reset_counter.wrapping_add(1);
    }
}

/// A gyro's full scale (2000°/s): a yaw rate beyond it is not a measurement.
const MAX_GYRO_RATE_RAD_S: f64 = 34.9;

/// Fastest a vehicle is taken to move between position reports (a fast
/// fixed-wing), and what two reports of one place may differ by (GPS noise,
/// the EKF's position against the receiver's).
const MAX_SPEED_M_S: f64 = 150.0;
const POSITION_SLACK_M: f64 = 100.0;
/// Training stays off this long after a position jump: the autopilot's yaw
/// leans on GPS and may have been pulled by it.
const GPS_JUMP_HOLD_S: f64 = 2.0;

/// Whether a field of `magnitude` mG can be a compass reading: within a
/// factor of four of the Earth's field where it is known (hard and soft iron
/// change the magnitude, but not by that much on a vehicle that can navigate
/// by compass), else between 20 and 20 000 mG. A stuck-at-zero or saturated
/// compass falls outside.
fn field_is_plausible(magnitude: f64, earth_ned_mgauss: Option<[f64; 3]>) -> bool {
    let earth = earth_ned_mgauss
        .map(|f| f.iter().map(|v| v * v).sum::<f64>().sqrt())
        .filter(|e| e.is_finite() && *e > 1.0);
    let (lo, hi) = match earth {
        Some(e) => (0.25 * e, 4.0 * e),
        None => (20.0, 20_000.0),
    };
    magnitude >= lo && magnitude <= hi
}

/// Position variance sent: the bridge knows no position, so a large finite
/// one (10 m standard deviation) that no autopilot will lean on.
const POSITION_VARIANCE_M2: f32 = 100.0;
/// Roll and pitch come from the autopilot's own ATTITUDE; (1°)² says so.
const TILT_VARIANCE_RAD2: f32 = 3.046e-4;

/// VISION_POSITION_ESTIMATE carrying a heading: finite position (0, 0, 0)
/// because ArduPilot drops a sample with NaN position, yaw variance at index 20
/// of the upper-triangular 6×6 pose covariance.
pub fn vision_position_estimate(
    usec: u64,
    roll_rad: f64,
    pitch_rad: f64,
    yaw_rad: f64,
    yaw_variance_rad2: f64,
    reset_counter: u8,
) -> MavMessage {
    let mut covariance = [0f32; 21];
    covariance[0] = POSITION_VARIANCE_M2; // x x
    covariance[6] = POSITION_VARIANCE_M2; // y y
    covariance[11] = POSITION_VARIANCE_M2; // z z
    covariance[15] = TILT_VARIANCE_RAD2; // roll roll
    covariance[18] = TILT_VARIANCE_RAD2; // pitch pitch
    covariance[20] = yaw_variance_rad2 as f32; // yaw yaw
    MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        roll: roll_rad as f32,
        pitch: pitch_rad as f32,
        yaw: yaw_rad as f32,
        covariance,
        reset_counter,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA, RAW_IMU_DATA,
    };

    /// A vehicle turning at 10°/s; ATTITUDE drifts 0.05°/s off the truth;
    /// the compensated magnetometer heading is the truth plus ±0.5° noise,
    /// at 1 Hz. The output is asked for at 10 Hz.
    fn fused_run(tau_s: f64, seconds: f64) -> (f64, f64) {
        let mut f = HeadingFusion::new(tau_s);
        let mut rng = crate::estimator::rng::SplitMix64::new(3);
        let (mut max_step_err, mut last_err) = (0.0f64, 0.0);
        let mut prev: Option<(f64, f64)> = None;
        for k in 0..(seconds * 10.0) as usize {
            let t = k as f64 * 0.1;
            let truth = angle::wrap_pi((10.0 * t).to_radians());
            let att = angle::wrap_pi(truth + (0.05 * t).to_radians());
            if k % 10 == 0 {
                let est = Estimate {
                    heading_rad: angle::wrap_pi(truth + 0.5f64.to_radians() * rng.normal()),
                    variance_rad2: 0.5f64.to_radians().powi(2),
                };
                f.update(t, &est, att, false, true, 0.0);
            }
            let (yaw, var) = f.heading(t, att).unwrap();
            assert!(var > 0.0 && var.is_finite());
            if let Some((p_yaw, p_truth)) = prev {
                // Between two outputs the heading moves as the vehicle does.
                // Scored after the first 10 s: the first samples start a
                // running mean (a step of half the second sample's noise),
                // and no heading is sent before 150 have trained the model.
                let step = angle::diff(yaw, p_yaw) - angle::diff(truth, p_truth);
                if t > 10.0 {
                    max_step_err = max_step_err.max(step.abs());
                }
            }
            prev = Some((yaw, truth));
            last_err = angle::diff(yaw, truth);
        }
        (max_step_err.to_degrees(), last_err.abs().to_degrees())
    }

    #[test]
    fn fused_output_moves_with_the_vehicle_and_follows_the_autopilots_drift() {
        let (step, _) = fused_run(5.0, 40.0);
        // A staircase would jump by the 1 Hz sample's noise (0.5°) and the
        // drift; the fused output steps by what the motion did, within 0.25°.
        assert!(step < 0.25, "largest step error {step}°");
        // After two minutes the offset has learned the 0.05°/s drift: no lag.
        let (_, err) = fused_run(5.0, 120.0);
        assert!(err < 0.3, "error after 120 s {err}°");
        // Without fusion each sample is carried alone: jumps of the noise.
        let (step0, _) = fused_run(0.0, 40.0);
        assert!(step0 > step, "tau 0: {step0}° vs {step}°");
    }

    #[test]
    fn fused_variance_shrinks_by_what_training_showed_and_grows_when_stale() {
        let mut f = HeadingFusion::new(5.0);
        let mut rng = crate::estimator::rng::SplitMix64::new(4);
        let var = 1f64.to_radians().powi(2);
        for k in 0..3000 {
            let t = k as f64 * 0.1;
            let est = Estimate {
                heading_rad: 1.0 + 1f64.to_radians() * rng.normal(),
                variance_rad2: var,
            };
            f.update(t, &est, 1.0, true, true, 0.0);
        }
        // White noise of 1° averaged over 5 s of 10 Hz samples: about a tenth.
        let (_, v) = f.heading(300.0, 1.0).unwrap();
        assert!(v < 0.2 * var && v > 0.01 * var, "ratio {}", v / var);
        let (_, later) = f.heading(300.0 + 600.0, 1.0).unwrap();
        let (_, fresh) = f.heading(300.0, 1.0).unwrap();
        assert!(
            later > fresh,
            "ten minutes without training: more uncertain"
        );
    }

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
        assert!(out.is_empty());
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

    #[test]
    fn given_a_one_sample_yaw_glitch_then_the_time_around_it_is_not_trained_on() {
        let mut g = ReferenceGuard::default();
        let deg = f64::to_radians;
        // Turning at 10°/s, ATTITUDE at 10 Hz; the sample at 1.0 s reads 60° off.
        let mut jumps = Vec::new();
        for k in 0..20 {
            let t = k as f64 * 0.1;
            let yaw = deg(10.0 * t) + if k == 10 { deg(60.0) } else { 0.0 };
            if let Some(j) = g.on_attitude(t, yaw, deg(10.0), 0.6) {
                jumps.push(j);
                g.on_jump(j, true);
            }
        }
        assert_eq!(jumps.len(), 2);
        assert!((jumps[0] - deg(60.0)).abs() < 1e-9 && (jumps[1] + deg(60.0)).abs() < 1e-9);
        // Undone: nothing left to judge, no correction.
        assert!(g.judging.is_none() && g.correction_rad == 0.0);
        assert_eq!(g.reference(0.85, 0.0, 0.0).0, Some(0.0));
        for t in [0.95, 1.0, 1.05, 1.6] {
            assert_eq!(g.reference(t, 0.0, 0.0).0, None, "{t}");
        }
        assert!(g.reference(1.75, 0.3, 0.3).0.is_some());
    }

    #[test]
    fn given_a_lasting_step_the_magnetometer_decides_whether_it_is_followed() {
        let deg = f64::to_radians;
        for (model_agrees_with_new_yaw, followed) in [(false, false), (true, true)] {
            let mut g = ReferenceGuard::default();
            g.on_attitude(0.0, deg(30.0), 0.0, 0.6);
            let jump = g.on_attitude(0.1, deg(120.0), 0.0, 0.6).unwrap();
            g.on_jump(jump, true);
            let predicted = if model_agrees_with_new_yaw {
                deg(120.0)
            } else {
                deg(30.0)
            };
            let mut verdict = None;
            for k in 0..ReferenceGuard::VOTES {
                let (r, v) = g.reference(1.0 + k as f64 * 0.1, deg(120.0), predicted);
                assert_eq!(r, None);
                verdict = verdict.or(v);
            }
            let (step, f) = verdict.unwrap();
            assert!((step - deg(90.0)).abs() < 1e-9);
            assert_eq!(f, followed);
            let r = g.reference(5.0, deg(120.0), predicted).0.unwrap();
            let want = if followed { deg(120.0) } else { deg(30.0) };
            assert!((r - want).abs() < 1e-9, "{}", r.to_degrees());
        }
    }

    #[test]
    fn a_field_near_zero_or_far_beyond_the_earths_is_no_compass_reading() {
        let earth = Some([200.0, 0.0, 400.0]);
        assert!(field_is_plausible(450.0, earth));
        assert!(field_is_plausible(200.0, earth));
        assert!(!field_is_plausible(3.0, earth));
        assert!(!field_is_plausible(5000.0, earth));
        assert!(!field_is_plausible(f64::NAN, earth));
        assert!(field_is_plausible(450.0, None));
        assert!(!field_is_plausible(5.0, None));
    }

    #[test]
    fn the_heading_message_is_well_formed() {
        let MavMessage::VISION_POSITION_ESTIMATE(v) =
            vision_position_estimate(5, 0.1, -0.2, 3.0, 1e-4, 7)
        else {
            panic!("wrong message")
        };
        assert_eq!((v.x, v.y, v.z), (0.0, 0.0, 0.0));
        assert_eq!(v.covariance[20], 1e-4);
        assert!(v.covariance.iter().all(|c| c.is_finite() && *c >= 0.0));
        assert_eq!((v.yaw, v.reset_counter), (3.0, 7));
    }
}
