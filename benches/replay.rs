//! Replay throughput: messages per second through the whole replay (tlog
//! decoding, the telemetry boundary, the bridge core with the default model).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use magbridge::config::Config;
use magbridge::replay::{replay, ReplayOptions};

fn bench_replay(c: &mut Criterion) {
    let log = Path::new(env!("CARGO_MANIFEST_DIR")).join(magbridge::cli::DEMO_LOG);
    let cfg = Config::embedded();
    let opts = ReplayOptions {
        outages: vec![magbridge::cli::DEMO_OUTAGE],
        ..Default::default()
    };
    let messages = match replay(&cfg, &log, &opts) {
        Ok(r) => r.messages,
        Err(e) => panic!("{e}"),
    };
    let mut g = c.benchmark_group("replay");
    g.throughput(Throughput::Elements(messages));
    g.sample_size(10);
    g.bench_function("car-loop_seed1", |b| {
        b.iter(|| replay(&cfg, &log, &opts).map(|r| r.messages))
    });
    g.finish();
}

criterion_group!(benches, bench_replay);
criterion_main!(benches);
