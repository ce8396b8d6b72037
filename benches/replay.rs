//! Replay throughput: messages per second through the whole replay (tlog
//! decoding, the telemetry boundary, the bridge core with the default model),
//! and the tlog decoder alone.

use std::path::{Path, PathBuf};

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use magbridge::config::Config;
use magbridge::replay::{replay, ReplayOptions};
use magbridge::tlog::TlogReader;

fn log(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl-logs")
        .join(name)
}

fn bench_replay(c: &mut Criterion) {
    let cfg = Config::embedded();
    let mut g = c.benchmark_group("replay");
    g.sample_size(10);
    // car-loop: RAW_IMU 10 Hz (a quarter of the messages); copter-survey: RAW_IMU 50 Hz (60 %).
    for (name, outage) in [
        ("car-loop_seed1.tlog", (480.0, 600.0)),
        ("copter-survey_seed1.tlog", (420.0, 600.0)),
    ] {
        let path = log(name);
        let opts = ReplayOptions {
            outages: vec![outage],
            ..Default::default()
        };
        let messages = match replay(&cfg, &path, &opts) {
            Ok(r) => r.messages,
            Err(e) => panic!("{e}"),
        };
        g.throughput(Throughput::Elements(messages));
        g.bench_function(name, |b| {
            b.iter(|| replay(&cfg, &path, &opts).map(|r| r.messages))
        });
    }
    g.finish();

    let bytes = match std::fs::read(log("copter-survey_seed1.tlog")) {
        Ok(b) => b,
        Err(e) => panic!("{e}"),
    };
    let records = TlogReader::new(&bytes[..]).count() as u64;
    let mut g = c.benchmark_group("tlog");
    g.throughput(Throughput::Elements(records));
    g.bench_function("decode copter-survey_seed1.tlog", |b| {
        b.iter(|| TlogReader::new(&bytes[..]).filter(|r| r.is_ok()).count())
    });
    g.finish();
}

criterion_group!(benches, bench_replay);
criterion_main!(benches);
