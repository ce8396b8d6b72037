//! The sans-I/O core: MAVLink in ([`telemetry`], the boot clock), the
//! estimator in between ([`bridge`]), MAVLink out, and the duties of a good
//! citizen on the link ([`citizen`]). Time comes from the messages; nothing
//! here touches a socket, a file or the wall clock.

pub mod bridge;
pub mod check;
pub mod citizen;
pub mod compass_cal;
pub mod following;
pub mod notices;
pub mod output;
pub mod param_server;
pub mod session;
pub mod state;
pub mod telemetry;
