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
    assert_eq!(health(&s).await.0, 200);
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
