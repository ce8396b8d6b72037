#![no_main]
//! See `tests/harness/mod.rs`: the regression test runs the same function.

#[path = "../../tests/harness/mod.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    harness::core(data);
});
