//! The server on PostgreSQL (`serve --db postgres://…`), against a real PostgreSQL server that
//! each test starts itself (`server_support::postgres`: Debian's `postgresql`, a fresh cluster in
//! a temporary folder on an ephemeral port). Without PostgreSQL's binaries the tests say they
//! are skipped — unless `SWARMLOC_REQUIRE_POSTGRES` is set (CI), then they fail. The export →
//! evaluate reproduction runs on PostgreSQL in `server_export.rs`.

mod server_support;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::{Value, json};
use server_support::postgres::Postgres;
use server_support::*;

/// Ingestion, duplicates, batch ids, tracks, then a restart of swarmloc on the same database:
/// the nodes, the UAVs' latest fixes and the tracks are there, and ingestion goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ingests_deduplicates_and_resumes_on_postgres() {
    let Some(pg) = Postgres::start("ingests_deduplicates_and_resumes_on_postgres") else { return };
    let url = pg.create_db("ingest").await;
    let s = TestServer::start_on(Some(&url), |_| {}).await;
    let tr = flight(2, 20.0, 3);
    declare_nodes(&s, &tr).await;
    let bodies = bodies(&tr, 0.5);
    for (path, body) in &bodies {
        let (st, b) = s.post(path, body).await;
        assert_eq!(st, 200, "{path}: {b}");
    }
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM imu").await, tr.imu.len() as i64);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes").await, tr.nodes.len() as i64);
    // The same reports again: every one a duplicate, nothing stored twice.
    let (path, body) = bodies.iter().find(|(p, _)| p == "/api/v1/reports").unwrap();
    let n = body["reports"].as_array().unwrap().len() as u64;
    let (st, b) = s.post(path, body).await;
    assert_eq!((st, b["accepted"].as_u64(), b["duplicates"].as_u64()), (200, Some(n), Some(n)), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64);
    // A batch id: the retry gets the first answer and stores nothing.
    let node = &tr.nodes[0].node;
    let one =
        json!({"batch_id": "pg-1", "reports": [{"t": now() - 0.5, "uav": "late-uav", "node": node, "rssi_dbm": -70}]});
    let first = s.post("/api/v1/reports", &one).await;
    assert_eq!(first.0, 200, "{}", first.1);
    assert_eq!(s.post("/api/v1/reports", &one).await, first, "a retry is answered as the first time");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64 + 1);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM batch_ids").await, 1);
    // A graceful stop applies what is buffered and stores the last fixes.
    s.stop().await;
    let fixes = server_support::postgres::pg_scalar(&url, "SELECT COUNT(*) FROM fixes").await;
    assert!(fixes > 2 * 10 * 10, "fixes stored: {fixes}");

    // swarmloc restarts on the same database.
    let s = TestServer::start_on(Some(&url), |_| {}).await;
    let uav = &tr.uavs[0];
    let track = s.get(&format!("/api/v1/uavs/{uav}/track")).await;
    let points = track.as_array().map_or(0, Vec::len);
    assert!(points > 50, "track of {uav}: {points} fixes");
    let nodes = s.get("/api/v1/nodes").await;
    assert_eq!(nodes.as_array().map(Vec::len), Some(tr.nodes.len()), "{nodes}");
    let uavs = s.get("/api/v1/uavs").await;
    for u in &tr.uavs {
        let e = uavs.as_array().unwrap().iter().find(|e| e["uav"] == u.as_str());
        assert!(e.is_some_and(|e| e["x"].is_number()), "{u}'s latest fix after the restart: {uavs}");
    }
    let more = json!({"reports": [{"t": now() - 0.2, "uav": uav, "node": node, "rssi_dbm": -66}]});
    assert_eq!(s.post("/api/v1/reports", &more).await.0, 200);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64 + 2);
    s.stop().await;
}

/// PostgreSQL stops (as in a crash) for longer than the writer waits for it, during sustained
/// ingestion, and comes back: meanwhile the server answers 503 with `Retry-After`, `/healthz`
/// says the database is down, and afterwards every acknowledged report is stored, exactly once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_postgres_outage_loses_nothing_acknowledged() {
    let Some(pg) = Postgres::start("a_postgres_outage_loses_nothing_acknowledged") else { return };
    let url = pg.create_db("outage").await;
    let s = Arc::new(TestServer::start_on(Some(&url), |_| {}).await);
    let (st, b) = s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await;
    assert_eq!(st, 200, "{b}");
    // One sender, one report per request, each at its own time.
    let acked: Arc<Mutex<Vec<f64>>> = Arc::default();
    // (status, Retry-After) of every answer.
    type Answers = Vec<(u16, Option<String>)>;
    let answers: Arc<Mutex<Answers>> = Arc::default();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let (s, acked, answers, stop) = (s.clone(), acked.clone(), answers.clone(), stop.clone());
        tokio::spawn(async move {
            let mut k = 0u64;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let t = now() - 0.5 + 1e-6 * (k % 1000) as f64;
                k += 1;
                let body = json!({"reports": [{"t": t, "uav": "u1", "node": "gs-a", "rssi_dbm": -60}]});
                let r = s.client.post(s.url("/api/v1/reports")).json(&body).send().await.unwrap();
                let status = r.status().as_u16();
                let retry = r.headers().get("retry-after").and_then(|v| v.to_str().ok()).map(str::to_owned);
                if status == 200 {
                    acked.lock().unwrap().push(t);
                }
                answers.lock().unwrap().push((status, retry));
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };
    tokio::time::sleep(Duration::from_secs(1)).await;
    pg.stop("immediate");
    tokio::time::sleep(Duration::from_secs(3)).await;
    let health = s.client.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(health.status(), 503, "healthz while PostgreSQL is down");
    pg.start_again();
    // Until the first request after the outage is acknowledged, and a second more.
    let n0 = acked.lock().unwrap().len();
    wait_for("a report acknowledged after the outage", Duration::from_secs(30), || async {
        (acked.lock().unwrap().len() > n0).then_some(())
    })
    .await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    sender.await.unwrap();
    let answers = answers.lock().unwrap().clone();
    let refused: Vec<&(u16, Option<String>)> = answers.iter().filter(|(st, _)| *st != 200).collect();
    assert!(!refused.is_empty(), "no request was refused during the outage: {} answers", answers.len());
    assert!(
        refused.iter().all(|(st, retry)| *st == 503 && retry.as_deref() == Some("1")),
        "refused with 503 and Retry-After: 1: {refused:?}"
    );
    let acked = acked.lock().unwrap().clone();
    assert!(acked.len() > 50, "acknowledged: {}", acked.len());
    // Every acknowledged report is stored once (the unique index makes it at most once).
    let stored: Vec<f64> = {
        use sqlx::ConnectOptions;
        let opts: sqlx::postgres::PgConnectOptions = url.parse().unwrap();
        let mut c = opts.connect().await.unwrap();
        sqlx::query_scalar("SELECT t FROM rssi").fetch_all(&mut c).await.unwrap()
    };
    let stored: std::collections::HashSet<u64> = stored.iter().map(|t| t.to_bits()).collect();
    let missing = acked.iter().filter(|t| !stored.contains(&t.to_bits())).count();
    assert_eq!(missing, 0, "{missing} of {} acknowledged reports are not stored", acked.len());
    let h: Value = s.get("/healthz").await;
    assert_eq!(h["status"], "ok", "{h}");
    Arc::into_inner(s).expect("the sender is done").stop().await;
}
