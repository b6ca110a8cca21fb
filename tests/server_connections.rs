//! Connection bounds (issue 9 item 7): half-sent requests (slow loris) and idle keep-alive
//! connections are closed after their timeouts, connections over the cap are refused with a
//! clear 503, and a legitimate request is still served during the attack.

mod server_support;

use std::time::{Duration, Instant};

use server_support::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const CAP: usize = 40;

fn limits(c: &mut swarmloc::server::ServerConfig) {
    c.header_read_timeout_s = 1.0;
    c.idle_timeout_s = 2.0;
    c.max_connections = CAP;
}

/// Read until the server closes the connection (EOF or reset); what was read.
async fn read_to_close(s: &mut TcpStream, bound: Duration) -> Option<Vec<u8>> {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + bound;
    loop {
        let left = deadline.checked_duration_since(Instant::now())?;
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Err(_) => return None, // still open
            Ok(Ok(0)) | Ok(Err(_)) => return Some(got),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_loris_connections_are_closed_and_a_legitimate_request_is_still_served() {
    let s = TestServer::start(limits).await;
    // Three times the cap of half-sent requests, each trickling a header line now and then.
    let mut loris = Vec::new();
    for _ in 0..3 * CAP {
        let mut c = TcpStream::connect(s.addr).await.unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n").await.unwrap();
        loris.push(c);
    }
    let trickle = {
        let mut conns = loris;
        tokio::spawn(async move {
            for i in 0..10 {
                for c in conns.iter_mut() {
                    let _ = c.write_all(format!("X-Slow-{i}: 1\r\n").as_bytes()).await;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            conns
        })
    };
    // A legitimate client, retrying a refused connection as the 503 says.
    let client = reqwest::Client::builder().pool_max_idle_per_host(0).build().unwrap();
    let url = s.url("/healthz");
    let refused = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let served = wait_for("a legitimate request to be served during the attack", Duration::from_secs(15), || {
        let (client, url) = (client.clone(), url.clone());
        let refused = refused.clone();
        async move {
            match client.get(&url).send().await {
                Ok(r) if r.status() == 200 => Some(r.json::<serde_json::Value>().await.unwrap()),
                Ok(r) => {
                    assert_eq!(r.status(), 503, "a refusal is a 503");
                    assert_eq!(r.headers()["retry-after"], "1");
                    let b: serde_json::Value = r.json().await.unwrap();
                    assert!(b["error"].as_str().unwrap().contains("--max-connections"), "{b}");
                    refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    None
                }
                Err(_) => None,
            }
        }
    })
    .await;
    assert_eq!(served["status"], "ok");
    // Every half-sent request is closed by the server (before: never).
    let mut conns = trickle.await.unwrap();
    for (i, c) in conns.iter_mut().enumerate() {
        let answer = read_to_close(c, Duration::from_secs(15)).await;
        let answer = answer.unwrap_or_else(|| panic!("half-sent request {i} still open"));
        let text = String::from_utf8_lossy(&answer);
        // Closed silently by the header-read timeout, or refused with the 503 over the cap.
        assert!(text.is_empty() || text.starts_with("HTTP/1.1 503"), "{text}");
    }
    let metrics = s.client.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let refused_total: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("swarmloc_http_connections_refused_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap();
    assert!(refused_total >= (2 * CAP) as f64, "the connections over the cap are counted: {refused_total}");
    eprintln!(
        "legitimate client refused {} times before being served",
        refused.load(std::sync::atomic::Ordering::Relaxed)
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_keep_alive_connection_is_closed() {
    let s = TestServer::start(limits).await;
    let mut c = TcpStream::connect(s.addr).await.unwrap();
    c.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").await.unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), c.read(&mut buf)).await.unwrap().unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"), "{}", String::from_utf8_lossy(&buf[..n]));
    // Keep-alive, then silence: the server closes it (before: never).
    let rest = read_to_close(&mut c, Duration::from_secs(15)).await;
    assert!(rest.is_some(), "the idle keep-alive connection is still open after 15 s");
    // A connection that never sends a byte is closed too.
    let mut silent = TcpStream::connect(s.addr).await.unwrap();
    assert!(read_to_close(&mut silent, Duration::from_secs(15)).await.is_some(), "a silent connection is still open");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websockets_keep_their_place_under_the_cap_until_they_close() {
    let s = TestServer::start(|c| {
        c.max_connections = 3;
        c.header_read_timeout_s = 0.5;
        c.idle_timeout_s = 0.5;
    })
    .await;
    // The start-up health checks' keep-alive connection holds a place until the server closes
    // it for idleness (0.5 s): a connection refused meanwhile is retried, so that three open.
    let mut open = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(15);
    while open.len() < 3 {
        match tokio_tungstenite::connect_async(s.ws_url("/api/v1/live")).await {
            Ok((ws, _)) => open.push(ws),
            Err(e) => {
                assert!(Instant::now() < deadline, "three WebSockets never opened under a cap of three: {e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
    let client = reqwest::Client::builder().pool_max_idle_per_host(0).build().unwrap();
    let r = client.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 503, "three open WebSockets fill a cap of three");
    // One closes: its place is free again.
    let mut ws = open.pop().unwrap();
    ws.close(None).await.unwrap();
    drop(ws);
    let url = s.url("/healthz");
    wait_for("a place under the cap once a WebSocket closed", Duration::from_secs(10), || {
        let (c, u) = (client.clone(), url.clone());
        async move { c.get(&u).send().await.ok().filter(|r| r.status() == 200).map(|_| ()) }
    })
    .await;
    drop(open);
    s.stop().await;
}
