//! magbridge: learns, online, a compensator that maps a magnetometer heading to
//! the autopilot's GPS-aided heading, and sends the compensated heading back
//! over MAVLink when GPS is lost.
//!
//! # Layout
//! - [`anomaly`]: a field that departs from the WMM and from what was learned: inflate
//!   the variance, or stop sending heading.
//! - [`angle`]: wrap, difference, circular mean, interpolation on the circle.
//! - [`tlog`]: `.tlog` records (UNIX µs + raw MAVLink packet): frames, a resynchronising
//!   streaming decoder and reader, writer.
//! - [`distort`]: copies a tlog with hard- and soft-iron errors added to every magnetometer
//!   vector, to test compensators on simulator logs.
//! - [`telemetry`]: the boundary: MAVLink messages to typed domain samples, the boot clock.
//! - [`heading`]: tilt compensation, magnetic heading, WMM declination.
//! - [`align`]: attitude interpolated to the magnetometer's time.
//! - [`gps`]: the GPS health state machine.
//! - [`compensator`]: the compensator trait and the models behind it
//!   ([`compensator::paper`]: the paper's network trained by a global EKF;
//!   [`compensator::deviation`]: the five-term deviation curve by recursive least squares;
//!   [`compensator::field`]: online hard/soft-iron and current calibration against the
//!   WMM field; [`compensator::hybrid`]: the field calibration, then a heading
//!   model on what it leaves; [`compensator::wls`]: the regularised weighted least squares both fit with).
//! - [`wavelet`]: causal sliding-window Daubechies wavelet denoiser, one per field axis.
//! - [`readiness`]: when a model has earned the right to send heading.
//! - [`bridge`]: the sans-I/O core: message in, messages to send out.
//! - [`state`]: the saved state (model, readiness, position, declination, vehicle and compass)
//!   and its atomic file in `state.dir`.
//! - [`live`]: the live bridge (`magbridge run`): the core on a MAVLink link with tokio,
//!   heartbeats, stream requests, source-set switching, link faults
//!   ([`live::citizen`]: those duties sans-I/O; [`live::signing`]: MAVLink 2 signing;
//!   [`live::standin`]: a stand-in autopilot over UDP, which can sign and bring a spoofer).
//! - [`evaluate`]: every log with every model, in one table.
//! - [`replay`]: a tlog through the core, scored against truth; [`report`] and [`plot`] show it.
//! - [`sim`]: the simulator that writes ArduPilot-like telemetry logs with SIMSTATE truth.
//! - [`config`], [`config_error`]: the TOML configuration and its checks.
//! - [`rng`]: SplitMix64, a tiny seedable PRNG for initialisation, the simulator and tests.
//! - [`cli`]: the command line.

pub mod ageing;
pub mod align;
pub mod angle;
pub mod anomaly;
pub mod bridge;
pub mod cli;
pub mod compensator;
pub mod config;
pub mod config_error;
pub mod distort;
pub mod evaluate;
pub mod gps;
pub mod heading;
pub mod live;
pub mod plot;
pub mod propagation;
pub mod readiness;
pub mod replay;
pub mod report;
pub mod rng;
pub mod sim;
pub mod state;
pub mod telemetry;
pub mod tlog;
pub mod wavelet;
