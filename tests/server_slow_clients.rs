//! Clients that do not read (issue 9 item 2): a live subscriber or an ingest client that never
//! drains its socket is dropped after the write timeout with close 1008 and counted; shutdown
//! completes whatever such clients do (also the real binary on SIGTERM), and everything
//! acknowledged to the others is stored.

mod server_support;

use std::time::{Duration, Instant};

use futures_util::SinkExt;
use serde_json::{Value, json};
use server_support::*;
use tokio_tungstenite::tungstenite::Message;

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

/// A WebSocket client whose socket has a tiny receive buffer, so that a server writing to it
/// while it does not read soon finds the connection full.
async fn small_buffer_ws(s: &TestServer, path: &str) -> Ws {
    small_buffer_ws_at(s.addr, path).await
}

async fn small_buffer_ws_at(addr: std::net::SocketAddr, path: &str) -> Ws {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let stream = sock.connect(addr).await.unwrap();
    let (ws, _) = tokio_tungstenite::client_async(format!("ws://{addr}{path}"), stream).await.unwrap();
    ws
}

/// Fill an ingest client's connection: frames whose acks echo a large seq, until the server
/// stops taking them (it cannot send the acks to a client that does not read).
async fn flood_ingest(ws: &mut Ws) -> usize {
    let big_seq = "s".repeat(60_000);
    let mut sent = 0;
    for i in 0..200 {
        let frame = json!({"seq": format!("{big_seq}{i}"), "reports": []}).to_string();
        match tokio::time::timeout(Duration::from_secs(2), ws.send(Message::Text(frame.into()))).await {
            Ok(Ok(())) => sent += 1,
            _ => break,
        }
    }
    sent
}

/// Many fixes, quickly: 100 fixes/s per UAV, so that a client that does not read soon fills its
/// connection (loopback socket buffers grow to megabytes).
fn many_fixes(c: &mut swarmloc::server::ServerConfig) {
    c.schedule.fix_rate_hz = 100.0;
}

/// Post every body of a flight, returning how many items were acknowledged.
async fn post_flight(s: &TestServer, bodies: &[(String, Value)]) -> i64 {
    let mut acked = 0;
    for (path, body) in bodies {
        let (st, b) = s.post(path, body).await;
        assert_eq!(st, 200, "{b}");
        acked += b["accepted"].as_i64().unwrap();
    }
    acked
}

/// Stop the server, which must complete well before the bound (it hung forever before).
async fn stop_within(s: TestServer, bound: Duration) -> tempfile::TempDir {
    let t0 = Instant::now();
    let dir = tokio::time::timeout(bound, s.stop()).await.expect("the server stops although clients do not read");
    eprintln!("server stopped in {:?}", t0.elapsed());
    dir
}

async fn stored_items(db: &std::path::Path) -> i64 {
    db_scalar(
        db,
        "SELECT (SELECT COUNT(*) FROM rssi) + (SELECT COUNT(*) FROM imu) + (SELECT COUNT(*) FROM node_positions)",
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_that_do_not_read_are_dropped_counted_and_never_block_shutdown() {
    let s = TestServer::start(|c| {
        many_fixes(c);
        c.ws_write_timeout_s = 0.5;
    })
    .await;
    let tr = flight(4, 40.0, 21);
    declare_nodes(&s, &tr).await;
    // A live subscriber that never reads.
    let _live = small_buffer_ws(&s, "/api/v1/live").await;
    // An ingest client that sends frames (whose acks echo a large seq) and never reads the acks.
    let mut ingest = small_buffer_ws(&s, "/api/v1/ingest").await;
    assert!(flood_ingest(&mut ingest).await > 0);
    // Fixes flow to the live subscriber while a legitimate client posts the flight.
    let bodies = bodies(&tr, 0.5);
    let acked = post_flight(&s, &bodies).await;
    eprintln!("fixes emitted: {}", s.metric("swarmloc_fixes_emitted_total").await);
    let s2 = &s;
    wait_for("the stalled live client to be dropped and counted", Duration::from_secs(90), || async move {
        (s2.metric("swarmloc_ws_clients_dropped_total{endpoint=\"live\"}").await >= 1.0).then_some(())
    })
    .await;
    assert!(s.metric("swarmloc_live_dropped_total").await >= 1.0, "the stalled client's fixes are counted as dropped");
    wait_for("the stalled ingest client to be dropped and counted", Duration::from_secs(30), || async move {
        (s2.metric("swarmloc_ws_clients_dropped_total{endpoint=\"ingest\"}").await >= 1.0).then_some(())
    })
    .await;
    // The server still serves, and stops promptly.
    assert_eq!(s.get("/healthz").await["status"], "ok");
    let db = s.db.clone();
    let dir = stop_within(s, Duration::from_secs(20)).await;
    assert_eq!(stored_items(&db).await, acked, "everything acknowledged is stored");
    drop(dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_completes_while_clients_are_blocked_on_a_long_write_timeout() {
    // The write timeout is far longer than the test: only the shutdown grace can free the sends.
    let s = TestServer::start(|c| {
        many_fixes(c);
        c.ws_write_timeout_s = 3600.0;
    })
    .await;
    let tr = flight(4, 40.0, 22);
    declare_nodes(&s, &tr).await;
    let _live = small_buffer_ws(&s, "/api/v1/live").await;
    let mut ingest = small_buffer_ws(&s, "/api/v1/ingest").await;
    assert!(flood_ingest(&mut ingest).await > 0);
    let bodies = bodies(&tr, 0.5);
    let acked = post_flight(&s, &bodies).await;
    // Let the live subscriber's connection fill up with the flight's fixes.
    let s2 = &s;
    wait_for("fixes of the whole flight", Duration::from_secs(60), || async move {
        (s2.metric("swarmloc_fixes_emitted_total").await >= 10_000.0).then_some(())
    })
    .await;
    let db = s.db.clone();
    let dir = stop_within(s, Duration::from_secs(20)).await;
    assert_eq!(stored_items(&db).await, acked, "everything acknowledged is stored");
    drop(dir);
}

/// The real binary and a real SIGTERM: it exits, status 0, well within the bound, while a live
/// subscriber and an ingest client that never read hold connections whose write timeout is an
/// hour; everything acknowledged is in the database afterwards.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_stops_the_binary_while_clients_do_not_read() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("term.db");
    let port = free_port();
    let addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let base = format!("http://{addr}");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["serve", "--bind", &addr.to_string(), "--db"])
        .arg(&db)
        .args(["--fix-rate-hz", "100", "--min-hold-s", "1", "--max-hold-s", "5", "--shards", "2"])
        .args(["--ws-write-timeout-s", "3600"])
        .env_remove("SWARMLOC_CONFIG")
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .unwrap();
    let client = reqwest::Client::new();
    let health = format!("{base}/healthz");
    wait_for("server up", Duration::from_secs(30), || {
        let (c, u) = (client.clone(), health.clone());
        async move { c.get(&u).send().await.ok().filter(|r| r.status() == 200).map(|_| ()) }
    })
    .await;
    let tr = flight(4, 40.0, 23);
    for n in &tr.nodes {
        let body = match n.pos {
            Some([x, y, z]) => json!({"x": x, "y": y, "z": z, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
            None => json!({"x": null, "y": null, "z": null, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
        };
        let r = client.put(format!("{base}/api/v1/nodes/{}", n.node)).json(&body).send().await.unwrap();
        assert_eq!(r.status(), 200);
    }
    let _live = small_buffer_ws_at(addr, "/api/v1/live").await;
    let mut ingest = small_buffer_ws_at(addr, "/api/v1/ingest").await;
    assert!(flood_ingest(&mut ingest).await > 0);
    let mut acked = 0;
    for (path, body) in bodies(&tr, 0.5) {
        let r = client.post(format!("{base}{path}")).json(&body).send().await.unwrap();
        assert_eq!(r.status(), 200);
        acked += r.json::<Value>().await.unwrap()["accepted"].as_i64().unwrap();
    }
    let t0 = Instant::now();
    let st = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(st.success());
    let exited = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if t0.elapsed() > Duration::from_secs(20) {
            break None;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let Some(status) = exited else {
        let _ = child.kill();
        panic!("the server did not exit within 20 s of SIGTERM");
    };
    eprintln!("exited {status} {:?} after SIGTERM", t0.elapsed());
    assert!(status.success(), "{status}");
    assert_eq!(stored_items(&db).await, acked, "everything acknowledged is stored");
}
