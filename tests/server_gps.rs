//! GPS input on a real server: `POST /api/v1/gps` is validated, committed and stored; nodes
//! declared without P0/γ are calibrated from the reports heard during the GPS period, and
//! `GET /api/v1/nodes` shows each node's estimate with its σ; `export` writes the GPS rows back as
//! `gps.csv`.

mod server_support;

use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gps_period_calibrates_undeclared_nodes_over_the_api() {
    let s = TestServer::start(|_| {}).await;
    let mut tr = flight(2, 40.0, 11);
    for n in &mut tr.nodes {
        n.p0_dbm = None;
        n.gamma = None;
    }
    declare_nodes(&s, &tr).await;

    // Before any data: the documented prior of an undeclared node, not a silent default.
    // (The engine shards take the declaration asynchronously, and publish every 0.5 s.)
    let nodes = wait_for("node estimates", Duration::from_secs(10), || async {
        let nodes = s.get("/api/v1/nodes").await;
        nodes.as_array().unwrap().iter().all(|n| n["channel_estimate"].is_object()).then_some(nodes)
    })
    .await;
    let est = &nodes[0]["channel_estimate"];
    assert_eq!(est["p0_dbm"], -40.0, "{nodes}");
    assert_eq!(est["p0_sigma_db"], 10.0, "{nodes}");
    assert_eq!(est["reports"], 0, "{nodes}");

    // Bad GPS items are rejected with their index and field, nothing stored.
    let (st, b) = s.post("/api/v1/gps", &json!({"gps": [{"t": now(), "uav": "a,b", "x": 0, "y": 0, "z": 1}]})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(b["details"][0]["index"], 0, "{b}");
    assert_eq!(b["details"][0]["field"], "uav", "{b}");
    let (st, b) = s.post("/api/v1/gps", &json!({"gps": [{"t": now(), "uav": "u", "x": 0, "y": 0}]})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(b["details"][0]["field"], "z", "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM gps").await, 0);

    // The first 20 s of truth as GPS, for both UAVs, streamed with the flight's reports and IMU
    // (each GPS row before the first body that reaches its time, as a live feed would).
    let t0 = tr.truth.iter().map(|r| r.t).fold(f64::INFINITY, f64::min);
    let gps: Vec<(f64, Value)> = tr
        .truth
        .iter()
        .filter(|r| r.t < t0 + 20.0)
        .map(|r| (r.t, json!({"t": r.t, "uav": tr.uavs[r.id as usize], "x": r.pos[0], "y": r.pos[1], "z": r.pos[2]})))
        .collect();
    let n_gps = gps.len();
    let mut sent = 0;
    for (path, body) in bodies(&tr, 0.5) {
        let t_max = body
            .as_object()
            .unwrap()
            .values()
            .next()
            .unwrap()
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|v| v["t"].as_f64())
            .fold(f64::NEG_INFINITY, f64::max);
        let due: Vec<Value> = gps[sent..].iter().take_while(|(t, _)| *t <= t_max).map(|(_, v)| v.clone()).collect();
        if !due.is_empty() {
            sent += due.len();
            let (st, b) = s.post("/api/v1/gps", &json!({ "gps": due })).await;
            assert_eq!(st, 200, "{b}");
        }
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{path}: {b}");
    }
    assert_eq!(sent, n_gps);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM gps").await, n_gps as i64);

    // Every ground node has been taught by the GPS-period reports, and says how well.
    let nodes = wait_for("calibrated nodes", Duration::from_secs(20), || async {
        let nodes = s.get("/api/v1/nodes").await;
        let done = nodes.as_array().unwrap().iter().all(|n| n["channel_estimate"]["reports"].as_u64() > Some(50));
        done.then_some(nodes)
    })
    .await;
    for n in nodes.as_array().unwrap() {
        let e = &n["channel_estimate"];
        let (p0, sp0, g, sg) = (
            e["p0_dbm"].as_f64().unwrap(),
            e["p0_sigma_db"].as_f64().unwrap(),
            e["gamma"].as_f64().unwrap(),
            e["gamma_sigma"].as_f64().unwrap(),
        );
        assert!(sp0 < 10.0 && sg < 0.6, "{n}: σ did not shrink");
        assert!((p0 + 40.0).abs() > 1e-9 || (g - 2.0).abs() > 1e-9, "{n}: estimate did not move");
    }

    // export writes the GPS rows as gps.csv, which evaluate reads back.
    let dir = s.stop().await;
    let out = dir.path().join("export");
    let db = dir.path().join("test.db");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["export", "--db"])
        .arg(&db)
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let back = swarmloc::trace::load(&out).unwrap();
    assert_eq!(back.gps.len(), n_gps);
}
