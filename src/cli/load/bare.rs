//! The stack's own ceiling: a bare axum server that only parses the ingestion JSON into the same
//! record structs as the server (`crate::model`) and answers `{"accepted": N}` — no validation,
//! no database, no engine. `swarmloc load --bare` drives it with the same generator, on its own
//! two-thread runtime (as a separate server process would have), so the server's figures can be
//! read as a fraction of what HTTP + JSON alone cost on this machine.

use std::net::SocketAddr;

use axum::Router;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, body::Bytes};
use serde::Deserialize;
use serde_json::json;

use crate::model::{ImuSample, RssiReport};

#[derive(Deserialize)]
struct Reports {
    reports: Vec<RssiReport>,
}

#[derive(Deserialize)]
struct Imus {
    imu: Vec<ImuSample>,
}

#[derive(Deserialize)]
struct Pos {
    #[allow(dead_code)]
    t: f64,
    #[allow(dead_code)]
    x: f64,
    #[allow(dead_code)]
    y: f64,
    #[allow(dead_code)]
    z: f64,
}

#[derive(Deserialize)]
struct Positions {
    positions: Vec<Pos>,
}

/// One ingest-socket frame: exactly one of the arrays.
#[derive(Deserialize)]
struct Frame {
    seq: u64,
    reports: Option<Vec<RssiReport>>,
    imu: Option<Vec<ImuSample>>,
    positions: Option<Vec<Pos>>,
}

fn accepted(n: usize) -> Response {
    Json(json!({ "accepted": n })).into_response()
}

fn bad(e: serde_json::Error) -> Response {
    (StatusCode::BAD_REQUEST, Json(json!({ "error": e.to_string() }))).into_response()
}

async fn reports(body: Bytes) -> Response {
    match serde_json::from_slice::<Reports>(&body) {
        Ok(r) => accepted(r.reports.len()),
        Err(e) => bad(e),
    }
}

async fn imu(body: Bytes) -> Response {
    match serde_json::from_slice::<Imus>(&body) {
        Ok(r) => accepted(r.imu.len()),
        Err(e) => bad(e),
    }
}

async fn positions(body: Bytes) -> Response {
    match serde_json::from_slice::<Positions>(&body) {
        Ok(r) => accepted(r.positions.len()),
        Err(e) => bad(e),
    }
}

async fn node(body: Bytes) -> Response {
    match serde_json::from_slice::<serde_json::Value>(&body) {
        Ok(v) => Json(v).into_response(),
        Err(e) => bad(e),
    }
}

async fn ingest(ws: WebSocketUpgrade) -> Response {
    ws.on_upgrade(ingest_socket)
}

async fn ingest_socket(mut socket: WebSocket) {
    while let Some(Ok(msg)) = socket.recv().await {
        let Message::Text(text) = msg else { continue };
        let answer = match serde_json::from_str::<Frame>(text.as_str()) {
            Ok(f) => {
                let n = f.reports.map(|v| v.len()).or(f.imu.map(|v| v.len())).or(f.positions.map(|v| v.len()));
                json!({ "ack": f.seq, "accepted": n.unwrap_or(0) })
            }
            Err(e) => json!({ "ack": null, "error": { "message": e.to_string() } }),
        };
        if socket.send(Message::Text(answer.to_string().into())).await.is_err() {
            break;
        }
    }
}

async fn live(ws: WebSocketUpgrade) -> Response {
    // No engine, no fixes: hold the socket open until the client leaves.
    ws.on_upgrade(|mut s: WebSocket| async move { while let Some(Ok(_)) = s.recv().await {} })
}

/// The bare router: the ingestion routes of docs/API.md, parse-and-answer only.
pub fn router() -> Router {
    Router::new()
        .route("/api/v1/reports", post(reports))
        .route("/api/v1/imu", post(imu))
        .route("/api/v1/nodes/{node}", put(node))
        .route("/api/v1/nodes/{node}/positions", post(positions))
        .route("/api/v1/ingest", get(ingest))
        .route("/api/v1/live", get(live))
        .route("/healthz", get(|| async { "ok" }))
        .layer(axum::extract::DefaultBodyLimit::max(4 * 1024 * 1024))
}

/// A running bare server; dropping it stops it.
pub struct BareServer {
    pub addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BareServer {
    /// Start on 127.0.0.1 (ephemeral port) on a runtime of its own with `threads` workers.
    pub fn start(threads: usize) -> anyhow::Result<Self> {
        let std_listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        std_listener.set_nonblocking(true)?;
        let addr = std_listener.local_addr()?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads.max(1))
            .thread_name("bare-axum")
            .enable_all()
            .build()?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            rt.block_on(async move {
                let listener = match tokio::net::TcpListener::from_std(std_listener) {
                    Ok(l) => l,
                    Err(e) => return tracing::error!("bare server: {e}"),
                };
                let serve = axum::serve(listener, router()).with_graceful_shutdown(async move {
                    let _ = stopped.await;
                });
                if let Err(e) = serve.await {
                    tracing::error!("bare server: {e}");
                }
            });
        });
        Ok(Self { addr, stop: Some(stop), thread: Some(thread) })
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for BareServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
