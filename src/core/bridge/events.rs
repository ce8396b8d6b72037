//! The core's public types: what it sends, what it reports, what it counts.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use crate::estimator::anomaly::Verdict;
use crate::estimator::compensator::Estimate;
use crate::estimator::gps::{GpsFail, GpsState};
use crate::estimator::readiness::NotReady;
use crate::estimator::tilt::TiltChoice;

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
