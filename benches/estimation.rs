//! Criterion benchmarks (issue 3): ns per report of every method through `Engine::push` on a
//! pre-generated stream (8 nodes, IMU included), the cost of a fix (multilateration) through
//! `Engine::fix`, and — the figure — `evaluate_one_core/<method>`: `evaluate` throughput
//! in reports/s of one method on one core, parsing included (a simulated 50 UAV × 8 node × 10 Hz
//! trace written to a temporary folder, then load + stream + replay + scoring per iteration);
//! `evaluate_parts/load` and `evaluate_parts/replay/<method>` split it into parsing and replay.
//!
//! Run: `CARGO_INCREMENTAL=0 cargo bench --bench estimation` (about 2–3 minutes; add a filter
//! such as `-- evaluate_one_core` for one group). The trace lasts `SWARMLOC_BENCH_SECONDS`
//! (default 120 s = 480 k reports; 600 s = the 2.4 M reports, about 4× longer to run).

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group, criterion_main};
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
    let seconds: f64 = std::env::var("SWARMLOC_BENCH_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(120.0);
    let tr = common::synth_trace(50, 8, 10.0, seconds, 6);
    let dir = tempfile::tempdir().unwrap();
    swarmloc::trace::write(dir.path(), &tr).unwrap();
    let reports = tr.rssi.len() as u64;
    drop(tr);

    // The figure of issue 3: `evaluate` of one method on one core, parsing included — load the
    // trace folder, build the stream and the truth table, replay, score. Throughput = reports/s.
    // Flat sampling with a short target: one iteration per sample (10 per method) keeps the run short.
    let mut g = c.benchmark_group("evaluate_one_core");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(2));
    g.sampling_mode(SamplingMode::Flat);
    g.throughput(Throughput::Elements(reports));
    for m in MethodKind::ALL {
        g.bench_function(BenchmarkId::from_parameter(m.name()), |b| {
            b.iter(|| {
                let tr = swarmloc::trace::load(dir.path()).unwrap();
                let o = EvalOptions { methods: vec![m], threads: Some(1), ..EvalOptions::default() };
                black_box(eval::evaluate(&tr, &o, &|_| {}).unwrap())
            })
        });
    }
    g.finish();

    // The parts: loading (parsing) alone, and replay + scoring alone (stream prepared) per method.
    let mut g = c.benchmark_group("evaluate_parts");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(2));
    g.sampling_mode(SamplingMode::Flat);
    g.throughput(Throughput::Elements(reports));
    g.bench_function("load", |b| b.iter(|| black_box(swarmloc::trace::load(dir.path()).unwrap())));
    let tr = swarmloc::trace::load(dir.path()).unwrap();
    let stream = eval::input_stream(&tr, 0.0).unwrap();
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
