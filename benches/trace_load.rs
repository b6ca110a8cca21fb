//! Trace parsing throughput: `trace::load` of a large simulated trace
//! (50 UAVs × 8 nodes × 10 Hz × 600 s = 2.4 M RSSI rows, plus IMU and truth rows).
//!
//! `cargo bench --bench trace_load`; criterion reports rows/s over all files of the trace (wall
//! clock). Before that, the on-CPU time of the loading thread (Linux `/proc/thread-self/schedstat`)
//! is printed for a few loads, so the figure can be read on a shared, oversubscribed machine.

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

    // The same RSSI alone (nodes.csv + rssi.csv): what `evaluate` must parse at the least.
    let rssi_only = tempfile::tempdir().expect("tempdir");
    for f in ["nodes.csv", "rssi.csv", "node_track.csv"] {
        std::fs::copy(dir.path().join(f), rssi_only.path().join(f)).expect("copy");
    }
    let rssi_rows = (t.rssi.len() + t.node_track.len() + t.nodes.len()) as u64;
    for _ in 0..3 {
        on_cpu("all files", dir.path(), rows);
        on_cpu("rssi only", rssi_only.path(), rssi_rows);
    }

    let mut g = c.benchmark_group("trace");
    g.sample_size(10);
    g.throughput(Throughput::Elements(rows));
    g.bench_function("load_50uav_8node_10hz_600s", |b| b.iter(|| trace::load(dir.path()).expect("load")));
    g.throughput(Throughput::Elements(t.rssi.len() as u64));
    g.bench_function("write_50uav_8node_10hz_600s", |b| b.iter(|| trace::write(dir.path(), &t).expect("write")));
    g.finish();
}

/// Load `dir` once; print wall-clock and on-CPU throughput.
fn on_cpu(label: &str, dir: &std::path::Path, rows: u64) {
    let (cpu0, wall0) = (thread_cpu_ns(), std::time::Instant::now());
    let loaded = trace::load(dir).expect("load");
    let (cpu, wall) = (thread_cpu_ns().zip(cpu0).map(|(b, a)| b - a), wall0.elapsed().as_secs_f64());
    std::hint::black_box(&loaded);
    let wall_rate = rows as f64 / wall / 1e6;
    match cpu {
        Some(ns) => {
            let s = ns as f64 / 1e9;
            println!(
                "load {label}: {rows} rows, wall {wall:.3} s ({wall_rate:.2} M rows/s), on-CPU {s:.3} s ({:.2} M rows/s)",
                rows as f64 / s / 1e6
            )
        }
        None => println!("load {label}: {rows} rows, wall {wall:.3} s ({wall_rate:.2} M rows/s)"),
    }
}

/// Time this thread has spent on a CPU (ns), where the kernel reports it.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

criterion_group!(benches, bench_load);
criterion_main!(benches);
