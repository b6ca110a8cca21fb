//! The live WebSocket under pressure, the `uav` filter, WGS84 output, retention, shutdown.

mod server_support;

use std::time::Duration;

use futures_util::StreamExt;
use serde_json::{Value, json};
use server_support::*;
use swarmloc::model::Origin;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

async fn next_json(
    ws: &mut tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
) -> Value {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next()).await.expect("a live frame").unwrap().unwrap();
        if let Message::Text(t) = m {
            return serde_json::from_str(&t).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lagging_client_is_told_and_resynced_and_never_stalls_the_others() {
    // A broadcast buffer of 1: every burst of fixes makes a client lag.
    let origin = Origin { lat: 52.2297, lon: 21.0122, alt: 100.0 };
    let s = TestServer::start(|c| {
        c.live_buffer = 1;
        c.origin = Some(origin);
    })
    .await;
    let tr = flight(2, 20.0, 9);
    declare_nodes(&s, &tr).await;
    let (mut reader, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/live")).await.unwrap();
    // This one never reads.
    let (_stalled, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/live")).await.unwrap();
    let only = tr.uavs[1].clone();
    let (mut filtered, _) =
        tokio_tungstenite::connect_async(s.ws_url(&format!("/api/v1/live?uav={only}"))).await.unwrap();
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{b}");
    }
    let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::MIN, f64::max);
    let mut frames: Vec<Value> = Vec::new();
    // Read until every UAV's fixes are near the end of the flight: the UAVs may be on different
    // engine shards, which do not keep pace with each other.
    let mut last_t: std::collections::HashMap<String, f64> = tr.uavs.iter().map(|u| (u.clone(), 0.0)).collect();
    while last_t.values().any(|&t| t < t_end - 1.5) {
        let v = tokio::time::timeout(Duration::from_secs(20), next_json(&mut reader))
            .await
            .unwrap_or_else(|_| panic!("no live frame for 20 s; latest fix per UAV {last_t:?}, data end {t_end}"));
        match v["type"].as_str() {
            Some("lagged") => assert!(v["missed"].as_u64().unwrap() > 0, "{v}"),
            Some("fix") => {
                assert!(v["lat"].as_f64().is_some_and(|l| (l - origin.lat).abs() < 0.01), "WGS84 with an origin: {v}");
                assert!(v["lon"].as_f64().is_some() && v["alt"].as_f64().is_some());
                let t = last_t.get_mut(v["uav"].as_str().unwrap()).unwrap();
                *t = t.max(v["t"].as_f64().unwrap());
            }
            _ => panic!("unexpected frame {v}"),
        }
        frames.push(v);
    }
    let lags: Vec<usize> = (0..frames.len()).filter(|&i| frames[i]["type"] == "lagged").collect();
    assert!(!lags.is_empty(), "with a buffer of 1 the reader must have lagged");
    // Each notice is followed by the resync: the latest fix of every UAV known, one per UAV.
    let full_resync = lags.iter().any(|&i| {
        frames.len() > i + 2
            && frames[i + 1]["type"] == "fix"
            && frames[i + 2]["type"] == "fix"
            && frames[i + 1]["uav"] != frames[i + 2]["uav"]
    });
    assert!(full_resync, "a lagged notice followed by the latest fix of both UAVs");
    // The filtered client only ever sees its UAV: everything it was sent, read until it has
    // been quiet for 2 s (it lagged too, so it may hold a notice and one resynced fix only).
    let mut seen = 0;
    while let Ok(v) = tokio::time::timeout(Duration::from_secs(2), next_json(&mut filtered)).await {
        if v["type"] == "fix" {
            assert_eq!(v["uav"], only.as_str());
            seen += 1;
        }
    }
    assert!(seen > 0, "the filtered client got no fix of {only}");
    // Shutdown closes live sockets with 1001 (going away).
    s.stop().await;
    let close = loop {
        match reader.next().await {
            Some(Ok(Message::Close(c))) => break c,
            Some(Ok(_)) => continue,
            other => panic!("expected a close frame, got {other:?}"),
        }
    };
    assert_eq!(close.map(|c| c.code), Some(CloseCode::Away));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fix_retention_deletes_old_fixes_and_keeps_the_raw_rows() {
    let s = TestServer::start(|c| {
        c.retention_s = 0.0;
        c.fix_retention_s = 8.0;
        c.resume_s = 1.0;
    })
    .await;
    // 20 s of flight ending 1 s ago: its first 12 s of fixes are already past the retention.
    let tr = flight(1, 20.0, 3);
    declare_nodes(&s, &tr).await;
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{b}");
    }
    let s2 = &s;
    // Old fixes deleted while the recent ones are still there (one retention period of 2 s, and
    // the time the query takes, of slack).
    wait_for("fixes older than 8 s deleted, newer ones kept", Duration::from_secs(30), || async {
        let oldest =
            s2.db_scalar("SELECT COALESCE(CAST(1000 * MIN(t) AS INTEGER), 0) FROM fixes").await as f64 / 1000.0;
        (s2.db_scalar("SELECT COUNT(*) FROM fixes").await > 0 && oldest >= now() - 8.0 - 3.0).then_some(())
    })
    .await;
    let emitted = s.metric("swarmloc_fixes_emitted_total").await;
    assert!(emitted >= 0.8 * 10.0 * 20.0, "{emitted} fixes emitted");
    wait_for("every fix deleted once older than 8 s", Duration::from_secs(30), || async {
        (s2.db_scalar("SELECT COUNT(*) FROM fixes").await == 0).then_some(())
    })
    .await;
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64, "raw rows are kept");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_deletes_old_raw_rows_and_keeps_fixes() {
    retention_deletes_old_raw_rows(None).await;
}

/// The same on PostgreSQL (a real server started by the test).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_deletes_old_raw_rows_on_postgres() {
    let Some(pg) = server_support::postgres::Postgres::start("retention_deletes_old_raw_rows_on_postgres") else {
        return;
    };
    let url = pg.create_db("retention").await;
    retention_deletes_old_raw_rows(Some(&url)).await;
}

async fn retention_deletes_old_raw_rows(pg: Option<&str>) {
    let s = TestServer::start_on(pg, |c| c.retention_s = 2.0).await;
    let (st, _) = s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await;
    assert_eq!(st, 200);
    let t = now() - 1.0;
    let reports: Vec<Value> =
        (0..50).map(|i| json!({"t": t + i as f64 * 1e-3, "uav": "u", "node": "gs-a", "rssi_dbm": -60})).collect();
    let (st, b) = s.post("/api/v1/reports", &json!({"reports": reports})).await;
    // Committed (the 200 comes after the commit); not counted in the table here, which the
    // retention under test may already have emptied on a slow machine.
    assert_eq!((st, b["accepted"].as_u64()), (200, Some(50)), "{b}");
    let imu = json!({"imu": [{"t": t, "uav": "u", "vx": 0, "vy": 0, "vz": 0, "alt": null}]});
    assert_eq!(s.post("/api/v1/imu", &imu).await.0, 200);
    let s2 = &s;
    wait_for("retention to delete reports older than 2 s", Duration::from_secs(20), || async {
        (s2.db_scalar("SELECT COUNT(*) FROM rssi").await == 0 && s2.db_scalar("SELECT COUNT(*) FROM imu").await == 0)
            .then_some(())
    })
    .await;
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes").await, 1, "nodes are kept");
    s.stop().await;
}
