//! Truth trajectories: position, velocity, acceleration, attitude and its
//! rates, battery current, stepped at the simulator's internal rate.
//!
//! Every model keeps its attitude as integrated ZYX Euler angles: the value
//! it reports for a tick plus `dt` times the rate it reports is exactly the
//! value of the next tick. Body rates follow from those rates, so the gyro
//! integrates back to the attitude; the accelerometer is the specific force
//! of the reported acceleration. What moves the vehicle is physical for its
//! kind: a car's yaw rate is curvature × speed and it leans out of the turn;
//! a plane turns because it banks (χ̇ = g·tanφ·cosθ / V, coordinated); a
//! multicopter tilts its thrust to make the acceleration its mission asks for,
//! against drag in a gusting wind.

mod copter;
mod ground;
mod plane;

use std::f64::consts::TAU;

use nalgebra::Vector3;

use super::kinematics;
use crate::estimator::angle;
use crate::estimator::rng::Xoshiro256;

pub(crate) use copter::{Copter, CopterParams};
pub(crate) use ground::{GroundParams, GroundVehicle, Track};
pub(crate) use plane::{Plane, PlaneParams};

/// The true state at one tick.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Truth {
    pub(crate) t_s: f64,
    pub(crate) pos_ned_m: Vector3<f64>,
    pub(crate) vel_ned_m_s: Vector3<f64>,
    pub(crate) acc_ned_m_s2: Vector3<f64>,
    /// Roll, pitch, yaw (yaw unwrapped: wrap before comparing).
    pub(crate) euler_rad: [f64; 3],
    /// Rates of the Euler angles over the step that starts at this tick.
    pub(crate) euler_rate_rad_s: [f64; 3],
    /// Battery current, A; 0 where the vehicle has no current path modelled.
    pub(crate) current_a: f64,
    pub(crate) armed: bool,
    /// ArduPilot flight mode number for HEARTBEAT.custom_mode.
    pub(crate) custom_mode: u32,
}

impl Truth {
    pub(crate) fn body_rates(&self) -> Vector3<f64> {
        kinematics::body_rates(self.euler_rad, self.euler_rate_rad_s)
    }

    pub(crate) fn specific_force_body(&self) -> Vector3<f64> {
        kinematics::specific_force_body(self.euler_rad, self.acc_ned_m_s2)
    }

    pub(crate) fn yaw(&self) -> f64 {
        angle::wrap_pi(self.euler_rad[2])
    }

    pub(crate) fn ground_speed(&self) -> f64 {
        self.vel_ned_m_s.x.hypot(self.vel_ned_m_s.y)
    }
}

/// ArduPilot mode numbers used in HEARTBEAT.custom_mode.
const ROVER_AUTO: u32 = 10;
const COPTER_AUTO: u32 = 3;
const COPTER_LAND: u32 = 9;
const PLANE_AUTO: u32 = 10;

/// One of the vehicle models.
#[derive(Debug, Clone)]
pub(crate) enum Vehicle {
    Ground(Box<GroundVehicle>),
    Copter(Box<Copter>),
    Plane(Box<Plane>),
}

impl Vehicle {
    /// The truth at the current tick; then steps the state by `dt`.
    pub(crate) fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
        match self {
            Vehicle::Ground(v) => v.advance(dt, rng),
            Vehicle::Copter(v) => v.advance(dt, rng),
            Vehicle::Plane(v) => v.advance(dt, rng),
        }
    }

    /// Laps of the track, figure-eights, survey legs flown or orbits turned.
    pub(crate) fn progress(&self) -> f64 {
        match self {
            Vehicle::Ground(v) => v.s / v.p.track.length(),
            Vehicle::Copter(v) => v.legs_done as f64,
            Vehicle::Plane(v) => v.turned_rad / TAU,
        }
    }
}
