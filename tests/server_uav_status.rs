//! A missing fix says why: `GET /api/v1/uavs` gives every UAV's status (with `all=true` also the
//! UAVs that never had a fix), and `/metrics` counts the fixes due that could not be given.

mod server_support;

use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_uav_without_enough_links_is_listed_with_its_reason() {
    let s = TestServer::start(|_| {}).await;
    // Two nodes: one short of the three a fix needs.
    for (n, x) in [("a", 0.0), ("b", 30.0)] {
        let (st, b) = s.put_node(n, &json!({"x": x, "y": 0.0, "z": 1.0, "p0_dbm": -40.0, "gamma": 2.0})).await;
        assert_eq!(st, 200, "{b}");
    }
    let t0 = now() - 3.0;
    let reports: Vec<Value> = (0..30)
        .flat_map(|k| {
            let t = t0 + 0.1 * f64::from(k);
            [
                json!({"t": t, "uav": "lonely", "node": "a", "rssi_dbm": -70.0}),
                json!({"t": t + 0.01, "uav": "lonely", "node": "b", "rssi_dbm": -72.0}),
            ]
        })
        .collect();
    let (st, b) = s.post("/api/v1/reports", &json!({ "reports": reports })).await;
    assert_eq!(st, 200, "{b}");

    let entry = wait_for("the UAV's no-fix status", Duration::from_secs(30), || async {
        let all = s.get("/api/v1/uavs?all=true").await;
        all.as_array()?.iter().find(|u| u["uav"] == "lonely" && u["status"]["reason"].is_string()).cloned()
    })
    .await;
    let st = &entry["status"];
    assert_eq!(st["fix"], false, "{entry}");
    assert_eq!(st["reason"], "too_few_links", "{entry}");
    assert!(st["detail"].as_str().unwrap().contains("of 3"), "{entry}");
    assert!(entry.get("x").is_none(), "no made-up position: {entry}");
    // Version 1's list holds fixes only.
    let v1 = s.get("/api/v1/uavs").await;
    assert!(v1.as_array().unwrap().iter().all(|u| u["uav"] != "lonely"), "{v1}");

    let metrics = s.client.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let line = metrics.lines().find(|l| l.starts_with("swarmloc_no_fix_total{reason=\"too_few_links\"}"));
    let count: f64 = line.and_then(|l| l.rsplit(' ').next()).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    assert!(count >= 1.0, "no-fix counter: {line:?}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fixed_uav_carries_its_status_and_the_filters_whiteness_check() {
    let s = TestServer::start(|_| {}).await;
    let tr = flight(1, 20.0, 5);
    declare_nodes(&s, &tr).await;
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{b}");
    }
    let uav = tr.uavs[0].clone();
    let entry = wait_for("a fix with its status and whiteness check", Duration::from_secs(60), || async {
        let v = s.get("/api/v1/uavs").await;
        v.as_array()?
            .iter()
            .find(|u| u["uav"] == uav.as_str() && u["status"]["innovation_pairs"].as_u64().is_some_and(|n| n > 100))
            .cloned()
    })
    .await;
    assert!(entry["x"].is_number(), "{entry}");
    let st = &entry["status"];
    assert!(st["last_fix_t"].is_number(), "{entry}");
    let rho = st["innovation_rho1"].as_f64().unwrap();
    assert!(rho.abs() < 0.2, "a simulated flight matches the default noise model: rho1 {rho}");
    s.stop().await;
}
