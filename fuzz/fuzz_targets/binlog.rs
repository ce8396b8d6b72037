#![no_main]
//! See `tests/it/harness.rs`: the regression test runs the same function.

#[path = "../../tests/it/harness.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| harness::binlog(data));
