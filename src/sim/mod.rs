//! Simulator: writes ArduPilot-like telemetry logs (`.tlog`) with ground
//! truth, for testing compensators without a vehicle.

#[allow(dead_code)]
mod kinematics;
#[allow(dead_code)]
mod rng;
#[allow(dead_code)]
mod vehicles;
#[allow(dead_code)]
mod magnetometer;
