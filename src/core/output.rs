//! MAVLink out: the heading as ArduPilot and PX4 take it.

use mavlink::dialects::ardupilotmega::{MavMessage, VISION_POSITION_ESTIMATE_DATA};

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
