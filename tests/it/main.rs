//! The integration tests, one crate so the MAVLink dialect links once: a
//! module per area; `common` (a simulated log played through the core) and
//! `harness` (the fuzz targets' bodies, also built by `fuzz/`) are shared.

mod anomaly;
mod architecture;
mod bad_input;
mod binlog;
mod check;
mod closed_loop;
mod common;
mod disk_faults;
mod fuzz_regressions;
mod gcs_params;
mod golden;
mod gsf;
mod harness;
mod imu;
mod input;
mod link_security;
mod live;
mod models;
mod params;
mod persistence;
mod poisoning;
mod readiness;
mod replay;
mod tlog_reader;
mod uncertainty;
