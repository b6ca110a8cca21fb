//! Cost of one `tight` update (predict + RSS update) with 8 nodes, on the filter alone and through
//! the engine (slot lookup, consistency check amortised). `cargo bench --bench tight`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix3, Vector3};
use swarmloc::engine::{Engine, EngineConfig, Input};
use swarmloc::estimation::channel::Channel;
use swarmloc::estimation::params::NoiseParams;
use swarmloc::estimation::tight::{TightFilter, TightParams};
use swarmloc::model::NodeSpec;

fn nodes() -> Vec<Vector3<f64>> {
    (0..8)
        .map(|j| {
            let a = std::f64::consts::TAU * j as f64 / 8.0;
            Vector3::new(35.0 * a.cos(), 35.0 * a.sin(), (j % 3) as f64)
        })
        .collect()
}

fn truth(t: f64) -> Vector3<f64> {
    Vector3::new(25.0 * (0.2 * t).cos(), 18.0 * (0.26 * t).sin(), 15.0)
}

fn bench(c: &mut Criterion) {
    let nodes = nodes();
    let ch = Channel::new(-40.0, 2.0);
    // Pre-computed noiseless-ish reports, 8 links at 10 Hz each.
    let reports: Vec<(f64, usize, f64)> = (0..8000)
        .map(|k| {
            let t = k as f64 * 0.0125;
            let j = k % 8;
            (t, j, ch.rssi((truth(t) - nodes[j]).norm()) + ((k * 7919) % 13) as f64 * 0.3 - 1.8)
        })
        .collect();
    c.bench_function("tight filter: predict + RSS update, 8 nodes", |b| {
        let mut f = TightFilter::new(
            0.0,
            truth(0.0),
            Matrix3::identity() * 4.0,
            TightParams::default(),
            NoiseParams::default(),
        );
        let mut k = 0usize;
        let mut t0 = 0.0;
        b.iter(|| {
            let (t, j, y) = reports[k % reports.len()];
            if k % reports.len() == 0 && k > 0 {
                t0 += 100.0;
            }
            k += 1;
            f.predict(t0 + t).unwrap();
            black_box(f.update_rssi(j, &nodes[j], &ch, y, 4.0).unwrap());
        })
    });
    let specs: Vec<NodeSpec> = nodes
        .iter()
        .enumerate()
        .map(|(j, p)| NodeSpec {
            node: format!("n{j}"),
            pos: Some([p.x, p.y, p.z]),
            p0_dbm: Some(-40.0),
            gamma: Some(2.0),
        })
        .collect();
    c.bench_function("tight engine: push one RSSI report, 8 nodes", |b| {
        let mut e = Engine::new(EngineConfig::default(), &specs).unwrap();
        let uav = e.uav_ix("u");
        let mut k = 0usize;
        let mut t0 = 0.0;
        b.iter(|| {
            let (t, j, y) = reports[k % reports.len()];
            if k % reports.len() == 0 && k > 0 {
                t0 += 100.0;
            }
            k += 1;
            black_box(e.push(&Input::Rssi { t: t0 + t, uav, node: j as u32, rssi_dbm: y }).unwrap());
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
