//! Ingestion round trips on a real server: a simulated flight (rebased to now) posted over REST
//! and over the WebSocket; everything is stored, fixes flow on the live WebSocket and converge to
//! truth; tracks in the three formats.

mod server_support;

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use swarmloc::eval::TruthTable;
use tokio_tungstenite::tungstenite::Message;

/// The bound on the live fixes is `evaluate`'s own figure for the very same flight: the test
/// replays the trace through `swarmloc::eval::replay` (what `swarmloc evaluate` runs; on this
/// flight `swarmloc simulate --uavs 2 --duration 40 --seed 7 F && swarmloc evaluate F` printed a
/// tight p95 of 58.76 m when this test was written) and requires the live p95 after a 10 s
/// warm-up to be within 5 % + 0.5 m of the replay's p95 over the same fixes' times.
const MARGIN_REL: f64 = 0.05;
const MARGIN_ABS_M: f64 = 0.5;
/// Sanity ceiling, twice evaluate's 58.76 m: a live path that diverges fails even if the
/// estimation regresses in the replay too.
const CEILING_M: f64 = 120.0;

/// p95 of the replayed (evaluate) fixes of `tr` after `from`, errors against truth.
fn replay_p95(tr: &swarmloc::trace::Trace, from: f64) -> f64 {
    let stream = swarmloc::eval::input_stream(tr, 0.0).unwrap();
    let mut rec = swarmloc::eval::Recorder::default();
    let config = swarmloc::engine::EngineConfig::default();
    swarmloc::eval::replay(
        tr,
        &stream,
        &config,
        &swarmloc::engine::schedule::ScheduleConfig::default(),
        &mut rec,
        &|_| {},
    )
    .unwrap();
    let truth = TruthTable::new(tr);
    let errs: Vec<f64> = rec
        .fixes
        .iter()
        .filter(|(t, _, r)| *t >= from && r.is_ok())
        .map(|(t, u, r)| (r.as_ref().unwrap().pos - truth.uav_at(*u, *t).unwrap()).norm())
        .collect();
    p95(errs)
}

fn p95(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * 0.95).ceil() as usize).saturating_sub(1).min(v.len() - 1)]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_flight_is_stored_and_live_fixes_converge() {
    let s = TestServer::start(|_| {}).await;
    let tr = flight(2, 40.0, 7);
    declare_nodes(&s, &tr).await;

    let (mut live, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/live")).await.unwrap();
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{path}: {b}");
        let n = body.as_object().unwrap().values().next().unwrap().as_array().unwrap().len();
        assert_eq!(b["accepted"], n);
    }
    // Every acknowledged row is in the database.
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM imu").await, tr.imu.len() as i64);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM node_positions").await, tr.node_track.len() as i64);

    // Live fixes of both UAVs, up to the end of the flight (the window is flushed when idle).
    let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::MIN, f64::max);
    let t_start = tr.rssi.iter().map(|r| r.t).fold(f64::MAX, f64::min);
    let mut fixes: Vec<Value> = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    loop {
        let last_t =
            |u: &str| fixes.iter().filter(|f| f["uav"] == u).map(|f| f["t"].as_f64().unwrap()).fold(0.0, f64::max);
        if tr.uavs.iter().all(|u| last_t(u) >= t_end - 1.5) {
            break;
        }
        let msg = tokio::time::timeout_at(deadline, live.next()).await.expect("live fixes up to the end of the flight");
        let Message::Text(text) = msg.unwrap().unwrap() else { continue };
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["type"], "fix", "{v}");
        fixes.push(v);
    }
    let truth = TruthTable::new(&tr);
    let mut errs = Vec::new();
    for f in &fixes {
        assert_eq!(f["method"], "tight");
        assert_eq!(f["cov"].as_array().unwrap().len(), 6);
        let t = f["t"].as_f64().unwrap();
        if t < t_start + 10.0 {
            continue;
        }
        let uav = tr.uavs.iter().position(|u| *u == f["uav"]).unwrap() as u32;
        let p = truth.uav_at(uav, t).unwrap();
        let e = ((f["x"].as_f64().unwrap() - p.x).powi(2)
            + (f["y"].as_f64().unwrap() - p.y).powi(2)
            + (f["z"].as_f64().unwrap() - p.z).powi(2))
        .sqrt();
        errs.push(e);
    }
    assert!(errs.len() > 2 * 25 * 10, "fixes at 10 Hz over the last 30 s of both UAVs: {}", errs.len());
    let p = p95(errs);
    let bound = replay_p95(&tr, t_start + 10.0);
    eprintln!("live tight p95 error {p:.2} m over {} fixes; evaluate replay p95 {bound:.2} m", fixes.len());
    assert!(p <= bound * (1.0 + MARGIN_REL) + MARGIN_ABS_M, "live p95 {p:.2} m vs replay p95 {bound:.2} m");
    assert!(p < CEILING_M, "live p95 {p:.2} m");

    // The latest fix of each UAV, and the stored track in three formats.
    s.wait_fixes_stored().await;
    let uavs = s.get("/api/v1/uavs").await;
    assert_eq!(uavs.as_array().unwrap().len(), 2, "{uavs}");
    let u = &tr.uavs[0];
    let track = s.get(&format!("/api/v1/uavs/{u}/track?from={}", t_start + 10.0)).await;
    let track = track.as_array().unwrap();
    assert!(track.len() > 250, "{}", track.len());
    assert!(track.windows(2).all(|w| w[0]["t"].as_f64() < w[1]["t"].as_f64()));
    let csv =
        s.client.get(s.url(&format!("/api/v1/uavs/{u}/track?format=csv"))).send().await.unwrap().text().await.unwrap();
    assert!(csv.starts_with("t,uav,x,y,z,sxx,syy,szz,sxy,sxz,syz,method,links,gdop,vx,"), "{csv:.80}");
    assert!(csv.lines().count() > 250);
    // No origin: RFC 7946 GeoJSON cannot be served (tests/server_geo.rs), its local variant can.
    let geo = s.get(&format!("/api/v1/uavs/{u}/track?format=geojson-local")).await;
    assert_eq!(geo["features"][0]["geometry"]["type"], "LineString");
    let r = s.client.get(s.url("/api/v1/uavs/nobody/track")).send().await.unwrap();
    assert_eq!(r.status(), 404);

    // Nodes with reception statistics.
    let nodes = s.get("/api/v1/nodes").await;
    assert_eq!(nodes.as_array().unwrap().len(), tr.nodes.len());
    assert!(nodes.as_array().unwrap().iter().all(|n| n["last_heard_t"].as_f64().is_some()), "{nodes}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_ingestion_acks_every_frame_in_order() {
    let s = TestServer::start(|_| {}).await;
    let tr = flight(1, 20.0, 3);
    declare_nodes(&s, &tr).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    let mut sent = 0u64;
    for (seq, (path, body)) in bodies(&tr, 0.5).into_iter().enumerate() {
        let mut frame = body.as_object().unwrap().clone();
        frame.insert("seq".into(), json!(seq));
        if let Some(node) = path.strip_prefix("/api/v1/nodes/").and_then(|p| p.strip_suffix("/positions")) {
            frame.insert("node".into(), json!(node));
        }
        ws.send(Message::Text(Value::Object(frame).to_string().into())).await.unwrap();
        sent += 1;
    }
    // One more frame that is invalid: it gets an error ack and changes nothing.
    let bad = json!({"seq": "last", "reports": [{"t": now(), "uav": "u", "node": "nope", "rssi_dbm": -50}]});
    ws.send(Message::Text(bad.to_string().into())).await.unwrap();
    let mut accepted = 0u64;
    for seq in 0..sent {
        let Message::Text(t) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
        let v: Value = serde_json::from_str(&t).unwrap();
        assert_eq!(v["ack"], seq, "acks in frame order: {v}");
        accepted += v["accepted"].as_u64().unwrap_or_else(|| panic!("{v}"));
    }
    let Message::Text(t) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
    let v: Value = serde_json::from_str(&t).unwrap();
    assert_eq!(v["ack"], "last");
    assert_eq!(v["error"]["status"], 422);
    assert_eq!(v["error"]["details"][0]["field"], "node");
    assert_eq!(accepted as usize, tr.rssi.len() + tr.imu.len() + tr.node_track.len());
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64);
    let uav = tr.uavs[0].clone();
    let s2 = &s;
    wait_for("fixes from WebSocket-ingested data", Duration::from_secs(30), || async {
        let v = s2.get("/api/v1/uavs").await;
        v.as_array().unwrap().iter().any(|f| f["uav"] == uav).then_some(())
    })
    .await;
    ws.close(None).await.unwrap();
    s.stop().await;
}

/// `GET /api/v1/nodes` shows a moving node at its latest committed position (largest `t`, not
/// the last posted), with `moving: true`, and again after a restart (restored from the database).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_show_a_moving_nodes_latest_position() {
    let s = TestServer::start(|_| {}).await;
    let (st, _) = s.put_node("fixed", &json!({"x": 1.0, "y": 2.0, "z": 3.0})).await;
    assert_eq!(st, 200);
    let (st, _) = s.put_node("rover", &json!({"x": null, "y": null, "z": null})).await;
    assert_eq!(st, 200);
    let node =
        |nodes: &Value, name: &str| nodes.as_array().unwrap().iter().find(|n| n["node"] == name).unwrap().clone();
    let nodes = s.get("/api/v1/nodes").await;
    let rover = node(&nodes, "rover");
    assert!(rover["x"].is_null() && rover["moving"] == true, "no position yet: {rover}");
    assert!(rover.get("position_t").is_none(), "{rover}");

    let t = now();
    let body = json!({"positions": [
        {"t": t - 2.0, "x": 10.0, "y": 20.0, "z": 5.0},
        {"t": t - 1.0, "x": 11.0, "y": 21.0, "z": 6.0},
        {"t": t - 1.5, "x": 99.0, "y": 99.0, "z": 99.0},
    ]});
    let (st, b) = s.post("/api/v1/nodes/rover/positions", &body).await;
    assert_eq!((st, b["accepted"].as_u64()), (200, Some(3)), "{b}");
    // An older position posted later does not move it back.
    let (st, _) = s
        .post("/api/v1/nodes/rover/positions", &json!({"positions": [{"t": t - 3.0, "x": 0.0, "y": 0.0, "z": 0.0}]}))
        .await;
    assert_eq!(st, 200);
    let check = |nodes: &Value| {
        let rover = node(nodes, "rover");
        assert_eq!(rover["moving"], true, "{rover}");
        assert_eq!(
            (rover["x"].as_f64(), rover["y"].as_f64(), rover["z"].as_f64()),
            (Some(11.0), Some(21.0), Some(6.0)),
            "{rover}"
        );
        assert!((rover["position_t"].as_f64().unwrap() - (t - 1.0)).abs() < 1e-6, "{rover}");
        let fixed = node(nodes, "fixed");
        assert_eq!((fixed["x"].as_f64(), fixed["moving"].as_bool()), (Some(1.0), Some(false)), "{fixed}");
        assert!(fixed.get("position_t").is_none(), "{fixed}");
    };
    check(&s.get("/api/v1/nodes").await);

    let db = s.db.clone();
    let dir = s.stop().await;
    let s = TestServer::start_in(dir, db, |_| {}).await;
    check(&s.get("/api/v1/nodes").await);
    s.stop().await;
}
