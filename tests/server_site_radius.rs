//! Finite but absurd positions (issue 9 item 10): positions outside the site radius are refused
//! with the field named, and one bad link never stops a UAV's fixes while good links remain.

mod server_support;

use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;
use swarmloc::eval::TruthTable;

fn detail(b: &Value) -> (Option<u64>, String, String) {
    let d = &b["details"][0];
    (d["index"].as_u64(), d["field"].as_str().unwrap().to_owned(), d["problem"].as_str().unwrap().to_owned())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn positions_outside_the_site_radius_are_refused_naming_the_field() {
    let s = TestServer::start(|c| c.site_radius_m = 5_000.0).await;
    // A node declared at x = 1e308.
    let (st, b) = s.put_node("gs-far", &json!({"x": 1e308, "y": 0, "z": 2})).await;
    assert_eq!(st, 422, "{b}");
    let (index, field, problem) = detail(&b);
    assert_eq!((index, field.as_str()), (None, "x"), "{b}");
    assert!(problem.contains("beyond ±1e7 m; no local frame reaches that far"), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes").await, 0);
    // Inside the radius it is accepted.
    assert_eq!(s.put_node("gs-a", &json!({"x": 4000, "y": 0, "z": 2})).await.0, 200);
    // A moving node's second position far away, on y.
    assert_eq!(s.put_node("relay", &json!({"x": null, "y": null, "z": null})).await.0, 200);
    let t = now() - 1.0;
    let body = json!({"positions": [{"t": t, "x": 1, "y": 2, "z": 3}, {"t": t + 0.1, "x": 1, "y": -1e308, "z": 3}]});
    let (st, b) = s.post("/api/v1/nodes/relay/positions", &body).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(detail(&b).0, Some(1), "{b}");
    assert_eq!(detail(&b).1, "y", "{b}");
    // GPS of a UAV at 6 km altitude.
    let body = json!({"gps": [{"t": t, "uav": "u1", "x": 0, "y": 0, "z": 6000}]});
    let (st, b) = s.post("/api/v1/gps", &body).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!((detail(&b).0, detail(&b).1.as_str()), (Some(0), "z"), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM node_positions").await, 0);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM gps").await, 0);
    // The same on the WebSocket: the error ack names index and field.
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    use futures_util::{SinkExt, StreamExt};
    let frame = json!({"seq": 1, "node": "relay", "positions": [{"t": t, "x": 9e9, "y": 0, "z": 0}]});
    ws.send(tokio_tungstenite::tungstenite::Message::Text(frame.to_string().into())).await.unwrap();
    let ack = loop {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next()).await.unwrap().unwrap().unwrap();
        if let tokio_tungstenite::tungstenite::Message::Text(t) = m {
            break serde_json::from_str::<Value>(&t).unwrap();
        }
    };
    assert_eq!(ack["error"]["status"], 422, "{ack}");
    assert_eq!((detail(&ack["error"]).0, detail(&ack["error"]).1.as_str()), (Some(0), "x"), "{ack}");
    s.stop().await;
}

/// Fixes of `uav` after `from` and the median error against truth.
async fn fixes_and_median_error(s: &TestServer, tr: &swarmloc::trace::Trace, from: f64) -> (usize, f64) {
    let uav = &tr.uavs[0];
    let fixes = s.get(&format!("/api/v1/uavs/{uav}/track?from={from}")).await;
    let truth = TruthTable::new(tr);
    let mut errs: Vec<f64> = fixes
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|f| {
            let t = f["t"].as_f64()?;
            let p = truth.uav_at(0, t)?;
            let d = [f["x"].as_f64()? - p[0], f["y"].as_f64()? - p[1], f["z"].as_f64()? - p[2]];
            Some((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    let n = errs.len();
    (n, if n == 0 { f64::INFINITY } else { errs[n / 2] })
}

/// How the relay's positions are corrupted in a run.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Relay {
    Honest,
    /// Every position 90 km away: inside the default 100 km site radius, so accepted, while every
    /// report still says the relay is near the UAV.
    FarButInside,
    /// From the middle of the flight on, every position at x = 1e308 (finite, absurd): refused,
    /// so the relay's last good position stands (before the site radius, it was accepted and the
    /// UAV's fixes stopped for good).
    Absurd,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_node_reported_far_away_does_not_stop_the_fixes_of_the_uavs_that_hear_it() {
    let tr = flight(1, 40.0, 31);
    let relay = tr.nodes.iter().find(|n| n.pos.is_none()).expect("the default flight has a moving relay").node.clone();
    let t0 = tr.rssi.iter().map(|r| r.t).fold(f64::INFINITY, f64::min);
    let relay_path = format!("/api/v1/nodes/{relay}/positions");
    let mut results = Vec::new();
    for run in [Relay::Honest, Relay::FarButInside, Relay::Absurd] {
        let s = TestServer::start(|_| {}).await;
        declare_nodes(&s, &tr).await;
        let mut refused = 0;
        for (k, (path, mut body)) in bodies(&tr, 0.5).into_iter().enumerate() {
            let absurd = run == Relay::Absurd && path == relay_path && k > 20;
            if path == relay_path && (run == Relay::FarButInside || absurd) {
                for p in body["positions"].as_array_mut().unwrap() {
                    p["x"] = json!(if absurd { 1e308 } else { 90_000.0 });
                }
            }
            let (st, b) = s.post(&path, &body).await;
            if absurd {
                assert_eq!(st, 422, "a position at x = 1e308 is refused: {b}");
                assert_eq!(detail(&b).1, "x", "{b}");
                refused += 1;
            } else {
                assert_eq!(st, 200, "{b}");
            }
        }
        assert_eq!(refused > 0, run == Relay::Absurd);
        let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::MIN, f64::max);
        let s2 = &s;
        let uav = tr.uavs[0].clone();
        let u2 = &uav;
        wait_for("fixes up to the end of the flight", Duration::from_secs(60), || async move {
            let v = s2.get("/api/v1/uavs").await;
            v.as_array()?.iter().find(|f| f["uav"] == u2.as_str())?["t"].as_f64().filter(|t| *t >= t_end - 2.0)
        })
        .await;
        s.wait_fixes_stored().await;
        let r = fixes_and_median_error(&s, &tr, t0 + 10.0).await;
        eprintln!("relay {run:?}: {} fixes after 10 s, median error {:.1} m", r.0, r.1);
        results.push(r);
        s.stop().await;
    }
    let clean = results[0];
    for (run, r) in [Relay::FarButInside, Relay::Absurd].iter().zip(&results[1..]) {
        // 10 Hz over the last ~29 s of the flight: the fixes keep coming from the other nodes.
        assert!(r.0 as f64 >= 0.9 * clean.0 as f64, "{run:?}: fixes: honest relay {} vs {}", clean.0, r.0);
    }
    // The refused positions never reach the engine: the fixes are as good as with an honest relay.
    assert!(
        results[2].1 <= 1.5 * clean.1 + 2.0,
        "median error: honest {:.1} m vs absurd {:.1} m",
        clean.1,
        results[2].1
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_positions_stored_before_the_rule_do_not_stop_fixes_after_a_restart() {
    let tr = flight(1, 40.0, 32);
    let relay = tr.nodes.iter().find(|n| n.pos.is_none()).unwrap().node.clone();
    let fixed = tr.nodes.iter().find(|n| n.pos.is_some()).unwrap().node.clone();
    let all = bodies(&tr, 0.5);
    let half = all.len() / 2;
    let s = TestServer::start(|_| {}).await;
    declare_nodes(&s, &tr).await;
    for (path, body) in &all[..half] {
        assert_eq!(s.post(path, body).await.0, 200);
    }
    let db = s.db.clone();
    let dir = s.stop().await;
    // What an older server accepted: a fixed node at x = 1e308 and the relay's latest
    // positions there too (replayed on resume).
    {
        use sqlx::{ConnectOptions, Executor};
        let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(&db).connect().await.unwrap();
        c.execute(sqlx::AssertSqlSafe(format!("UPDATE nodes SET x = 1e308 WHERE name = '{fixed}'"))).await.unwrap();
        c.execute(sqlx::AssertSqlSafe(format!(
            "UPDATE node_positions SET x = 1e308 WHERE rowid IN (SELECT p.rowid FROM node_positions p JOIN nodes n ON n.id = p.node_id WHERE n.name = '{relay}' ORDER BY p.t DESC LIMIT 5)"
        )))
        .await
        .unwrap();
    }
    let s = TestServer::start_in(dir, db, |_| {}).await;
    let t_half = all[half..]
        .iter()
        .filter(|(p, _)| p == "/api/v1/reports")
        .flat_map(|(_, b)| b["reports"].as_array().unwrap().iter().map(|r| r["t"].as_f64().unwrap()))
        .fold(f64::INFINITY, f64::min);
    for (path, body) in &all[half..] {
        let (st, b) = s.post(path, body).await;
        assert_eq!(st, 200, "{b}");
    }
    let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::MIN, f64::max);
    let uav = tr.uavs[0].clone();
    let s2 = &s;
    let u2 = &uav;
    wait_for("fixes up to the end of the flight after the restart", Duration::from_secs(60), || async move {
        let v = s2.get("/api/v1/uavs").await;
        v.as_array()?.iter().find(|f| f["uav"] == u2.as_str())?["t"].as_f64().filter(|t| *t >= t_end - 2.0)
    })
    .await;
    s.wait_fixes_stored().await;
    let (n, median) = fixes_and_median_error(&s, &tr, t_half).await;
    eprintln!("after the restart: {n} fixes, median error {median:.1} m");
    let expected = ((t_end - t_half) * 10.0) as usize;
    assert!(n as f64 >= 0.8 * expected as f64, "{n} fixes of about {expected}");
    assert!(median.is_finite() && median < 100.0, "median error {median:.1} m");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_an_origin_the_site_is_where_the_fixed_nodes_are() {
    // Map-grid coordinates (hundreds of km from (0, 0, 0)) keep working without --origin.
    let s = TestServer::start(|_| {}).await;
    for (i, (x, y)) in [(500_000.0, 5_800_000.0), (500_100.0, 5_800_000.0), (500_000.0, 5_800_100.0)].iter().enumerate()
    {
        let (st, b) = s.put_node(&format!("gs-{i}"), &json!({"x": x, "y": y, "z": 2})).await;
        assert_eq!(st, 200, "{b}");
    }
    let t = now() - 1.0;
    let gps = |x: f64, y: f64| json!({"gps": [{"t": t, "uav": "u1", "x": x, "y": y, "z": 30}]});
    assert_eq!(s.post("/api/v1/gps", &gps(500_050.0, 5_800_050.0)).await.0, 200);
    // 150 km north of the nodes: refused on y, naming the centre.
    let (st, b) = s.post("/api/v1/gps", &gps(500_050.0, 5_950_000.0)).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(detail(&b).1, "y", "{b}");
    assert!(detail(&b).2.contains("median"), "{b}");
    // A fourth node 1000 km away is refused; one nearby is fine.
    assert_eq!(s.put_node("gs-far", &json!({"x": 1_500_000.0, "y": 5_800_000.0, "z": 2})).await.0, 422);
    assert_eq!(s.put_node("gs-3", &json!({"x": 500_200.0, "y": 5_800_200.0, "z": 2})).await.0, 200);
    s.stop().await;
    // With --origin the frame is centred on it: the same coordinates are far from (0, 0, 0).
    let origin = swarmloc::model::Origin { lat: 52.2, lon: 21.0, alt: 100.0 };
    let s = TestServer::start(move |c| c.origin = Some(origin)).await;
    let (st, b) = s.put_node("gs-0", &json!({"x": 500_000.0, "y": 5_800_000.0, "z": 2})).await;
    assert_eq!(st, 422, "{b}");
    assert!(detail(&b).2.contains("--origin"), "{b}");
    assert_eq!(s.put_node("gs-0", &json!({"x": 50.0, "y": -20.0, "z": 2})).await.0, 200);
    s.stop().await;
}
