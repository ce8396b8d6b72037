//! magbridge: learns, online, a compensator that maps a magnetometer heading to
//! the autopilot's GPS-aided heading, and sends the compensated heading back
//! over MAVLink when GPS is lost.
//!
//! # Layout
//! Each layer imports only the ones below it: `cli` → `live` / `replay` / `sim`
//! → `core` → `config` → `estimator`; `tlog` and `binlog` sit beside `core`.
//! - [`estimator`]: pure, no MAVLink, tokio or files: typed samples in, a heading and
//!   its variance out.
//!   - [`estimator::samples`]: the typed samples (magnetometer, attitude, GPS, position).
//!   - [`estimator::angle`]: wrap, difference, circular mean, interpolation on the circle.
//!   - [`estimator::heading`]: tilt compensation, magnetic heading, WMM declination.
//!   - [`estimator::align`]: attitude interpolated to the magnetometer's time.
//!   - [`estimator::propagation`]: the autopilot's yaw change between two times.
//!   - [`estimator::mag_timing`]: repeated magnetometer vectors, and the field's delay
//!     behind its time stamp.
//!   - [`estimator::tilt`]: roll and pitch from accelerometer and gyro; what a tilt error
//!     does to the heading; ours or the autopilot's.
//!   - [`estimator::gyro_yaw`]: yaw carried by the gyro alone, its bias and scale learned.
//!   - [`estimator::gsf_yaw`]: compass-free yaw from GPS velocity and the IMU (EKF-GSF).
//!   - [`estimator::course_yaw`]: a rover's yaw from its GPS track, turns included (lever arm and lag learned).
//!   - [`estimator::fusion`]: compensated headings fused with the short-term yaw change.
//!   - [`estimator::reference_guard`]: the training reference held through yaw and GPS
//!     position jumps.
//!   - [`estimator::wavelet`]: causal sliding-window Daubechies denoiser, one per field axis.
//!   - [`estimator::anomaly`]: a field that departs from the WMM and from what was
//!     learned: inflate the variance, or stop sending heading.
//!   - [`estimator::ageing`]: a frozen model's variance grows with time since training.
//!   - [`estimator::readiness`]: when a model has earned the right to send heading.
//!   - [`estimator::gps`]: the GPS health state machine and its `[gps]` section.
//!   - [`estimator::compensator`]: the compensator trait, `ModelKind`, `[compensator]`,
//!     and the models: `raw`, `paper` (the paper's network, global EKF), `deviation`
//!     (five-term curve), `field` (hard/soft iron and current against the WMM),
//!     `hybrid`, `residual`, and `wls` (the least squares two of them fit with).
//!   - [`estimator::config_check`]: the value checks' error (`key = value: must be ...`).
//!   - [`estimator::rng`]: seedable PRNGs (SplitMix64; xoshiro256** streams for the
//!     simulator).
//! - [`config`]: the TOML configuration; composes the sections the modules own;
//!   [`config::overrides`] (the `MB_*` settings and what the ground station set).
//! - [`core`]: the sans-I/O session: [`core::telemetry`] (MAVLink to samples, the boot
//!   clock), [`core::bridge`] (message in, messages out), [`core::output`] (what to
//!   send when: heading, keep-alive, the covariance per autopilot), [`core::notices`]
//!   (STATUSTEXT and NAMED_VALUE_FLOAT for the ground station), [`core::following`]
//!   (whether the autopilot's yaw follows ours), [`core::check`] (the parameters that
//!   decide whether our heading is used, read and judged), [`core::citizen`]
//!   (heartbeat, stream requests, source-set switch), [`core::session`] (all of it in
//!   one `LiveCore`, which `run` and replay both drive), [`core::param_server`] (the
//!   parameter protocol for our settings), [`core::state`] (the saved state's type and
//!   JSON).
//! - [`live`]: the live bridge (`magbridge run`) on tokio: links (a URL, or
//!   [`live::memory`] for tests on paused time), reconnects, signals;
//!   [`live::check`] (`magbridge check` over the link), [`live::store`] (the state file
//!   and the one atomic writer), [`live::signing`] (MAVLink 2 signing).
//! - [`replay`]: a tlog through the core, scored against truth; [`replay::evaluate`]
//!   (every log with every model, one table), [`replay::report`], [`replay::plot`].
//! - [`tlog`]: `.tlog` records: frames, a resynchronising sans-I/O decoder, reader,
//!   writer; [`tlog::distort`] adds hard- and soft-iron errors to a log.
//! - [`binlog`]: ArduPilot onboard logs (DataFlash `.bin`) read with the
//!   `ardupilot-binlog` crate behind a guard, as the MAVLink messages replay feeds
//!   the core; [`binlog::writer`] writes them for the simulator.
//! - [`sim`]: the simulator that writes ArduPilot-like logs with SIMSTATE truth;
//!   [`sim::standin`]: a stand-in autopilot over UDP (can sign, can bring a spoofer).
//! - [`cli`]: the command line.

pub mod binlog;
pub mod cli;
pub mod config;
pub mod core;
pub mod estimator;
pub mod live;
pub mod replay;
pub mod sim;
pub mod tlog;
