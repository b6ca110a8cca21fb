//! Retries and duplicates on a real server (issue 9 item 12): a batch sent again under its batch
//! id (`batch_id`, `Idempotency-Key`, or a WebSocket frame's `seq` with the connection's
//! `client_id`) is answered as the first time and stored once, also after a restart; the same id
//! with another content is refused; an exact duplicate report (same UAV, node, t) is stored once
//! and counted in the answer; a batch without an id is answered as in version 1.

mod server_support;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use tokio_tungstenite::tungstenite::Message;

async fn nodes(s: &TestServer) {
    for (n, x) in [("gs-a", 0.0), ("gs-b", 100.0), ("gs-c", -100.0)] {
        assert_eq!(s.put_node(n, &json!({"x": x, "y": 50.0, "z": 1.0})).await.0, 200);
    }
}

fn reports(t0: f64, n: usize) -> Vec<Value> {
    (0..n)
        .map(|i| {
            let node = ["gs-a", "gs-b", "gs-c"][i % 3];
            json!({"t": t0 + i as f64 * 0.1, "uav": "u1", "node": node, "rssi_dbm": -60.0 - i as f64 * 0.01})
        })
        .collect()
}

async fn rows(s: &TestServer) -> i64 {
    s.db_scalar("SELECT COUNT(*) FROM rssi").await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_id_makes_a_retry_answer_as_the_first_time_also_after_a_restart() {
    let s = TestServer::start(|_| {}).await;
    nodes(&s).await;
    let t0 = now() - 5.0;
    let body = json!({"batch_id": "flight-7/batch-1", "reports": reports(t0, 9)});
    let first = s.post("/api/v1/reports", &body).await;
    assert_eq!(first, (200, json!({"accepted": 9})), "first answer");
    let again = s.post("/api/v1/reports", &body).await;
    assert_eq!(again, first, "a retry is answered as the first time");
    assert_eq!(rows(&s).await, 9, "the retry stored nothing");

    // The same id in the Idempotency-Key header is the same batch id.
    let plain = json!({"reports": reports(t0, 9)});
    let r = s
        .client
        .post(s.url("/api/v1/reports"))
        .header("idempotency-key", "flight-7/batch-1")
        .json(&plain)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await.unwrap(), json!({"accepted": 9}));
    assert_eq!(rows(&s).await, 9, "header retry stored nothing");

    // A header batch id, then its retry in the body.
    let r = s
        .client
        .post(s.url("/api/v1/reports"))
        .header("idempotency-key", "k2")
        .json(&json!({"reports": reports(t0 + 1.0, 3)}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(rows(&s).await, 12);

    // The same id with another content is refused, naming the field.
    let (st, b) =
        s.post("/api/v1/reports", &json!({"batch_id": "flight-7/batch-1", "reports": reports(t0 + 3.0, 2)})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(b["details"][0]["field"], "batch_id", "{b}");
    assert!(b["error"].as_str().unwrap().contains("already used for a different batch"), "{b}");
    assert_eq!(rows(&s).await, 12);

    // Body and header that disagree.
    let r = s
        .client
        .post(s.url("/api/v1/reports"))
        .header("idempotency-key", "other")
        .json(&json!({"batch_id": "k3", "reports": reports(t0, 1)}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert!(r.text().await.unwrap().contains("Idempotency-Key"));

    // After a restart the id→answer map is still there.
    let db = s.db.clone();
    let dir = s.stop().await;
    let s = TestServer::start_in(dir, db, |_| {}).await;
    assert_eq!(rows(&s).await, 12);
    let again = s.post("/api/v1/reports", &body).await;
    assert_eq!(again, first, "a retry after a restart is answered as the first time");
    assert_eq!(rows(&s).await, 12, "the retry after a restart stored nothing");
    let m = s.client.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(m.contains("swarmloc_batch_replays_total 1"), "{m}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_exact_duplicate_report_is_stored_once_and_counted() {
    let s = TestServer::start(|_| {}).await;
    nodes(&s).await;
    let t0 = now() - 20.0;
    let first = reports(t0, 6);
    assert_eq!(s.post("/api/v1/reports", &json!({"reports": first})).await, (200, json!({"accepted": 6})));
    // Three of the first six again (no batch id), two new ones, and one new one twice.
    let mut second: Vec<Value> = first[..3].to_vec();
    second.extend(reports(t0 + 10.0, 2));
    second.push(second[4].clone());
    let (st, b) = s.post("/api/v1/reports", &json!({"reports": second})).await;
    assert_eq!(st, 200, "{b}");
    assert_eq!(
        b,
        json!({"accepted": 6, "duplicates": 4}),
        "accepted counts all items, duplicates those not stored again"
    );
    assert_eq!(rows(&s).await, 8, "6 + 2 new reports");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM (SELECT DISTINCT uav_id, node_id, t FROM rssi)").await, 8);
    let m = s.client.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(m.contains("swarmloc_reports_duplicate_total 4"), "{m}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_seq_with_client_id_is_the_batch_id() {
    let s = TestServer::start(|_| {}).await;
    nodes(&s).await;
    let t0 = now() - 20.0;
    let frame = |seq: u64, t: f64| json!({"seq": seq, "reports": reports(t, 4)}).to_string();
    let send = async |url: String, frames: Vec<String>| -> Vec<Value> {
        let (mut ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
        let mut acks = Vec::new();
        for f in frames {
            ws.send(Message::Text(f.into())).await.unwrap();
            let m = ws.next().await.unwrap().unwrap();
            acks.push(serde_json::from_str(m.to_text().unwrap()).unwrap());
        }
        ws.close(None).await.ok();
        acks
    };
    let url = s.ws_url("/api/v1/ingest?client_id=relay-1");
    let first = send(url.clone(), vec![frame(1, t0), frame(2, t0 + 1.0)]).await;
    assert_eq!(first, vec![json!({"ack": 1, "accepted": 4}), json!({"ack": 2, "accepted": 4})]);
    assert_eq!(rows(&s).await, 8);
    // Reconnected (the acks were lost): frames 1 and 2 again, then a new one.
    let again = send(url, vec![frame(1, t0), frame(2, t0 + 1.0), frame(3, t0 + 2.0)]).await;
    assert_eq!(&again[..2], &first[..], "retried frames are acked as the first time");
    assert_eq!(again[2], json!({"ack": 3, "accepted": 4}));
    assert_eq!(rows(&s).await, 12, "only frame 3 stored");
    // Another client's seq 1 is another batch; a frame's own batch_id is shared with REST.
    let other = send(s.ws_url("/api/v1/ingest?client_id=relay-2"), vec![frame(1, t0 + 3.0)]).await;
    assert_eq!(other, vec![json!({"ack": 1, "accepted": 4})]);
    assert_eq!(rows(&s).await, 16);
    let f = json!({"seq": 5, "batch_id": "b-ws", "reports": reports(t0 + 4.0, 2)}).to_string();
    let acks = send(s.ws_url("/api/v1/ingest"), vec![f]).await;
    assert_eq!(acks, vec![json!({"ack": 5, "accepted": 2})]);
    let (st, b) = s.post("/api/v1/reports", &json!({"batch_id": "b-ws", "reports": reports(t0 + 4.0, 2)})).await;
    assert_eq!((st, b), (200, json!({"accepted": 2})));
    assert_eq!(rows(&s).await, 18);
    // Without client_id, seq is only an ack number (version 1): a frame sent twice with the same
    // seq is two batches, its exact duplicate reports are stored once.
    let acks = send(s.ws_url("/api/v1/ingest"), vec![frame(9, t0 + 5.0), frame(9, t0 + 5.0)]).await;
    assert_eq!(acks, vec![json!({"ack": 9, "accepted": 4}), json!({"ack": 9, "accepted": 4, "duplicates": 4})]);
    assert_eq!(rows(&s).await, 22);
    // A bad client id is refused at the upgrade.
    assert!(tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest?client_id=")).await.is_err());
    s.stop().await;
}

/// A 408 does not say "not stored": the batch may already be with the writer. The answer says so
/// and names the way out, and a retry under the same batch id stores the batch exactly once
/// whether or not the timed-out attempt was committed (issue 9 item 3).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_timed_out_batch_says_it_may_be_stored_and_its_retry_stores_it_once() {
    let s = TestServer::start(|_| {}).await;
    nodes(&s).await;
    let dir = s.db.clone();
    let tmp = s.stop().await;
    // 1 ms: parsing and committing 5 000 reports takes longer.
    let s = TestServer::start_in(tmp, dir.clone(), |c| c.request_timeout_s = 0.001).await;
    let t0 = now() - 60.0;
    let batch: Vec<Value> = (0..5000)
        .map(|i| {
            let node = ["gs-a", "gs-b", "gs-c"][i % 3];
            json!({"t": t0 + i as f64 * 0.01, "uav": "u9", "node": node, "rssi_dbm": -70.0})
        })
        .collect();
    let body = json!({"batch_id": "slow-1", "reports": batch});
    let (status, answer) = s.post("/api/v1/reports", &body).await;
    assert_eq!(status, 408, "{answer}");
    let problem = answer["details"][0]["problem"].as_str().unwrap_or_default();
    assert!(answer["error"].as_str().unwrap().contains("--request-timeout-s"), "{answer}");
    assert!(problem.contains("may have been stored") && problem.contains("same batch_id"), "{answer}");
    let tmp = s.stop().await;
    // Whatever the first attempt left behind, the retry under its id stores the batch once.
    let s = TestServer::start_in(tmp, dir, |_| {}).await;
    let (status, answer) = s.post("/api/v1/reports", &body).await;
    assert_eq!((status, answer), (200, json!({"accepted": 5000})));
    assert_eq!(rows(&s).await, 5000);
    s.stop().await;
}
