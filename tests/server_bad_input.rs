//! One test per validation rule of docs/API.md: each bad batch gets the documented status and error
//! body (`{"error": sentence, "details": [{index, field, problem}]}`), and the database holds
//! nothing of it. Plus oversized bodies and WebSocket frames, tokens, and the bind policy.

mod server_support;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use swarmloc::server::auth::{Auth, RateLimit, Role};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

async fn server() -> TestServer {
    let s = TestServer::start(|c| {
        c.max_body_bytes = 64 * 1024;
        c.max_ws_message_bytes = 64 * 1024;
    })
    .await;
    let (st, b) = s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1, "p0_dbm": -40, "gamma": 2})).await;
    assert_eq!(st, 200, "{b}");
    let (st, b) = s.put_node("relay", &json!({"x": null, "y": null, "z": null})).await;
    assert_eq!(st, 200, "{b}");
    assert_eq!(b["moving"], true);
    s
}

fn good(t: f64) -> Value {
    json!({"t": t, "uav": "u1", "node": "gs-a", "rssi_dbm": -70})
}

/// Assert the error answer: status, the detail at `index`/`field`, and an empty database.
async fn rejected(
    s: &TestServer,
    status: u16,
    answer: (u16, Value),
    index: Option<usize>,
    field: Option<&str>,
) -> Value {
    let (st, body) = answer;
    assert_eq!(st, status, "{body}");
    assert!(body["error"].as_str().is_some_and(|e| !e.is_empty()), "error sentence: {body}");
    let details = body["details"].as_array().unwrap_or_else(|| panic!("details array: {body}"));
    if let Some(f) = field {
        let d = details.iter().find(|d| d["field"] == f).unwrap_or_else(|| panic!("detail for {f}: {body}"));
        assert_eq!(d["index"].as_u64().map(|i| i as usize), index, "{body}");
        assert!(d["problem"].as_str().is_some_and(|p| !p.is_empty()), "{body}");
    }
    for table in ["rssi", "imu", "node_positions"] {
        assert_eq!(s.db_scalar(&format!("SELECT COUNT(*) FROM {table}")).await, 0, "{table} holds nothing");
    }
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rule_has_its_status_and_body_and_stores_nothing() {
    let s = server().await;
    let t = now();
    let path = "/api/v1/reports";

    // Malformed JSON: 400 with line and column.
    let b = rejected(&s, 400, s.post_raw(path, r#"{"reports": [{"t": 1,"#).await, None, None).await;
    assert!(b["error"].as_str().unwrap().contains("line 1 column"), "{b}");
    rejected(&s, 400, s.post_raw(path, "not json").await, None, None).await;

    // Wrong types: 422 naming index and field from the serde path.
    let body = format!(r#"{{"reports": [{}, {{"t": {t}, "uav": "u1", "node": "gs-a", "rssi_dbm": "NaN"}}]}}"#, good(t));
    rejected(&s, 422, s.post_raw(path, body).await, Some(1), Some("rssi_dbm")).await;
    let body = json!({"reports": [good(t), {"t": "now", "uav": "u1", "node": "gs-a", "rssi_dbm": -70}]});
    rejected(&s, 422, s.post(path, &body).await, Some(1), Some("t")).await;
    let body = json!({"reports": [{"t": t, "uav": "u1", "node": "gs-a"}]});
    rejected(&s, 422, s.post(path, &body).await, Some(0), Some("rssi_dbm")).await;
    rejected(&s, 422, s.post(path, &json!({"reports": 5})).await, None, Some("reports")).await;

    // ∞ (JSON has no literal: 1e999 overflows f64) and out-of-range RSSI.
    let body = format!(
        r#"{{"reports": [{}, {}, {{"t": {t}, "uav": "u1", "node": "gs-a", "rssi_dbm": 1e999}}]}}"#,
        good(t),
        good(t)
    );
    rejected(&s, 422, s.post_raw(path, body).await, Some(2), Some("rssi_dbm")).await;
    let body = r#"{"reports": [{"t": 1e999, "uav": "u1", "node": "gs-a", "rssi_dbm": -60}]}"#;
    rejected(&s, 422, s.post_raw(path, body).await, Some(0), Some("t")).await;
    for bad in [-131.0, 20.5, -1000.0] {
        let body = json!({"reports": [good(t), {"t": t, "uav": "u1", "node": "gs-a", "rssi_dbm": bad}]});
        rejected(&s, 422, s.post(path, &body).await, Some(1), Some("rssi_dbm")).await;
    }

    // Unknown node (policy: nodes must be registered first).
    let body = json!({"reports": [good(t), {"t": t, "uav": "u1", "node": "gs-zz", "rssi_dbm": -60}]});
    let b = rejected(&s, 422, s.post(path, &body).await, Some(1), Some("node")).await;
    assert!(b["details"][0]["problem"].as_str().unwrap().contains("PUT /api/v1/nodes"), "{b}");

    // Times: more than 5 s ahead, more than an hour old.
    let body = json!({"reports": [good(t), good(t + 60.0)]});
    rejected(&s, 422, s.post(path, &body).await, Some(1), Some("t")).await;
    let body = json!({"reports": [good(t - 7200.0), good(t)]});
    rejected(&s, 422, s.post(path, &body).await, Some(0), Some("t")).await;

    // Ids: empty, a comma, a control character, more than 64 bytes.
    for (i, bad) in ["", "u,1", "u\n1", &"u".repeat(65)].into_iter().enumerate() {
        let body = json!({"reports": [good(t), {"t": t, "uav": bad, "node": "gs-a", "rssi_dbm": -60}]});
        let b = rejected(&s, 422, s.post(path, &body).await, Some(1), Some("uav")).await;
        assert_eq!(b["details"].as_array().unwrap().len(), 1, "case {i}: {b}");
    }

    // IMU: a non-finite velocity spelt as a string, and an overflowing altitude.
    let body = json!({"imu": [{"t": t, "uav": "u1", "vx": "inf", "vy": 0, "vz": 0, "alt": null}]});
    rejected(&s, 422, s.post("/api/v1/imu", &body).await, Some(0), Some("vx")).await;
    let body = format!(r#"{{"imu": [{{"t": {t}, "uav": "u1", "vx": 0, "vy": 0, "vz": 0, "alt": -1e999}}]}}"#);
    rejected(&s, 422, s.post_raw("/api/v1/imu", body).await, Some(0), Some("alt")).await;

    // Node positions: for a node with a fixed position, for an unknown node, non-finite.
    let pos = json!({"positions": [{"t": t, "x": 1, "y": 2, "z": 3}]});
    rejected(&s, 422, s.post("/api/v1/nodes/gs-a/positions", &pos).await, None, Some("node")).await;
    rejected(&s, 422, s.post("/api/v1/nodes/ghost/positions", &pos).await, None, Some("node")).await;
    let body = format!(r#"{{"positions": [{{"t": {t}, "x": 1, "y": 1e999, "z": 3}}]}}"#);
    rejected(&s, 422, s.post_raw("/api/v1/nodes/relay/positions", body).await, Some(0), Some("y")).await;

    // Node declarations: partial position, bad gamma, a comma in the name.
    let (st, b) = s.put_node("gs-b", &json!({"x": 1, "y": null, "z": 2})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("x")), "{b}");
    let (st, b) = s.put_node("gs-b", &json!({"x": 1, "y": 1, "z": 2, "gamma": -1})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("gamma")), "{b}");
    let (st, b) = s.put_node("gs%2Cb", &json!({"x": 1, "y": 1, "z": 2})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("node")), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes").await, 2, "no rejected node stored");

    // Over the body limit (64 KiB here): 413 with the same body shape.
    let many: Vec<Value> = (0..2000).map(|_| good(t)).collect();
    let b = rejected(&s, 413, s.post(path, &json!({"reports": many})).await, None, None).await;
    assert!(b["error"].as_str().unwrap().contains("limit"), "{b}");

    // After all that, a good batch is accepted.
    // (Two distinct reports: an exact duplicate would be stored once, tests/server_idempotency.rs.)
    let (st, b) = s.post(path, &json!({"reports": [good(t), good(t - 0.5)]})).await;
    assert_eq!((st, b["accepted"].as_u64()), (200, Some(2)), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 2);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_bad_frames_get_error_acks_and_oversized_frames_close_1009() {
    let s = server().await;
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    let ack = async |ws: &mut tokio_tungstenite::WebSocketStream<_>| -> Value {
        let Message::Text(t) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
        serde_json::from_str(&t).unwrap()
    };
    ws.send(Message::Text("{\"seq\": 1, \"reports\": [".into())).await.unwrap();
    let v = ack(&mut ws).await;
    assert_eq!((v["ack"].clone(), v["error"]["status"].as_u64()), (Value::Null, Some(400)), "{v}");
    let frame = json!({"seq": 2, "reports": [{"t": now(), "uav": "u1", "node": "gs-a", "rssi_dbm": 99}]});
    ws.send(Message::Text(frame.to_string().into())).await.unwrap();
    let v = ack(&mut ws).await;
    assert_eq!((v["ack"].as_u64(), v["error"]["status"].as_u64()), (Some(2), Some(422)), "{v}");
    assert_eq!(v["error"]["details"][0]["field"], "rssi_dbm");
    assert_eq!(v["error"]["details"][0]["index"], 0);
    let frame = json!({"seq": 3, "reports": [], "imu": []});
    ws.send(Message::Text(frame.to_string().into())).await.unwrap();
    let v = ack(&mut ws).await;
    assert_eq!((v["ack"].as_u64(), v["error"]["status"].as_u64()), (Some(3), Some(422)), "{v}");
    ws.send(Message::Binary(vec![1u8, 2, 3].into())).await.unwrap();
    let v = ack(&mut ws).await;
    assert_eq!(v["error"]["status"], 400, "{v}");

    // A frame over the 64 KiB limit closes the connection with 1009 (message too big).
    let many: Vec<Value> = (0..2000).map(|_| good(now())).collect();
    ws.send(Message::Text(json!({"seq": 4, "reports": many}).to_string().into())).await.unwrap();
    let close = match ws.next().await {
        Some(Ok(Message::Close(c))) => c,
        other => panic!("expected a close frame, got {other:?}"),
    };
    assert_eq!(close.map(|c| c.code), Some(CloseCode::Size));
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 0);
    s.stop().await;
}

const ADMIN: &str = "admin-token-0123456789abcdef";
const INGEST: &str = "ingest-token-0123456789abcdef";
const READ: &str = "read-token-0123456789abcdef";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_are_required_and_roles_enforced() {
    let tokens = vec![(Role::Admin, ADMIN.into()), (Role::Ingest, INGEST.into()), (Role::Read, READ.into())];
    let auth = Auth::from_tokens(tokens, RateLimit::default()).unwrap();
    let s = TestServer::start(move |c| c.auth = auth).await;
    let c = &s.client;
    let node = json!({"x": 0, "y": 0, "z": 1});
    let put = |tok: Option<&str>| {
        let mut r = c.put(s.url("/api/v1/nodes/gs-a")).json(&node);
        if let Some(t) = tok {
            r = r.bearer_auth(t);
        }
        r.send()
    };
    assert_eq!(put(None).await.unwrap().status(), 401, "missing token");
    assert_eq!(put(Some("wrong-token-0123456789abcdef")).await.unwrap().status(), 401, "wrong token");
    assert_eq!(put(Some(INGEST)).await.unwrap().status(), 403, "ingest may not declare nodes");
    assert_eq!(put(Some(ADMIN)).await.unwrap().status(), 200);

    let reports = json!({"reports": [good(now())]});
    let post = |tok: &str| c.post(s.url("/api/v1/reports")).bearer_auth(tok).json(&reports).send();
    let r = post(READ).await.unwrap();
    assert_eq!(r.status(), 403, "read may not ingest");
    let b: Value = r.json().await.unwrap();
    assert!(b["error"].as_str().is_some() && b["details"].is_array(), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 0);
    assert_eq!(post(INGEST).await.unwrap().status(), 200);
    let r = c.get(s.url("/api/v1/nodes")).send().await.unwrap();
    assert_eq!(r.status(), 401, "reads need a token too");
    let r = c.get(s.url("/api/v1/nodes")).bearer_auth(READ).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(c.get(s.url("/healthz")).send().await.unwrap().status(), 200, "healthz is open");
    // Browsers' WebSockets: the token as a query parameter.
    let e = tokio_tungstenite::connect_async(s.ws_url("/api/v1/live")).await.unwrap_err();
    assert!(e.to_string().contains("401"), "{e}");
    tokio_tungstenite::connect_async(s.ws_url(&format!("/api/v1/live?token={READ}"))).await.unwrap();
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_loopback_bind_without_tokens_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = test_config(dir.path().join("x.db"));
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    let e = swarmloc::server::run(config.clone(), listener, async {}).await.unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains("refusing to listen") && msg.contains("--insecure"), "{msg}");
    assert!(!dir.path().join("x.db").exists(), "refused before touching the database");
    // With --insecure it starts (and stops at once here).
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    let config = swarmloc::server::ServerConfig { insecure: true, ..config };
    swarmloc::server::run(config, listener, async {}).await.unwrap();
}

/// Every route of the router × every credential, against the one role table
/// (`openapi::ROUTE_ROLES`): none or a wrong token is 401 where a role is needed, a lower role
/// 403, an adequate one neither (whatever the handler then says); public routes never ask.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_every_role_as_the_role_table_says() {
    use swarmloc::server::openapi::{ROUTE_ROLES, ROUTES};
    let tokens = vec![(Role::Admin, ADMIN.into()), (Role::Ingest, INGEST.into()), (Role::Read, READ.into())];
    let auth = Auth::from_tokens(tokens, RateLimit::default()).unwrap();
    let s = TestServer::start(move |c| c.auth = auth).await;
    assert_eq!(ROUTE_ROLES.len(), ROUTES.len(), "every route has its role in the table");
    let creds: [(&str, Option<&str>, Option<Role>); 5] = [
        ("none", None, None),
        ("wrong", Some("not-a-token-of-this-server"), None),
        ("read", Some(READ), Some(Role::Read)),
        ("ingest", Some(INGEST), Some(Role::Ingest)),
        ("admin", Some(ADMIN), Some(Role::Admin)),
    ];
    for (i, &(method, path, need)) in ROUTE_ROLES.iter().enumerate() {
        let url = s.url(&path.replace("{node}", "gs-x").replace("{uav}", "u-x"));
        // Each route from its own loopback address: 20 failed authentications from one address
        // in a minute are throttled with 429 (tests/server_rate_limits.rs), and this walk makes
        // two per route.
        let ip = std::net::Ipv4Addr::new(127, 0, 1, 1 + i as u8);
        let client = reqwest::Client::builder().local_address(std::net::IpAddr::V4(ip)).build().unwrap();
        for (name, token, role) in creds {
            let mut req = match method {
                "GET" => client.get(&url),
                "POST" => client.post(&url),
                "PUT" => client.put(&url),
                m => panic!("unexpected method {m}"),
            };
            if method != "GET" {
                req = req.header("content-type", "application/json").body("{}");
            }
            if let Some(t) = token {
                req = req.bearer_auth(t);
            }
            let status = req.send().await.unwrap().status().as_u16();
            let expect_ok = match (need, role) {
                (None, _) => true,
                (Some(_), None) => {
                    assert_eq!(status, 401, "{method} {path} with {name} credentials");
                    continue;
                }
                (Some(n), Some(r)) => r >= n,
            };
            if expect_ok {
                assert!(status != 401 && status != 403, "{method} {path} with {name}: {status}");
            } else {
                assert_eq!(status, 403, "{method} {path} with {name} credentials");
            }
        }
    }
}
