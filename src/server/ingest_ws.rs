//! WebSocket ingestion `/api/v1/ingest`: each text frame is one batch
//! (`{"seq": 7, "reports": [...]}`, `{"seq": 8, "imu": [...]}` or
//! `{"seq": 9, "node": "relay", "positions": [...]}`), answered by `{"ack": 7, "accepted": N}`
//! once committed, or `{"ack": 7, "error": {"status": 422, "error": .., "details": [..]}}`.
//!
//! Retries (docs/API.md "Retries and batch ids"): a connection opened with `?client_id=ID` makes
//! each frame's `seq` (with that client id) the frame's batch id; a frame may also carry its own
//! `batch_id`. A frame sent again under the same id is acked as the first time, storing nothing.
//!
//! Frames are pipelined: up to [`IN_FLIGHT`] frames of one connection wait for their commit at
//! once (all in the same group commits), acks go out in frame order. A frame over the size limit
//! closes the connection with code 1009 (message too big), a text frame that is not UTF-8 with 1007;
//! a binary frame gets an error ack. A
//! client that does not read its acks is dropped after `--ws-write-timeout-s` with close 1008.

use axum::Extension;
use axum::extract::{Query, State};
use std::time::Duration;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::{IntoResponse, Response};
use futures_util::future::{BoxFuture, FutureExt};
use futures_util::stream::FuturesOrdered;
use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use super::AppState;
use super::auth::{BearerSubprotocol, Caller};
use super::error::status_of;
use super::ws::{self, Sent};
use crate::ingest::rejection::{ErrorBody, objects_opt, parse_json_object};
use crate::ingest::{Accepted, BatchId, PositionIn, Rejection, Submission, Until};
use crate::model::{GpsFix, ImuSample, RssiReport};

/// Frames of one connection waiting for their commit at once.
pub const IN_FLIGHT: usize = 64;
/// Frames refused by the rate limit within [`ABUSE_WINDOW`] after which the connection is
/// closed with 1008 (policy violation).
pub const ABUSE_REFUSED_FRAMES: u32 = 100;
/// The window of [`ABUSE_REFUSED_FRAMES`].
pub const ABUSE_WINDOW: Duration = Duration::from_secs(10);

/// A client text frame of `/api/v1/ingest`: one batch with a sequence number, all or nothing like
/// the REST batches. Exactly one of `reports`, `imu`, `gps` or `positions` (with `node`).
#[derive(Debug, Deserialize, ToSchema)]
#[schema(as = IngestFrame)]
pub(crate) struct Frame {
    /// A number or a string, echoed as `ack`; with the connection's `client_id`, the frame's batch id.
    #[serde(default)]
    #[schema(value_type = Object)]
    seq: Value,
    #[serde(default, deserialize_with = "objects_opt")]
    reports: Option<Vec<RssiReport>>,
    #[serde(default, deserialize_with = "objects_opt")]
    imu: Option<Vec<ImuSample>>,
    #[serde(default, deserialize_with = "objects_opt")]
    gps: Option<Vec<GpsFix>>,
    /// The moving node of a `positions` frame.
    #[schema(schema_with = crate::model::schema::node_id)]
    node: Option<String>,
    #[serde(default, deserialize_with = "objects_opt")]
    positions: Option<Vec<PositionIn>>,
    #[schema(schema_with = crate::model::schema::until_or_null)]
    until: Option<f64>,
    #[schema(schema_with = crate::model::schema::quiet_sources)]
    quiet: Option<Vec<String>>,
    #[schema(schema_with = crate::ingest::batch_id_schema)]
    batch_id: Option<String>,
}

/// The upgrade's query string: `client_id` (other parameters, such as `token`, are the auth
/// layer's).
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct IngestParams {
    /// The client's id: each frame's seq, with it, is the frame's batch id (a frame sent again
    /// within 24 h is acked as the first time, storing nothing). The batch id rule (1 to 128
    /// printable ASCII characters).
    #[param(min_length = 1, max_length = 128, pattern = "^[ -~]*$")]
    client_id: Option<String>,
}

#[derive(Debug, Deserialize)]
struct SeqOnly {
    #[serde(default)]
    seq: Value,
}

/// `GET /api/v1/ingest` (WebSocket upgrade).
#[utoipa::path(get, path = "/api/v1/ingest", operation_id = "ingest", tag = "ingest",
    summary = "Ingest batches over a WebSocket",
    description = "WebSocket upgrade for sustained ingestion; same validation and durability as the REST batches. Each client text frame is an IngestFrame; the server answers each with an IngestAck once the batch is committed. Frames above the size limit close the connection (1009). A request that is not a WebSocket upgrade is answered 426 with the JSON error.",
    params(IngestParams, super::openapi::WsHeaders),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol; server text frames are IngestAcks.", body = IngestAck),
        (status = 426, description = "Not a WebSocket upgrade request.", body = crate::ingest::rejection::ErrorBody)))]
pub async fn handler(
    State(state): State<AppState>,
    proto: Option<Extension<BearerSubprotocol>>,
    caller: Option<Extension<Caller>>,
    slot: Option<Extension<super::http::ConnSlot>>,
    params: Result<Query<IngestParams>, axum::extract::rejection::QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let mut ws = match ws {
        Ok(ws) => ws,
        Err(e) => return super::error::ApiError::from(e).into_response(),
    };
    let client = match params.map(|Query(p)| p.client_id) {
        Ok(None) => None,
        Ok(Some(c)) => match BatchId::check(&c, "client_id") {
            Ok(()) => Some(c),
            Err(e) => return super::error::ApiError::Rejected(e).into_response(),
        },
        Err(e) => {
            let e = Rejection::invalid(None, "client_id", e.body_text(), "invalid_value");
            return super::error::ApiError::Rejected(e).into_response();
        }
    };
    if let Some(Extension(p)) = proto {
        ws.set_selected_protocol(p.0);
    }
    let max = state.config.max_ws_message_bytes;
    let tracker = state.tracker.clone();
    ws.max_message_size(max).max_frame_size(max).on_upgrade(move |socket| {
        tracker.track_future(async move {
            // The connection keeps its place under --max-connections while the socket is open.
            let _slot = slot;
            ingest_loop(state, socket, client, caller.map(|Extension(c)| c)).await
        })
    })
}

/// The server's answer to one ingest frame, sent once the batch is committed (or refused).
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
pub(crate) enum IngestAck<'a> {
    Accepted {
        /// The frame's `seq`.
        #[schema(value_type = Object)]
        ack: Value,
        #[serde(flatten)]
        accepted: Accepted,
    },
    Refused {
        #[schema(value_type = Object)]
        ack: Value,
        error: AckError<'a>,
    },
}

/// Why a frame was refused: the error body of the REST routes with the HTTP status it would have
/// had and, when a retry may succeed, after how many seconds.
#[derive(Serialize, ToSchema)]
pub(crate) struct AckError<'a> {
    status: u16,
    #[serde(flatten)]
    #[schema(inline)]
    body: ErrorBody<'a>,
    #[serde(skip_serializing_if = "Option::is_none")]
    retry_after_s: Option<u64>,
}

fn to_text(ack: &IngestAck<'_>) -> String {
    serde_json::to_string(ack).unwrap_or_default()
}

pub(crate) fn error_ack(seq: Value, e: &Rejection) -> String {
    let error = AckError { status: status_of(e).as_u16(), body: e.error_body(), retry_after_s: e.retry_after_s() };
    to_text(&IngestAck::Refused { ack: seq, error })
}

/// What an ingest frame carries: its `seq`, its submission and batch id (`client`: the
/// connection's client id), or its `seq` and why it is refused. Pure: the fuzz targets call it.
pub(crate) fn frame_submission(
    text: &str,
    client: Option<&str>,
) -> Result<(Value, Submission, Option<BatchId>), (Value, Rejection)> {
    let frame: Frame = match parse_json_object(text.as_bytes()) {
        Ok(f) => f,
        Err(e) => {
            let seq = serde_json::from_str::<SeqOnly>(text).map(|s| s.seq).unwrap_or(Value::Null);
            return Err((seq, e));
        }
    };
    let seq = frame.seq;
    // The frame's batch id: its own `batch_id`, else its `seq` under the connection's client id.
    let id = match (frame.batch_id, client, &seq) {
        (Some(b), ..) => BatchId::from_parts(Some(b), None),
        (None, Some(c), Value::Number(_) | Value::String(_)) => {
            Ok(Some(BatchId::Seq { client: c.to_string(), seq: seq.to_string() }))
        }
        _ => Ok(None),
    };
    let id = match id {
        Ok(id) => id,
        Err(e) => return Err((seq, e)),
    };
    let until = match Until::from_fields(frame.until, frame.quiet) {
        Ok(u) => u,
        Err(e) => return Err((seq, e)),
    };
    let submission = match (frame.reports, frame.imu, frame.gps, frame.positions) {
        (Some(items), None, None, None) => Submission::Reports { items, until },
        (None, Some(items), None, None) => Submission::Imu { items, until },
        (None, None, Some(items), None) => Submission::Gps { items, until },
        (None, None, None, Some(items)) => match frame.node {
            Some(node) => Submission::Positions { node, items, until },
            None => {
                let e = Rejection::invalid(None, "node", "a positions frame must name its node", "invalid_value");
                return Err((seq, e));
            }
        },
        _ => {
            let e = Rejection::invalid(
                None,
                "reports",
                "a frame must carry exactly one of reports, imu, gps or positions",
                "invalid_value",
            );
            return Err((seq, e));
        }
    };
    Ok((seq, submission, id))
}

async fn handle_frame(state: AppState, text: String, client: Option<std::sync::Arc<str>>) -> String {
    let (seq, submission, id) = match frame_submission(&text, client.as_deref()) {
        Ok(f) => f,
        Err((seq, e)) => {
            state.ingest.count_rejection(&e, 1);
            return error_ack(seq, &e);
        }
    };
    let r = state.ingest.submit_with_id(submission, id).await;
    match r {
        Ok(accepted) => to_text(&IngestAck::Accepted { ack: seq, accepted }),
        Err(e) => error_ack(seq, &e),
    }
}

/// The error ack of a frame refused by the rate limit (the frame is not looked at beyond its `seq`).
fn limited_ack(text: &str, retry_after_s: u64) -> String {
    let seq = serde_json::from_str::<SeqOnly>(text).map(|s| s.seq).unwrap_or(Value::Null);
    let error = format!(
        "too many frames for this client (--rate-limit-per-s); nothing of this frame was stored; retry in {retry_after_s} s"
    );
    let body = ErrorBody { error, details: &[] };
    to_text(&IngestAck::Refused { ack: seq, error: AckError { status: 429, body, retry_after_s: Some(retry_after_s) } })
}

/// Frames refused by the rate limit in the current window of one connection.
struct Abuse {
    since: std::time::Instant,
    refused: u32,
}

impl Abuse {
    /// One more refused frame; true once the connection is to be closed.
    fn refused(&mut self) -> bool {
        if self.since.elapsed() >= ABUSE_WINDOW {
            *self = Abuse { since: std::time::Instant::now(), refused: 0 };
        }
        self.refused += 1;
        self.refused >= ABUSE_REFUSED_FRAMES
    }
}

async fn ingest_loop(state: AppState, socket: WebSocket, client: Option<String>, caller: Option<Caller>) {
    let mut abuse = Abuse { since: std::time::Instant::now(), refused: 0 };
    let client: Option<std::sync::Arc<str>> = client.map(Into::into);
    let (mut sink, mut stream) = socket.split();
    let mut pending: FuturesOrdered<BoxFuture<'static, String>> = FuturesOrdered::new();
    let cancel = state.cancel.clone();
    let wt = Duration::from_secs_f64(state.config.ws_write_timeout_s);
    let mut closing: Option<(u16, &'static str)> = None;
    // Every ack send is bounded (`ws.rs`): a client that does not read its acks is dropped.
    loop {
        tokio::select! {
            biased;
            Some(ack) = pending.next(), if !pending.is_empty() => {
                match ws::send(&mut sink, Message::Text(ack.into()), wt, &cancel).await {
                    Sent::Ok => {}
                    Sent::Closed => return,
                    Sent::Stalled => return ws::drop_stalled(&mut sink, &state.metrics, "ingest").await,
                }
            }
            _ = cancel.cancelled(), if closing.is_none() => {
                closing = Some((1001, "server shutting down"));
                break;
            }
            msg = stream.next(), if pending.len() < IN_FLIGHT => match msg {
                // Every data frame is charged to the caller's rate-limit bucket, like a request.
                Some(Ok(m @ (Message::Text(_) | Message::Binary(_)))) => {
                    if let Some(Err(retry_after_s)) = caller.as_ref().map(|c| state.auth.charge(c)) {
                        state.metrics.reports_rejected("rate_limited", 1);
                        let ack = match &m {
                            Message::Text(t) => limited_ack(t.as_str(), retry_after_s),
                            _ => limited_ack("", retry_after_s),
                        };
                        pending.push_back(async move { ack }.boxed());
                        if abuse.refused() {
                            closing = Some((1008, "rate limit exceeded: too many frames refused"));
                            break;
                        }
                        continue;
                    }
                    if let Message::Text(t) = m {
                        let st = state.clone();
                        pending.push_back(handle_frame(st, t.to_string(), client.clone()).boxed());
                    } else {
                        let e = Rejection::Malformed("binary frames are not accepted; send JSON text frames".into());
                        pending.push_back(async move { error_ack(Value::Null, &e) }.boxed());
                    }
                }
                Some(Ok(Message::Close(_))) | None => break,
                Some(Ok(_)) => {}
                Some(Err(e)) => {
                    tracing::debug!(error = %e, "ingest websocket read error");
                    closing = Some(ws::close_for_read_error(&e));
                    break;
                }
            },
        }
    }
    // Answer every frame already received (their batches are being committed) before closing;
    // once shutdown has begun, for at most `SHUTDOWN_GRACE`.
    let drain = async {
        while let Some(ack) = pending.next().await {
            match ws::send(&mut sink, Message::Text(ack.into()), wt, &cancel).await {
                Sent::Ok => {}
                Sent::Closed => return Sent::Closed,
                Sent::Stalled => return Sent::Stalled,
            }
        }
        Sent::Ok
    };
    let grace_over = async {
        cancel.cancelled().await;
        tokio::time::sleep(ws::SHUTDOWN_GRACE).await;
    };
    let drained = tokio::select! {
        d = drain => d,
        _ = grace_over => Sent::Stalled,
    };
    match drained {
        Sent::Ok => match closing {
            Some((code, reason)) => ws::close(&mut sink, code, reason).await,
            None => {
                let _ = tokio::time::timeout(ws::CLOSE_TIMEOUT, sink.send(Message::Close(None))).await;
            }
        },
        Sent::Closed => {}
        Sent::Stalled => ws::drop_stalled(&mut sink, &state.metrics, "ingest").await,
    }
}
