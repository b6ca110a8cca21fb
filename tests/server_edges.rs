//! The smaller edges of issue 9 ("also seen"): query-string errors in the JSON error shape, a
//! huge wrong-type value not echoed back, positional arrays refused as report objects, URL and
//! subprotocol tokens on WebSocket upgrades only, and invalid UTF-8 in a WebSocket text frame
//! closing with 1007; unknown routes and wrong methods in the JSON error shape.

mod server_support;

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use swarmloc::server::auth::{Auth, RateLimit, Role};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::frame::coding::{CloseCode, Data, OpCode};
use tokio_tungstenite::tungstenite::protocol::frame::{Frame, Utf8Bytes};

const READ: &str = "read-token-0123456789abcdef";
const ADMIN: &str = "admin-token-0123456789abcdef";

async fn first_text(
    ws: &mut tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
) -> Value {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("an answer").unwrap().unwrap();
        if let Message::Text(t) = m {
            return serde_json::from_str(&t).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_query_string_answers_the_json_error_shape_naming_the_parameter() {
    let s = TestServer::start(|_| {}).await;
    let r = s.client.get(s.url("/api/v1/uavs/u1/track?from=abc")).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("application/json"));
    let b: Value = r.json().await.unwrap();
    assert!(b["error"].as_str().unwrap().contains("from"), "{b}");
    assert_eq!(b["details"][0]["field"], "from", "{b}");
    assert!(b["details"][0]["problem"].as_str().is_some(), "{b}");
    // A valid query still works (unknown UAV: 404 in the JSON shape).
    let r = s.client.get(s.url("/api/v1/uavs/u1/track?from=1&limit=5")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    s.stop().await;
}

/// Unknown routes and wrong methods answer the JSON error shape (they were empty bodies), and a
/// refused query value says it is a query parameter (it said "invalid batch").
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_routes_wrong_methods_and_refused_query_values_answer_json() {
    let s = TestServer::start(|_| {}).await;
    let r = s.client.get(s.url("/api/v1/nope")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    let b: Value = r.json().await.unwrap();
    assert!(b["error"].as_str().unwrap().contains("no route GET /api/v1/nope"), "{b}");
    let r = s.client.delete(s.url("/api/v1/nodes")).send().await.unwrap();
    assert_eq!(r.status(), 405);
    assert_eq!(r.headers()["allow"], "GET,HEAD");
    let b: Value = r.json().await.unwrap();
    assert!(b["error"].as_str().unwrap().contains("does not take DELETE"), "{b}");
    let r = s.client.get(s.url("/api/v1/uavs/u1/track?format=xml")).send().await.unwrap();
    assert_eq!(r.status(), 422);
    let b: Value = r.json().await.unwrap();
    assert!(b["error"].as_str().unwrap().starts_with("invalid query parameter format: must be json"), "{b}");
    assert_eq!(b["details"][0]["field"], "format", "{b}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_wrong_type_value_is_not_echoed_in_full() {
    let s = TestServer::start(|_| {}).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    let huge = "x".repeat(1 << 20);
    let body = json!({"reports": [{"t": now(), "uav": "u", "node": "gs-a", "rssi_dbm": huge}]});
    let (st, b) = s.post("/api/v1/reports", &body).await;
    assert_eq!(st, 422, "{b}");
    let text = b.to_string();
    assert!(text.len() < 2000, "the error body is {} bytes", text.len());
    let problem = b["details"][0]["problem"].as_str().unwrap();
    assert!(problem.contains(&format!("\"{}…\"", "x".repeat(64))), "{problem}");
    assert_eq!((b["details"][0]["index"].as_u64(), b["details"][0]["field"].as_str()), (Some(0), Some("rssi_dbm")));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn positional_arrays_are_refused_as_items_and_as_bodies() {
    let s = TestServer::start(|_| {}).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    let t = now() - 1.0;
    let (st, b) = s.post("/api/v1/reports", &json!({"reports": [[t, "u", "gs-a", -70]]})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(b["details"][0]["index"], 0, "{b}");
    assert!(b["details"][0]["problem"].as_str().unwrap().contains("positional arrays are not accepted"), "{b}");
    // The same for the other item lists and for a whole body sent as an array.
    let (st, b) = s.post("/api/v1/imu", &json!({"imu": [[t, "u", 0, 0, 0, null]]})).await;
    assert_eq!(st, 422, "{b}");
    let (st, b) = s.post("/api/v1/reports", &json!([[[t, "u", "gs-a", -70]]])).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(b["details"][0]["field"], "body", "{b}");
    let r = s.client.put(s.url("/api/v1/nodes/gs-b")).json(&json!([0, 0, 1, null, null])).send().await.unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await + s.db_scalar("SELECT COUNT(*) FROM imu").await, 0);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes").await, 1);
    // Objects are still fine.
    let (st, b) =
        s.post("/api/v1/reports", &json!({"reports": [{"t": t, "uav": "u", "node": "gs-a", "rssi_dbm": -70}]})).await;
    assert_eq!((st, b["accepted"].as_u64()), (200, Some(1)), "{b}");
    // And on the WebSocket.
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    let frame = json!({"seq": 1, "reports": [[t, "u", "gs-a", -70]]});
    ws.send(Message::Text(frame.to_string().into())).await.unwrap();
    let ack = first_text(&mut ws).await;
    assert_eq!((ack["ack"].as_u64(), ack["error"]["status"].as_u64()), (Some(1), Some(422)), "{ack}");
    ws.send(Message::Text("[1, 2]".into())).await.unwrap();
    let ack = first_text(&mut ws).await;
    assert_eq!(ack["error"]["status"], 422, "{ack}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn url_and_subprotocol_tokens_are_for_websocket_upgrades_only() {
    let tokens = vec![(Role::Admin, ADMIN.into()), (Role::Read, READ.into())];
    let auth = Auth::from_tokens(tokens, RateLimit::default()).unwrap();
    let s = TestServer::start(move |c| c.auth = auth).await;
    let c = &s.client;
    let r = c.get(s.url(&format!("/api/v1/nodes?token={READ}"))).send().await.unwrap();
    assert_eq!(r.status(), 401, "a token in the URL of a plain request");
    let r = c.get(s.url("/api/v1/nodes")).header("sec-websocket-protocol", format!("bearer.{READ}")).send().await;
    assert_eq!(r.unwrap().status(), 401, "a subprotocol token on a plain request");
    let r = c.get(s.url(&format!("/metrics?token={READ}"))).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(c.get(s.url("/api/v1/nodes")).bearer_auth(READ).send().await.unwrap().status(), 200);
    // WebSockets still take both.
    tokio_tungstenite::connect_async(s.ws_url(&format!("/api/v1/live?token={READ}"))).await.unwrap();
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = s.ws_url("/api/v1/live").into_client_request().unwrap();
    req.headers_mut().insert("sec-websocket-protocol", format!("bearer.{READ}").parse().unwrap());
    let (_ws, resp) = tokio_tungstenite::connect_async(req).await.unwrap();
    assert_eq!(resp.headers()["sec-websocket-protocol"], format!("bearer.{READ}").as_str());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_utf8_in_a_text_frame_closes_with_1007() {
    let s = TestServer::start(|_| {}).await;
    for path in ["/api/v1/ingest", "/api/v1/live"] {
        let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url(path)).await.unwrap();
        let bad = Frame::message(vec![b'{', 0xff, 0xfe, b'}'], OpCode::Data(Data::Text), true);
        ws.send(Message::Frame(bad)).await.unwrap();
        let close = loop {
            match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("a close frame") {
                Some(Ok(Message::Close(c))) => break c,
                Some(Ok(_)) => continue,
                other => panic!("{path}: expected a close frame, got {other:?}"),
            }
        };
        let close = close.unwrap_or_else(|| panic!("{path}: a close frame with a code"));
        assert_eq!(close.code, CloseCode::Invalid, "{path}: {close:?}");
        let _: Utf8Bytes = close.reason;
    }
    s.stop().await;
}
