//! Criterion benchmarks (issue 3): ns per report of every method through `Engine::push` on a
//! pre-generated stream (8 nodes, IMU included), the cost of a fix (multilateration) through
//! `Engine::fix`, and `evaluate` throughput in reports/s on a large simulated trace written to a
//! temporary folder and loaded (parsing included), on one core; and the replay alone per method.
//!
//! Run: `cargo bench --bench estimation` (about 2–3 minutes). Set `SWARMLOC_BENCH_SECONDS` to
//! shorten the large trace (default 600 s: 50 UAVs × 8 nodes × 10 Hz × 600 s = 2.4 M reports).

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use swarmloc::engine::{Engine, EngineConfig, Input, MethodKind};
use swarmloc::eval::{self, EvalOptions};

fn config(method: MethodKind) -> EngineConfig {
    EngineConfig { method, ..EngineConfig::default() }
}

/// Push the whole stream into a fresh engine; returns the engine (for `fix`).
fn push_all(method: MethodKind, tr: &swarmloc::trace::Trace, inputs: &[Input]) -> Engine {
    let mut e = Engine::new(config(method), &tr.nodes).unwrap();
    for u in &tr.uavs {
        e.uav_ix(u);
    }
    for i in inputs {
        black_box(e.push(i).unwrap());
    }
    e
}

fn per_report(c: &mut Criterion) {
    // One UAV, 8 nodes, 10 Hz, 60 s: 4800 reports and 600 IMU samples.
    let tr = common::synth_trace(1, 8, 10.0, 60.0, 5);
    let stream = eval::input_stream(&tr, 0.0).unwrap();
    let mut g = c.benchmark_group("push_per_report");
    g.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    g.throughput(Throughput::Elements(stream.reports as u64));
    for m in MethodKind::ALL {
        g.bench_with_input(BenchmarkId::from_parameter(m.name()), &m, |b, &m| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    let mut e = Engine::new(config(m), &tr.nodes).unwrap();
                    e.uav_ix(&tr.uavs[0]);
                    let t0 = Instant::now();
                    for i in &stream.inputs {
                        black_box(e.push(i).unwrap());
                    }
                    total += t0.elapsed();
                }
                total
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("fix");
    g.sample_size(30).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    g.throughput(Throughput::Elements(1));
    for m in [MethodKind::EkfColored, MethodKind::Tight] {
        let mut e = push_all(m, &tr, &stream.inputs);
        let t = stream.t_end;
        g.bench_function(BenchmarkId::from_parameter(m.name()), |b| b.iter(|| black_box(e.fix(0, black_box(t)))));
    }
    g.finish();
}

fn evaluate_throughput(c: &mut Criterion) {
    let seconds: f64 = std::env::var("SWARMLOC_BENCH_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(600.0);
    let tr = common::synth_trace(50, 8, 10.0, seconds, 6);
    let dir = tempfile::tempdir().unwrap();
    swarmloc::trace::write(dir.path(), &tr).unwrap();
    let reports = tr.rssi.len() as u64;
    drop(tr);

    let mut g = c.benchmark_group("evaluate");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(5));
    g.throughput(Throughput::Elements(reports));
    // Load (parse) + evaluate one method on one core.
    g.bench_function("load+evaluate/ekf-colored", |b| {
        b.iter(|| {
            let tr = swarmloc::trace::load(dir.path()).unwrap();
            let o = EvalOptions { methods: vec![MethodKind::EkfColored], threads: Some(1), ..EvalOptions::default() };
            black_box(eval::evaluate(&tr, &o, &|_| {}).unwrap())
        })
    });
    g.finish();
    // Replay + scoring only (stream prepared), per method, one core, on the first 120 s (50 UAVs ×
    // 8 nodes × 10 Hz × 120 s = 480 k reports) to keep the whole run near 2–3 minutes.
    let tr = common::truncate(&swarmloc::trace::load(dir.path()).unwrap(), 120.0);
    let stream = eval::input_stream(&tr, 0.0).unwrap();
    let mut g = c.benchmark_group("evaluate");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(5));
    g.throughput(Throughput::Elements(stream.reports as u64));
    for m in MethodKind::ALL {
        g.bench_function(BenchmarkId::new("replay", m.name()), |b| {
            b.iter(|| {
                let o = EvalOptions { methods: vec![m], threads: Some(1), ..EvalOptions::default() };
                black_box(eval::evaluate_stream(&tr, &stream, &o, &|_| {}).unwrap())
            })
        });
    }
    g.finish();
}

criterion_group!(benches, per_report, evaluate_throughput);
criterion_main!(benches);
