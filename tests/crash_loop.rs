//! Crash loop (issue 9, verification suite): the real binary (`swarmloc serve`) takes reports
//! from four concurrent clients — two over HTTP with `batch_id`, two over the ingest WebSocket
//! with `client_id` and `seq` — that send each batch again under its id until it is
//! acknowledged; it is killed with SIGKILL at random moments (during ingestion, during start-up
//! and its replay) and restarted on the same database, `SWARMLOC_CRASH_KILLS` times (3 by
//! default: CI). After every kill, with the server dead, no batch is partly stored and every
//! acknowledged batch is stored whole; at the end every batch has been acknowledged and every
//! report is stored exactly once.
//!
//! `SWARMLOC_CRASH_KILLS=20 cargo test --release --test crash_loop -- --nocapture` prints the
//! figures the README's durability section gives; `SWARMLOC_CRASH_SEED` repeats a run's kill
//! times.

mod server_support;

use std::collections::HashMap;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};
use server_support::*;
use tokio_tungstenite::tungstenite::Message;

const NODES: [&str; 4] = ["gs-a", "gs-b", "gs-c", "gs-d"];
/// Reports per batch.
const BATCH: usize = 40;

fn spawn(db: &std::path::Path, port: u16) -> Child {
    Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["serve", "--bind", &format!("127.0.0.1:{port}"), "--db"])
        .arg(db)
        .args(["--shards", "2", "--rate-limit-per-s", "inf"])
        .env_remove("SWARMLOC_CONFIG")
        .env("RUST_LOG", "error")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

/// One batch: its id and its reports as (t, uav, node) keys (the RSSI is a function of them).
#[derive(Clone)]
struct Batch {
    id: String,
    reports: Vec<(f64, String, &'static str)>,
}

impl Batch {
    fn new(client: usize, n: u64) -> Self {
        let t0 = now() - 1.0;
        let reports = (0..BATCH)
            .map(|k| (t0 + 1e-4 * k as f64, format!("c{client}-u{}", k % 3), NODES[k % NODES.len()]))
            .collect();
        Batch { id: format!("c{client}-b{n}"), reports }
    }

    fn json(&self) -> Vec<Value> {
        self.reports.iter().map(|(t, u, n)| json!({"t": t, "uav": u, "node": n, "rssi_dbm": rssi(*t)})).collect()
    }
}

fn rssi(t: f64) -> f64 {
    -50.0 - (t * 1e4).rem_euclid(40.0).floor()
}

/// What the clients did, shared with the test.
#[derive(Default)]
struct Ledger {
    /// Every batch made, and whether it was acknowledged.
    batches: Mutex<Vec<(Batch, bool)>>,
    /// Sends of a batch after its first attempt went unanswered or was refused.
    retries: AtomicU64,
    stop: AtomicBool,
    failure: Mutex<Option<String>>,
}

impl Ledger {
    /// Before every attempt but the first: count a retry and wait 30 ms.
    async fn pause_before_retry(&self, first: &mut bool) {
        if !std::mem::take(first) {
            self.retries.fetch_add(1, Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
    }

    fn fail(&self, why: String) {
        self.failure.lock().unwrap().get_or_insert(why);
        self.stop.store(true, Ordering::SeqCst);
    }

    fn made(&self, b: &Batch) -> usize {
        let mut v = self.batches.lock().unwrap();
        v.push((b.clone(), false));
        v.len() - 1
    }

    fn acked(&self, i: usize) {
        self.batches.lock().unwrap()[i].1 = true;
    }
}

/// An HTTP client: each batch under its `batch_id`, sent again until a 200.
async fn http_client(k: usize, base: String, ledger: Arc<Ledger>) {
    let client = reqwest::Client::builder().timeout(Duration::from_secs(10)).build().unwrap();
    let mut n = 0u64;
    while !ledger.stop.load(Ordering::SeqCst) {
        let b = Batch::new(k, n);
        n += 1;
        let i = ledger.made(&b);
        let body = json!({"batch_id": b.id, "reports": b.json()});
        let mut first = true;
        loop {
            ledger.pause_before_retry(&mut first).await;
            let r = match client.post(format!("{base}/api/v1/reports")).json(&body).send().await {
                Ok(r) => r,
                Err(_) => continue, // killed, or not up yet
            };
            let status = r.status().as_u16();
            let v: Value = r.json().await.unwrap_or(Value::Null);
            match status {
                200 if v["accepted"] == BATCH => {
                    ledger.acked(i);
                    break;
                }
                // Shutting down, request timeout, connections full: send it again.
                503 | 408 => continue,
                _ if v.is_null() => continue, // the answer was cut by the kill
                _ => return ledger.fail(format!("HTTP batch {}: {status} {v}", b.id)),
            }
        }
    }
}

/// A WebSocket client: `?client_id=`, each frame's `seq` its batch id, sent again on a new
/// connection until acknowledged.
async fn ws_client(k: usize, port: u16, ledger: Arc<Ledger>) {
    let url = format!("ws://127.0.0.1:{port}/api/v1/ingest?client_id=c{k}");
    let mut n = 0u64;
    let mut ws = None;
    while !ledger.stop.load(Ordering::SeqCst) {
        let b = Batch::new(k, n);
        let seq = n;
        n += 1;
        let i = ledger.made(&b);
        let frame = json!({"seq": seq, "reports": b.json()}).to_string();
        let mut first = true;
        loop {
            ledger.pause_before_retry(&mut first).await;
            if ws.is_none() {
                match tokio_tungstenite::connect_async(url.as_str()).await {
                    Ok((s, _)) => ws = Some(s),
                    Err(_) => continue,
                }
            }
            let s = ws.as_mut().unwrap();
            if s.send(Message::Text(frame.clone().into())).await.is_err() {
                ws = None;
                continue;
            }
            let ack = loop {
                match tokio::time::timeout(Duration::from_secs(10), s.next()).await {
                    Ok(Some(Ok(Message::Text(t)))) => break serde_json::from_str::<Value>(&t).ok(),
                    Ok(Some(Ok(_))) => continue,
                    _ => break None,
                }
            };
            let Some(ack) = ack else {
                ws = None;
                continue;
            };
            if ack["ack"] != seq {
                return ledger.fail(format!("WebSocket batch {}: ack out of order {ack}", b.id));
            }
            if ack["accepted"] == BATCH {
                ledger.acked(i);
                break;
            }
            if ack["error"]["status"] == 503 {
                ws = None;
                continue;
            }
            return ledger.fail(format!("WebSocket batch {}: {ack}", b.id));
        }
    }
}

type Key = (u64, String, String);

/// Every stored report, by key, with its RSSI (read-only, the server being dead or alive).
async fn stored(db: &std::path::Path) -> HashMap<Key, (f64, i64)> {
    use sqlx::ConnectOptions;
    let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(db).read_only(true).connect().await.unwrap();
    let rows: Vec<(f64, String, String, f64, i64)> = sqlx::query_as(
        "SELECT r.t, u.name, n.name, r.rssi_dbm, COUNT(*) OVER (PARTITION BY r.t, r.uav_id, r.node_id) \
         FROM rssi r JOIN uavs u ON u.id = r.uav_id JOIN nodes n ON n.id = r.node_id",
    )
    .fetch_all(&mut c)
    .await
    .unwrap();
    rows.into_iter().map(|(t, u, n, r, k)| ((t.to_bits(), u, n), (r, k))).collect()
}

/// Each batch is stored whole or not at all, exactly once, with its values; an acknowledged one
/// is stored. Returns (batches stored, acknowledged batches, reports stored).
async fn check(db: &std::path::Path, ledger: &Ledger, when: &str) -> (usize, usize, usize) {
    let rows = stored(db).await;
    let batches = ledger.batches.lock().unwrap().clone();
    let mut whole = 0;
    let mut acked = 0;
    for (b, ack) in &batches {
        let present: Vec<bool> = b
            .reports
            .iter()
            .map(|(t, u, n)| {
                rows.get(&(t.to_bits(), u.clone(), (*n).to_string())).is_some_and(|(r, k)| {
                    assert_eq!(*k, 1, "{when}: report ({t}, {u}, {n}) of batch {} stored {k} times", b.id);
                    assert_eq!(*r, rssi(*t), "{when}: report ({t}, {u}, {n}) of batch {} changed", b.id);
                    true
                })
            })
            .collect();
        let n = present.iter().filter(|p| **p).count();
        assert!(n == 0 || n == b.reports.len(), "{when}: batch {} partly stored: {n} of {}", b.id, b.reports.len());
        assert!(!ack || n > 0, "{when}: acknowledged batch {} is not stored", b.id);
        whole += usize::from(n > 0);
        acked += usize::from(*ack);
    }
    assert_eq!(rows.len(), whole * BATCH, "{when}: rows that belong to no batch");
    (whole, acked, rows.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_sigkills_lose_no_acknowledged_report_and_leave_no_partial_batch() {
    let kills: usize = std::env::var("SWARMLOC_CRASH_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let seed: u64 = std::env::var("SWARMLOC_CRASH_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
    });
    eprintln!("crash loop: {kills} kills, SWARMLOC_CRASH_SEED={seed}");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("crash.db");
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let client = reqwest::Client::new();
    let mut child = spawn(&db, port);
    let healthy = || {
        let (c, url) = (client.clone(), format!("{base}/healthz"));
        async move { c.get(&url).send().await.ok().filter(|r| r.status() == 200).map(|_| ()) }
    };
    wait_for("server up", Duration::from_secs(30), healthy).await;
    for n in NODES {
        let r = client.put(format!("{base}/api/v1/nodes/{n}")).json(&json!({"x": 0, "y": 0, "z": 0})).send().await;
        assert_eq!(r.unwrap().status(), 200);
    }

    let ledger = Arc::new(Ledger::default());
    let clients = vec![
        tokio::spawn(http_client(0, base.clone(), ledger.clone())),
        tokio::spawn(http_client(1, base.clone(), ledger.clone())),
        tokio::spawn(ws_client(2, port, ledger.clone())),
        tokio::spawn(ws_client(3, port, ledger.clone())),
    ];
    let started = Instant::now();
    let mut in_startup = 0;
    for k in 0..kills {
        // Mostly in the middle of ingestion; every third kill right after the (re)start, when
        // the server may still be opening the database and replaying the last --resume-s.
        let early = k % 3 == 2;
        let ms = if early { rng.random_range(0..30) } else { rng.random_range(300..1500) };
        tokio::time::sleep(Duration::from_millis(ms)).await;
        let up = healthy().await.is_some();
        in_startup += usize::from(!up);
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        assert!(ledger.failure.lock().unwrap().is_none(), "{:?}", ledger.failure.lock().unwrap());
        let (whole, acked, rows) = check(&db, &ledger, &format!("after kill {}", k + 1)).await;
        eprintln!(
            "kill {:>2} ({}): {acked} batches acknowledged, {whole} stored, {rows} reports",
            k + 1,
            if up { "serving" } else { "starting" }
        );
        child = spawn(&db, port);
        // Before an early kill, do not wait: it comes 0-30 ms after this start.
        if (k + 1) % 3 != 2 {
            wait_for("server up again", Duration::from_secs(60), healthy).await;
        }
    }
    wait_for("server up at the end", Duration::from_secs(60), healthy).await;
    // Let every client finish its current batch, then stop them.
    tokio::time::sleep(Duration::from_millis(500)).await;
    ledger.stop.store(true, Ordering::SeqCst);
    for c in clients {
        tokio::time::timeout(Duration::from_secs(60), c).await.expect("clients finish").unwrap();
    }
    assert!(ledger.failure.lock().unwrap().is_none(), "{:?}", ledger.failure.lock().unwrap());
    let st = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(st.success());
    let code = tokio::task::spawn_blocking(move || child.wait().unwrap()).await.unwrap();
    assert!(code.success(), "graceful exit: {code:?}");

    let (whole, acked, rows) = check(&db, &ledger, "at the end").await;
    let made = ledger.batches.lock().unwrap().len();
    assert_eq!((acked, whole), (made, made), "every batch acknowledged and stored");
    eprintln!(
        "crash loop: {kills} SIGKILLs ({in_startup} before the server was healthy) in {:.0} s; {made} batches from 4 clients, \
         all acknowledged, {} retries; {rows} reports stored = {} acknowledged, each once, no partial batch",
        started.elapsed().as_secs_f64(),
        ledger.retries.load(Ordering::Relaxed),
        acked * BATCH
    );
}
