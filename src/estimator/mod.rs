//! The estimator: everything pure that turns typed samples into a heading and
//! its variance. It knows nothing of MAVLink, tokio or files (a test in
//! `tests/it/architecture.rs` holds it to that), so replay, the live bridge
//! and the tests all run the same numbers.

pub mod ageing;
pub mod align;
pub mod angle;
pub mod anomaly;
pub mod base_choice;
pub mod compensator;
pub mod config_check;
pub mod course_yaw;
pub mod fusion;
pub mod gps;
pub mod gsf_yaw;
pub mod gyro_yaw;
pub mod heading;
pub mod inertial;
pub mod mag_timing;
pub mod propagation;
pub mod readiness;
pub mod reference;
pub mod reference_guard;
pub mod rng;
pub mod samples;
pub mod tilt;
pub mod wavelet;
