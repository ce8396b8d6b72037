//! magbridge: learns, online, a compensator that maps a magnetometer heading to
//! the autopilot's GPS-aided heading, and sends the compensated heading back
//! over MAVLink when GPS is lost.
//!
//! # Layout
//! - [`angle`]: wrap, difference, circular mean, interpolation on the circle.
//! - [`tlog`]: `.tlog` records (UNIX µs + raw MAVLink packet): frames, streaming decoder, writer.
//! - [`compensator`]: the compensator trait and the models behind it.
//! - [`sim`]: simulator writing ArduPilot-like `.tlog` files with ground truth (four scenarios).

pub mod angle;
pub mod compensator;
pub mod sim;
pub mod tlog;
