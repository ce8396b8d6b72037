//! Every subsystem of the simulator draws from its own random stream, so
//! that changing one part of the options (say, the outage windows) leaves the
//! random numbers of the others (the magnetometer noise, the trajectory)
//! exactly as they were.

use crate::estimator::rng::Xoshiro256;

/// Independent random streams, one per subsystem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stream {
    /// Error-model and mission parameters, drawn once at the start.
    Params = 1,
    /// Road roughness, turbulence, wind gusts, battery current noise.
    Trajectory = 2,
    /// Magnetometer noise and drift.
    Mag = 3,
    /// Accelerometer and gyro noise.
    Imu = 4,
    /// The autopilot's attitude estimate errors.
    Attitude = 5,
    /// GPS receiver errors and quality figures.
    Gps = 6,
    /// Per-outage draws (yaw drift rate, dead-reckoning error).
    Outage = 7,
    /// Transport delay of each record.
    Jitter = 8,
    /// The vehicle's mission and airframe (track orientation, survey heading,
    /// wind): kept apart so the truth can be regenerated without the sensors.
    Mission = 9,
    /// Battery monitor readings and CPU load.
    Power = 10,
    /// The EKF3 model's own noise and the gyro error it lives with.
    Autopilot = 11,
}

impl Stream {
    /// This stream's generator for `seed`.
    pub(crate) fn rng(self, seed: u64) -> Xoshiro256 {
        Xoshiro256::new(seed, self as u64)
    }
}
