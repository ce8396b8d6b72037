//! MAVLink out: what to send (the heading, a keep-alive, or nothing) and the
//! heading as ArduPilot and PX4 take it.
//!
//! ArduPilot (GCS_Common, AP_VisualOdom_MAV, as read from its source): every
//! pose message handled keeps VisOdom healthy for 300 ms, which arming needs
//! with `VISO_TYPE = 1`; a message is passed to EKF3 only when its quality is
//! at least `VISO_QUAL_MIN` (default 0), and VISION_POSITION_ESTIMATE always
//! carries quality 0. EKF3 fuses the yaw only on a source set whose yaw is
//! ExternalNav, and resets its yaw to ours when it switches to one.

use mavlink::dialects::ardupilotmega::{
    MavEstimatorType, MavFrame, MavMessage, ODOMETRY_DATA, VISION_POSITION_ESTIMATE_DATA,
};

use crate::config::{CovarianceEncoding, SendPolicy};

/// Position variance sent: the bridge knows no position, so a large finite
/// one (10 m standard deviation) that no autopilot will lean on.
const POSITION_VARIANCE_M2: f32 = 100.0;
/// Roll and pitch come from the autopilot's own ATTITUDE; (1°)² says so (PX4).
const TILT_VARIANCE_RAD2: f32 = 3.046e-4;

/// Which autopilot firmware is on the other end, from its heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Firmware {
    ArduPilot,
    Px4,
    Other,
}

impl Firmware {
    pub fn name(self) -> &'static str {
        match self {
            Firmware::ArduPilot => "ArduPilot",
            Firmware::Px4 => "PX4",
            Firmware::Other => "an autopilot of unknown firmware",
        }
    }
}

/// What goes out at the next send time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transmit {
    Nothing,
    /// ODOMETRY that ArduPilot counts for VisOdom health and never fuses.
    KeepAlive,
    /// VISION_POSITION_ESTIMATE with the learned heading.
    Heading,
}

/// The send decision. `heading_earned`: the model is ready, no anomaly
/// withholds the heading and the fusion has one. `firmware` is `None` until
/// the autopilot's heartbeat is seen.
pub fn decide(
    policy: SendPolicy,
    firmware: Option<Firmware>,
    gps_healthy: bool,
    heading_earned: bool,
) -> Transmit {
    let heading_or = |otherwise: Transmit| {
        if heading_earned {
            Transmit::Heading
        } else {
            otherwise
        }
    };
    match policy {
        SendPolicy::Always => heading_or(Transmit::Nothing),
        SendPolicy::Outage if gps_healthy => Transmit::Nothing,
        SendPolicy::Outage => heading_or(Transmit::Nothing),
        SendPolicy::Auto => match firmware {
            Some(Firmware::ArduPilot) => heading_or(Transmit::KeepAlive),
            // PX4 fuses vision yaw whenever it gets it: streaming while GPS is
            // good would make ATTITUDE follow us while we train on it.
            _ => decide(SendPolicy::Outage, firmware, gps_healthy, heading_earned),
        },
    }
}

/// The encoding for `firmware` (`None`: not yet known, MAVLink's meaning).
pub fn encoding_for(setting: CovarianceEncoding, firmware: Option<Firmware>) -> Encoding {
    match (setting, firmware) {
        (CovarianceEncoding::Ardupilot, _) => Encoding::ArduPilot,
        (CovarianceEncoding::Px4, _) => Encoding::Px4,
        (CovarianceEncoding::Auto, Some(Firmware::ArduPilot)) => Encoding::ArduPilot,
        (CovarianceEncoding::Auto, _) => Encoding::Px4,
    }
}

/// How the yaw σ goes into the pose covariance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// cov[15] = cov[18] = 0, cov[20] = σ^1.5: ArduPilot releases compute
    /// `cbrt(c15² + c18² + c20²)` = σ exactly; its newer `sqrt(c15 + c18 +
    /// c20)` gives σ^0.75, which is at least σ for σ below 1 rad (cautious).
    ArduPilot,
    /// cov[20] = σ² (PX4 and the MAVLink definition), roll/pitch (1°)².
    Px4,
}

/// The pose covariance (upper triangle of 6×6, row-major) for a yaw variance.
/// Position variances are finite: a NaN anywhere with a finite cov[0] makes
/// ArduPilot raise an internal error.
pub fn pose_covariance(yaw_variance_rad2: f64, encoding: Encoding) -> [f32; 21] {
    let variance = if yaw_variance_rad2.is_finite() {
        yaw_variance_rad2.max(0.0)
    } else {
        // No finite σ: say "as uncertain as a heading can be" (π rad).
        std::f64::consts::PI * std::f64::consts::PI
    };
    let mut c = [0f32; 21];
    c[0] = POSITION_VARIANCE_M2; // x x
    c[6] = POSITION_VARIANCE_M2; // y y
    c[11] = POSITION_VARIANCE_M2; // z z
    match encoding {
        Encoding::ArduPilot => {
            c[20] = variance.sqrt().powf(1.5) as f32;
        }
        Encoding::Px4 => {
            c[15] = TILT_VARIANCE_RAD2; // roll roll
            c[18] = TILT_VARIANCE_RAD2; // pitch pitch
            c[20] = variance as f32; // yaw yaw
        }
    }
    c
}

/// VISION_POSITION_ESTIMATE carrying a heading: finite position (0, 0, 0)
/// because ArduPilot drops a sample with NaN position.
pub fn vision_position_estimate(
    usec: u64,
    roll_rad: f64,
    pitch_rad: f64,
    yaw_rad: f64,
    yaw_variance_rad2: f64,
    reset_counter: u8,
    encoding: Encoding,
) -> MavMessage {
    MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        roll: roll_rad as f32,
        pitch: pitch_rad as f32,
        yaw: yaw_rad as f32,
        covariance: pose_covariance(yaw_variance_rad2, encoding),
        reset_counter,
    })
}

/// The keep-alive: ODOMETRY in the only frames ArduPilot handles (LOCAL_FRD
/// pose, BODY_FRD twist; any other pair is dropped without counting), with
/// quality −1 ("failed"), below any `VISO_QUAL_MIN` ≥ 0, so it is counted for
/// VisOdom health but passed neither to the position/yaw nor the velocity
/// path. Should the quality be ignored (a MAVLink 1 link drops the extension
/// field; `VISO_QUAL_MIN = -1`), the velocities and angular rates are NaN,
/// which EKF3 drops; the pose is at the origin with the autopilot's own
/// attitude (`attitude_rad`: roll, pitch, yaw of its newest ATTITUDE; the
/// identity before one), so that a firmware that ignores the quality and
/// resets its yaw to it at a switch to an ExternalNav yaw set resets it to
/// what it already was; the NaN in both covariances' first element makes
/// ArduPilot take its VISO_*_M_NSE noise instead of reading the rest.
pub fn odometry_keepalive(
    usec: u64,
    attitude_rad: Option<(f64, f64, f64)>,
    reset_counter: u8,
) -> MavMessage {
    let mut unknown = [0f32; 21];
    unknown[0] = f32::NAN;
    let q = attitude_rad
        .map(|(r, p, y)| quaternion_from_euler(r, p, y))
        .filter(|q| q.iter().all(|v| v.is_finite()))
        .unwrap_or([1.0, 0.0, 0.0, 0.0]);
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec: usec,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        q,
        vx: f32::NAN,
        vy: f32::NAN,
        vz: f32::NAN,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: unknown,
        velocity_covariance: unknown,
        frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_UNKNOWN,
        quality: -1,
    })
}

/// The quaternion (w, x, y, z) of a ZYX (yaw, pitch, roll) rotation, body to NED.
fn quaternion_from_euler(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> [f32; 4] {
    let (sr, cr) = (0.5 * roll_rad).sin_cos();
    let (sp, cp) = (0.5 * pitch_rad).sin_cos();
    let (sy, cy) = (0.5 * yaw_rad).sin_cos();
    [
        (cr * cp * cy + sr * sp * sy) as f32,
        (sr * cp * cy - cr * sp * sy) as f32,
        (cr * sp * cy + sr * cp * sy) as f32,
        (cr * cp * sy - sr * sp * cy) as f32,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn given_the_autopilots_attitude_the_keepalive_carries_its_yaw_back() {
        let (r, p, y) = (0.1, -0.2, 2.5);
        let MavMessage::ODOMETRY(o) = odometry_keepalive(1, Some((r, p, y)), 0) else {
            panic!("not ODOMETRY");
        };
        let [w, x, qy, z] = o.q.map(f64::from);
        // The ZYX yaw back out of the quaternion, as ArduPilot's to_euler does.
        let yaw = (2.0 * (w * z + x * qy)).atan2(1.0 - 2.0 * (qy * qy + z * z));
        let roll = (2.0 * (w * x + qy * z)).atan2(1.0 - 2.0 * (x * x + qy * qy));
        let pitch = (2.0 * (w * qy - z * x)).asin();
        assert!((yaw - y).abs() < 1e-6 && (roll - r).abs() < 1e-6 && (pitch - p).abs() < 1e-6);
        let MavMessage::ODOMETRY(o) = odometry_keepalive(1, Some((f64::NAN, 0.0, 0.0)), 0) else {
            panic!("not ODOMETRY");
        };
        assert_eq!(o.q, [1.0, 0.0, 0.0, 0.0]);
    }

    /// ArduPilot's angErr as releases up to 4.6 compute it (GCS_Common).
    fn ang_err_cbrt(c: &[f32; 21]) -> f64 {
        let (a, b, y) = (c[15] as f64, c[18] as f64, c[20] as f64);
        (a * a + b * b + y * y).cbrt()
    }

    /// ArduPilot's angErr as master computes it since early 2026.
    fn ang_err_sqrt(c: &[f32; 21]) -> f64 {
        (c[15] as f64 + c[18] as f64 + c[20] as f64).sqrt()
    }

    #[test]
    fn given_the_ardupilot_encoding_then_its_release_formula_returns_our_sigma() {
        for sigma_deg in [0.5, 2.0, 5.0, 9.3, 30.0] {
            let sigma = f64::to_radians(sigma_deg);
            let c = pose_covariance(sigma * sigma, Encoding::ArduPilot);
            let back = ang_err_cbrt(&c);
            assert!(
                (back - sigma).abs() < 1e-6 * sigma.max(1e-3) + 1e-7,
                "{sigma_deg}°: cbrt gives {}°",
                back.to_degrees()
            );
            // The newer sqrt formula: σ^0.75, never below σ under 1 rad.
            let newer = ang_err_sqrt(&c);
            assert!((newer - sigma.powf(0.75)).abs() < 1e-5, "{newer}");
            assert!(newer >= sigma, "{sigma_deg}°: {newer} < {sigma}");
        }
        // 2° → 0.0349 rad: the release formula gives 0.0349, master 0.0808 (4.63°).
        let c = pose_covariance(f64::to_radians(2.0).powi(2), Encoding::ArduPilot);
        assert!((ang_err_cbrt(&c).to_degrees() - 2.0).abs() < 1e-4);
        assert!((ang_err_sqrt(&c).to_degrees() - 4.627).abs() < 0.01);
    }

    #[test]
    fn given_the_px4_encoding_then_index_20_is_the_yaw_variance() {
        let var = f64::to_radians(3.0).powi(2);
        let c = pose_covariance(var, Encoding::Px4);
        assert!((c[20] as f64 - var).abs() < 1e-9);
        assert_eq!(c[15], TILT_VARIANCE_RAD2);
        // PX4 takes max(cov[20], EKF2_EVA_NOISE, 1e-4): with EVA_NOISE at its
        // 0.05 minimum read unsquared, a 3° σ is floored at 0.05 rad².
        let px4 = (c[20] as f64).max(0.05).max(1e-4);
        assert_eq!(px4, 0.05);
    }

    #[test]
    fn every_covariance_sent_is_finite_and_not_negative() {
        for var in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e-6, 4.0] {
            for e in [Encoding::ArduPilot, Encoding::Px4] {
                let c = pose_covariance(var, e);
                assert!(c.iter().all(|v| v.is_finite() && *v >= 0.0), "{var} {e:?}");
                assert_eq!((c[0], c[6], c[11]), (100.0, 100.0, 100.0));
            }
        }
    }

    #[test]
    fn the_heading_message_is_well_formed() {
        let MavMessage::VISION_POSITION_ESTIMATE(v) =
            vision_position_estimate(5, 0.1, -0.2, 3.0, 1e-4, 7, Encoding::Px4)
        else {
            panic!("wrong message")
        };
        assert_eq!((v.x, v.y, v.z), (0.0, 0.0, 0.0));
        assert_eq!(v.covariance[20], 1e-4);
        assert!(v.covariance.iter().all(|c| c.is_finite() && *c >= 0.0));
        assert_eq!((v.yaw, v.reset_counter), (3.0, 7));
    }

    #[test]
    fn the_keepalive_is_counted_by_ardupilot_and_never_fused() {
        let MavMessage::ODOMETRY(o) = odometry_keepalive(1_000_000, None, 3) else {
            panic!("wrong message")
        };
        // The frame pair ArduPilot's handle_odometry accepts (20, 12).
        assert_eq!(o.frame_id as u8, 20);
        assert_eq!(o.child_frame_id as u8, 12);
        // Below VISO_QUAL_MIN's default 0: AP_VisualOdom does not consume it.
        assert_eq!(o.quality, -1);
        assert_eq!((o.x, o.y, o.z), (0.0, 0.0, 0.0));
        assert_eq!(o.q, [1.0, 0.0, 0.0, 0.0]);
        assert!(o.vx.is_nan() && o.vy.is_nan() && o.vz.is_nan());
        assert!(o.rollspeed.is_nan() && o.yawspeed.is_nan());
        assert!(o.pose_covariance[0].is_nan() && o.velocity_covariance[0].is_nan());
        assert!(o.pose_covariance[1..].iter().all(|c| *c == 0.0));
        assert_eq!((o.time_usec, o.reset_counter), (1_000_000, 3));
    }

    #[test]
    fn given_each_policy_when_deciding_then_the_autopilot_gets_what_it_can_take() {
        use Firmware::*;
        use SendPolicy::*;
        use Transmit::*;
        let ap = Some(ArduPilot);
        // Auto on ArduPilot: a stream from the heartbeat, the heading once earned.
        assert_eq!(decide(Auto, ap, true, false), KeepAlive);
        assert_eq!(decide(Auto, ap, false, false), KeepAlive);
        assert_eq!(decide(Auto, ap, true, true), Heading);
        assert_eq!(decide(Auto, ap, false, true), Heading);
        // Auto on PX4, unknown firmware or before the heartbeat: as outage.
        for fw in [Some(Px4), Some(Other), None] {
            assert_eq!(decide(Auto, fw, true, true), Nothing);
            assert_eq!(decide(Auto, fw, false, true), Heading);
            assert_eq!(decide(Auto, fw, false, false), Nothing);
        }
        // The explicit policies keep their meaning on any autopilot.
        assert_eq!(decide(Outage, ap, true, true), Nothing);
        assert_eq!(decide(Outage, ap, false, true), Heading);
        assert_eq!(decide(Outage, ap, false, false), Nothing);
        assert_eq!(decide(Always, ap, true, true), Heading);
        assert_eq!(decide(Always, ap, true, false), Nothing);
    }

    #[test]
    fn the_encoding_follows_the_heartbeat_unless_set() {
        use CovarianceEncoding as C;
        assert_eq!(
            encoding_for(C::Auto, Some(Firmware::ArduPilot)),
            Encoding::ArduPilot
        );
        assert_eq!(encoding_for(C::Auto, Some(Firmware::Px4)), Encoding::Px4);
        assert_eq!(encoding_for(C::Auto, None), Encoding::Px4);
        assert_eq!(
            encoding_for(C::Px4, Some(Firmware::ArduPilot)),
            Encoding::Px4
        );
        assert_eq!(
            encoding_for(C::Ardupilot, Some(Firmware::Px4)),
            Encoding::ArduPilot
        );
    }
}
