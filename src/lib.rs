//! magbridge: learns, online, a compensator that maps a magnetometer heading to
//! the autopilot's GPS-aided heading, and sends the compensated heading back
//! over MAVLink when GPS is lost.
//!
//! # Layout
//! - [`angle`]: wrap, difference, circular mean, interpolation on the circle.
//! - [`tlog`]: `.tlog` records (UNIX µs + raw MAVLink packet): frames, a resynchronising
//!   streaming decoder and reader, writer.
//! - [`distort`]: copies a tlog with hard- and soft-iron errors added to every magnetometer
//!   vector, to test compensators on simulator logs.
//! - [`compensator`]: the compensator trait and the models behind it
//!   ([`compensator::paper`]: the paper's network trained by a global EKF).
//! - [`wavelet`]: causal sliding-window Daubechies wavelet denoiser, one per field axis.
//! - [`config_error`]: a bad configuration value, named by key, value and what is accepted.
//! - [`sim`]: the simulator that writes ArduPilot-like telemetry logs with SIMSTATE truth.
//! - [`rng`]: SplitMix64, a tiny seedable PRNG for initialisation and seeded tests.

pub mod angle;
pub mod compensator;
pub mod config_error;
pub mod distort;
pub mod rng;
pub mod sim;
pub mod tlog;
pub mod wavelet;
