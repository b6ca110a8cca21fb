//! Trace parsing throughput: `trace::load` of a large simulated trace
//! (50 UAVs × 8 nodes × 10 Hz × 600 s = 2.4 M RSSI rows, plus IMU and truth rows).
//!
//! `cargo bench --bench trace_load`; criterion reports rows/s over all files of the trace.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use swarmloc::trace::{self, simulate::SimConfig};

fn bench_load(c: &mut Criterion) {
    let cfg =
        SimConfig { uavs: 50, nodes: 8, rate_hz: 10.0, duration_s: 600.0, imu_rate_hz: 10.0, ..SimConfig::default() };
    let t = trace::simulate::simulate(&cfg).expect("simulate");
    let dir = tempfile::tempdir().expect("tempdir");
    trace::write(dir.path(), &t).expect("write");
    let rows = (t.rssi.len() + t.imu.len() + t.truth.len() + t.node_track.len() + t.nodes.len()) as u64;
    println!(
        "trace: {} rssi, {} imu, {} truth, {} node_track rows",
        t.rssi.len(),
        t.imu.len(),
        t.truth.len(),
        t.node_track.len()
    );

    let mut g = c.benchmark_group("trace");
    g.sample_size(10);
    g.throughput(Throughput::Elements(rows));
    g.bench_function("load_50uav_8node_10hz_600s", |b| b.iter(|| trace::load(dir.path()).expect("load")));
    g.throughput(Throughput::Elements(t.rssi.len() as u64));
    g.bench_function("write_50uav_8node_10hz_600s", |b| b.iter(|| trace::write(dir.path(), &t).expect("write")));
    g.finish();
}

criterion_group!(benches, bench_load);
criterion_main!(benches);
