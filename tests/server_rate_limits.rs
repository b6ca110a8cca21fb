//! Rate limits that HTTP and the WebSocket share (issue 9 item 4): each ingest WebSocket frame is
//! charged to the caller's bucket like a request (an error ack with `retry_after_s`, nothing
//! stored; close 1008 when frames keep coming while refused), and an address that fails
//! authentication 20 times in a minute gets 429 with Retry-After — whatever token it sends next —
//! while another address is not affected.

mod server_support;

use std::net::{IpAddr, Ipv4Addr};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use swarmloc::server::auth::{Auth, RateLimit, Role};
use swarmloc::server::ingest_ws::ABUSE_REFUSED_FRAMES;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

const INGEST: &str = "ingest-token-0123456789abcdef";

fn frame(seq: usize, t: f64) -> String {
    json!({"seq": seq, "reports": [{"t": t, "uav": "u1", "node": "gs-a", "rssi_dbm": -60}]}).to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_frames_are_charged_like_requests() {
    // Tokenless: one bucket per client IP, 8 requests then one every 10 s.
    let rate = RateLimit { requests_per_s: 0.1, burst: 8, ..RateLimit::default() };
    let s = TestServer::start(move |c| c.auth = Auth::disabled_with_rate(rate).unwrap()).await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200); // 1 request
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap(); // 2
    let t0 = now() - 30.0;
    for i in 0..20 {
        ws.send(Message::Text(frame(i, t0 + i as f64 * 0.01).into())).await.unwrap();
    }
    let mut acks: Vec<Value> = Vec::new();
    while acks.len() < 20 {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("an ack").unwrap().unwrap();
        if let Message::Text(t) = m {
            acks.push(serde_json::from_str(&t).unwrap());
        }
    }
    let accepted: Vec<&Value> = acks.iter().filter(|a| a["accepted"] == 1).collect();
    let limited: Vec<&Value> = acks.iter().filter(|a| a["error"]["status"] == 429).collect();
    assert_eq!(accepted.len() + limited.len(), 20, "{acks:?}");
    assert!((6..=7).contains(&accepted.len()), "the 6 requests left in the bucket (one refill at most): {acks:?}");
    let e = &limited[0]["error"];
    assert!(e["retry_after_s"].as_u64().unwrap() >= 1, "{e}");
    assert!(e["error"].as_str().unwrap().contains("too many frames"), "{e}");
    assert!(limited.iter().all(|a| a["ack"].is_u64()), "each refused frame is acked with its seq");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, accepted.len() as i64, "refused frames stored nothing");
    // HTTP shares the bucket: the WebSocket emptied it.
    let r = s.client.get(s.url("/api/v1/nodes")).send().await.unwrap();
    assert_eq!(r.status(), 429);
    assert!(r.headers().contains_key("retry-after"));

    // Frames that keep coming while refused: the 100th refused frame within 10 s closes the
    // connection with 1008. Exactly as many as needed are sent (one more at a time should the
    // bucket have refilled meanwhile), so that no unread frame turns the close into a reset.
    let mut sent = 20;
    let mut answered = 20;
    let mut refused = limited.len();
    let close = loop {
        if answered == sent {
            let more = (ABUSE_REFUSED_FRAMES as usize).saturating_sub(refused).max(1);
            for _ in 0..more {
                ws.send(Message::Text(frame(sent, t0 + sent as f64 * 0.01).into())).await.unwrap();
                sent += 1;
            }
        }
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("an ack or a close") {
            Some(Ok(Message::Close(c))) => break c,
            Some(Ok(Message::Text(t))) => {
                let a: Value = serde_json::from_str(&t).unwrap();
                answered += 1;
                if a["error"]["status"] == 429 {
                    refused += 1;
                }
            }
            Some(Ok(_)) => {}
            other => panic!("expected a close frame, got {other:?}"),
        }
    };
    assert_eq!(refused, ABUSE_REFUSED_FRAMES as usize, "closed at the 100th refused frame, all acked before");
    let close = close.expect("a close code");
    assert_eq!(close.code, CloseCode::Policy, "{close:?}");
    assert!(close.reason.contains("rate limit"), "{close:?}");
    let m = s.client.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(m.status(), 200);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn repeated_401s_from_one_address_are_throttled() {
    let auth = Auth::from_tokens(vec![(Role::Ingest, INGEST.into())], RateLimit::default()).unwrap();
    let s = TestServer::start(move |c| c.auth = auth).await;
    let url = s.url("/api/v1/nodes");
    for i in 0..20 {
        let wrong = format!("wrong-token-{i:04}-0123456789");
        let r = s.client.get(&url).bearer_auth(&wrong).send().await.unwrap();
        assert_eq!(r.status(), 401, "attempt {i}");
    }
    let r = s.client.get(&url).bearer_auth("wrong-token-again-0123456789").send().await.unwrap();
    assert_eq!(r.status(), 429, "the 21st failure in a minute");
    let retry: u64 = r.headers()["retry-after"].to_str().unwrap().parse().unwrap();
    assert!((1..=60).contains(&retry), "{retry}");
    let b: Value = r.json().await.unwrap();
    assert!(b["error"].as_str().unwrap().contains("failed authentications"), "{b}");
    // The right token from that address is refused too until the window ends: a guess that
    // happens to be right gains nothing.
    let r = s.client.get(&url).bearer_auth(INGEST).send().await.unwrap();
    assert_eq!(r.status(), 429);
    // A WebSocket upgrade from that address as well.
    let e = tokio_tungstenite::connect_async(s.ws_url(&format!("/api/v1/ingest?token={INGEST}"))).await.unwrap_err();
    assert!(e.to_string().contains("429"), "{e}");
    // Another address (127.0.0.2 is loopback too) is not throttled.
    let other = reqwest::Client::builder().local_address(IpAddr::V4(Ipv4Addr::new(127, 0, 0, 2))).build().unwrap();
    let r = other.get(&url).bearer_auth(INGEST).send().await.unwrap();
    assert_eq!(r.status(), 200);
    s.stop().await;
}
