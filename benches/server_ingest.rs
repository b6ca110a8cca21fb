//! End-to-end ingestion capacity of the server: concurrent HTTP clients post batches of 500
//! reports to a real server (in-process, loopback, temporary SQLite file); every batch is
//! committed (group commit) before its `200`, and goes through the engine. Throughput is in
//! reports per second (criterion "elem/s").
//!
//! `cargo bench --bench server_ingest` (variants: fsync at every commit or WAL-NORMAL; the cheap
//! `baseline` method or the default `tight`).

use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use serde_json::{Value, json};
use swarmloc::engine::{EngineConfig, MethodKind};
use swarmloc::server::{ServerConfig, run};
use swarmloc::storage::SyncMode;

const BATCH: usize = 500;
const CLIENTS: usize = 8;
const UAVS: usize = 20;
const NODES: usize = 6;

fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

fn batch(seq: u64) -> Value {
    let t0 = now() - 0.5;
    let reports: Vec<Value> = (0..BATCH)
        .map(|i| {
            let k = seq as usize * BATCH + i;
            json!({"t": t0 + i as f64 * 1e-4, "uav": format!("uav-{}", k % UAVS), "node": format!("gs-{}", k % NODES),
                   "rssi_dbm": -60.0 - (k % 30) as f64})
        })
        .collect();
    json!({ "reports": reports })
}

fn bench_variant(c: &mut Criterion, name: &str, sync: SyncMode, method: MethodKind) {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = ServerConfig {
        db: dir.path().join("bench.db").into(),
        sync,
        engine: EngineConfig { method, ..EngineConfig::default() },
        ..ServerConfig::default()
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (base, server) = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let server = tokio::spawn(run(config, listener, async move {
            let _ = stopped.await;
        }));
        let client = reqwest::Client::new();
        for _ in 0..200 {
            if client.get(format!("{base}/healthz")).send().await.is_ok() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        for n in 0..NODES {
            let a = n as f64;
            let r = client
                .put(format!("{base}/api/v1/nodes/gs-{n}"))
                .json(&json!({"x": 100.0 * a.cos(), "y": 100.0 * a.sin(), "z": 2.0}))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
        }
        (base, server)
    });
    // Bodies are serialised up front: the clients measure the server, not serde.
    let bodies: Vec<String> = (0..64).map(|s| batch(s).to_string()).collect();
    let mut g = c.benchmark_group("ingest_http");
    g.throughput(Throughput::Elements(BATCH as u64));
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    g.bench_function(name, |b| {
        b.iter_custom(|iters| {
            rt.block_on(async {
                let client = reqwest::Client::new();
                let start = Instant::now();
                let mut tasks = Vec::new();
                for c in 0..CLIENTS {
                    let (client, base) = (client.clone(), base.clone());
                    let mine: Vec<String> = (0..iters as usize)
                        .filter(|i| i % CLIENTS == c)
                        .map(|i| bodies[i % bodies.len()].clone())
                        .collect();
                    tasks.push(tokio::spawn(async move {
                        for body in mine {
                            let r = client
                                .post(format!("{base}/api/v1/reports"))
                                .header("content-type", "application/json")
                                .body(body)
                                .send()
                                .await
                                .unwrap();
                            assert_eq!(r.status(), 200);
                        }
                    }));
                }
                for t in tasks {
                    t.await.unwrap();
                }
                start.elapsed()
            })
        })
    });
    g.finish();
    let _ = stop.send(());
    rt.block_on(server).unwrap().unwrap();
}

fn benches(c: &mut Criterion) {
    bench_variant(c, "sync_full_baseline", SyncMode::Full, MethodKind::Baseline);
    bench_variant(c, "sync_normal_baseline", SyncMode::Normal, MethodKind::Baseline);
    bench_variant(c, "sync_full_tight", SyncMode::Full, MethodKind::Tight);
}

criterion_group!(server, benches);
criterion_main!(server);
