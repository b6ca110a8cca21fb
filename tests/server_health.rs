//! `/healthz` tells the truth about writes (issue 9 item 13): `503` with a reason when the last
//! commit failed, when a commit is overdue (the disk is stalled), when the database file was
//! deleted; a full database answers `503` with `Retry-After` and stores nothing of the batch.

mod server_support;

use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;
use sqlx::{ConnectOptions, Executor};

async fn health(s: &TestServer) -> (u16, Value, Option<String>) {
    let r = s.client.get(s.url("/healthz")).send().await.unwrap();
    let status = r.status().as_u16();
    let retry = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_owned());
    (status, r.json().await.unwrap(), retry)
}

fn reports(n: usize, k: usize) -> Value {
    let t = now() - 1.0;
    let items: Vec<Value> = (0..n)
        .map(|i| json!({"t": t + (k * n + i) as f64 * 1e-6, "uav": format!("u{}", i % 7), "node": "gs-a", "rssi_dbm": -60}))
        .collect();
    json!({"reports": items})
}

async fn rw_connection(s: &TestServer) -> sqlx::SqliteConnection {
    sqlx::sqlite::SqliteConnectOptions::new().filename(&s.db).connect().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_commit_makes_healthz_503_until_a_commit_succeeds() {
    let s = TestServer::start(|_| {}).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    assert_eq!(s.post("/api/v1/reports", &reports(10, 0)).await.0, 200);
    assert_eq!(health(&s).await.0, 200);
    // Every insert into rssi now fails inside SQLite, as a failing disk would make it.
    let mut c = rw_connection(&s).await;
    c.execute("CREATE TRIGGER fail_rssi BEFORE INSERT ON rssi BEGIN SELECT RAISE(ABORT, 'injected failure'); END")
        .await
        .unwrap();
    let (st, b) = s.post("/api/v1/reports", &reports(10, 1)).await;
    assert_eq!(st, 500, "{b}");
    let (st, b, _) = health(&s).await;
    assert_eq!(st, 503, "{b}");
    assert_eq!(b["status"], "unavailable");
    assert_eq!(b["writer"], false);
    assert!(b["reason"].as_str().unwrap().contains("the last commit failed"), "{b}");
    c.execute("DROP TRIGGER fail_rssi").await.unwrap();
    assert_eq!(s.post("/api/v1/reports", &reports(10, 2)).await.0, 200);
    let (st, b, _) = health(&s).await;
    assert_eq!(st, 200, "a successful commit clears it: {b}");
    assert!(b.get("reason").is_none(), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 20, "nothing of the failed batch is stored");
    drop(c);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deleted_database_file_makes_healthz_503() {
    let s = TestServer::start(|_| {}).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    assert_eq!(s.post("/api/v1/reports", &reports(10, 0)).await.0, 200);
    assert_eq!(health(&s).await.0, 200);
    std::fs::remove_file(&s.db).unwrap();
    let (st, b, _) = health(&s).await;
    assert_eq!(st, 503, "{b}");
    assert_eq!(b["database"], false);
    assert!(b["reason"].as_str().unwrap().contains("was deleted"), "{b}");
    // Nothing is acknowledged into the deleted file (SQLite would happily commit there).
    let (st, b) = s.post("/api/v1/reports", &reports(10, 1)).await;
    assert_eq!(st, 503, "{b}");
    assert!(b["error"].as_str().unwrap().contains("was deleted"), "{b}");
    assert!(b["error"].as_str().unwrap().contains("nothing of this batch was stored"), "{b}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_commit_makes_healthz_503_while_it_lasts() {
    let s = TestServer::start(|c| c.commit_overdue_s = 1.0).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    // Another connection holds the write lock: the writer's commit waits (its busy timeout is 10 s).
    let mut c = rw_connection(&s).await;
    c.execute("BEGIN IMMEDIATE").await.unwrap();
    let client = s.client.clone();
    let url = s.url("/api/v1/reports");
    let body = reports(10, 0);
    let post = tokio::spawn(async move { client.post(url).json(&body).send().await.unwrap().status().as_u16() });
    let s2 = &s;
    let b = wait_for("healthz to report the overdue commit", Duration::from_secs(8), || async move {
        let (st, b, _) = health(s2).await;
        (st == 503).then_some(b)
    })
    .await;
    assert!(b["reason"].as_str().unwrap().contains("in progress"), "{b}");
    c.execute("COMMIT").await.unwrap();
    assert_eq!(post.await.unwrap(), 200, "the stalled batch commits once the disk answers");
    // The writer answers before it forwards the batch to the engine and counts itself idle.
    wait_for("healthz 200 once the commit is through", Duration::from_secs(8), || async {
        (health(&s).await.0 == 200).then_some(())
    })
    .await;
    drop(c);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_database_is_503_with_retry_after_and_stores_nothing_of_the_batch() {
    let s = TestServer::start(|c| c.max_db_bytes = 400 * 1024).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    let mut accepted = 0;
    let mut refused = None;
    for k in 0..200 {
        let r = s.client.post(s.url("/api/v1/reports")).json(&reports(1000, k)).send().await.unwrap();
        let st = r.status().as_u16();
        let retry = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_owned());
        let b: Value = r.json().await.unwrap();
        match st {
            200 => accepted += b["accepted"].as_i64().unwrap(),
            _ => {
                refused = Some((st, retry, b));
                break;
            }
        }
    }
    let (st, retry, b) = refused.expect("the capped database fills up");
    assert_eq!(st, 503, "{b}");
    assert_eq!(retry.as_deref(), Some("30"));
    assert!(b["error"].as_str().unwrap().contains("full"), "{b}");
    assert!(accepted > 0);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, accepted, "exactly the acknowledged reports are stored");
    let (st, b, retry) = health(&s).await;
    assert_eq!(st, 503, "{b}");
    assert!(b["reason"].as_str().unwrap().contains("full"), "{b}");
    assert_eq!(retry.as_deref(), Some("30"));
    s.stop().await;
}

/// A restart listens at once (before: not until the last `--resume-s` of stored inputs had been
/// replayed, 4.8–12 s with 0.3–0.6 M rows): while the engine resumes, `/healthz` is 503
/// "starting" with `Retry-After: 1`, reads are served, and ingestion is refused with 503 over
/// HTTP and WebSocket, storing nothing; once resumed, the same batch is taken.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_listens_at_once_says_starting_and_takes_no_batch_until_resumed() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let s = TestServer::start(|_| {}).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    assert_eq!(s.post("/api/v1/reports", &reports(10, 0)).await.0, 200);
    let db = s.db.clone();
    let dir = s.stop().await;

    let gate = std::sync::Arc::new(tokio::sync::Notify::new());
    let g = gate.clone();
    let s = TestServer::spawn_in(dir, db, move |c| c.resume_gate = Some(g)).await;
    let s2 = &s;
    let (st, b, retry) = wait_for("the restarted server to answer", Duration::from_secs(10), || async move {
        let r = s2.client.get(s2.url("/healthz")).send().await.ok()?;
        let st = r.status().as_u16();
        let retry = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_owned());
        Some((st, r.json::<Value>().await.ok()?, retry))
    })
    .await;
    assert_eq!((st, b["status"].as_str(), retry.as_deref()), (503, Some("starting"), Some("1")), "{b}");
    assert!(b["reason"].as_str().unwrap().contains("resuming"), "{b}");
    // Reads are served while it starts.
    let nodes = s.get("/api/v1/nodes").await;
    assert_eq!(nodes[0]["node"], "gs-a", "{nodes}");
    // Ingestion is refused, and nothing of it stored.
    let body = reports(5, 1);
    let r = s.client.post(s.url("/api/v1/reports")).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let e: Value = r.json().await.unwrap();
    assert!(e["error"].as_str().unwrap().contains("starting"), "{e}");
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    let mut frame = body.clone();
    frame["seq"] = json!(1);
    ws.send(Message::Text(frame.to_string().into())).await.unwrap();
    let Message::Text(a) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
    let a: Value = serde_json::from_str(&a).unwrap();
    assert_eq!((a["error"]["status"].as_u64(), a["error"]["retry_after_s"].as_u64()), (Some(503), Some(1)), "{a}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 10);
    // Resumed: healthy, and the same batch is taken.
    gate.notify_one();
    s.wait_healthy().await;
    let (st, b) = s.post("/api/v1/reports", &body).await;
    assert_eq!((st, b["accepted"].as_u64()), (200, Some(5)), "{b}");
    ws.send(Message::Text(json!({"seq": 2, "reports": reports(3, 2)["reports"]}).to_string().into())).await.unwrap();
    let Message::Text(a) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
    let a: Value = serde_json::from_str(&a).unwrap();
    assert_eq!(a["accepted"], 3, "{a}");
    ws.close(None).await.unwrap();
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 18);
    s.stop().await;
}
