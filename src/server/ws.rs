//! Sending on a server WebSocket (live stream and ingest acks) without ever blocking on a client
//! that does not read (issue 9 item 2).
//!
//! Every send has a write timeout (`--ws-write-timeout-s`): a client that has not taken a frame
//! within it is dropped — a close 1008 (policy violation) is attempted for [`CLOSE_TIMEOUT`], then
//! the socket is closed whatever happens — and counted in
//! `swarmloc_ws_clients_dropped_total{endpoint}`. At shutdown a send in progress gets at most
//! [`SHUTDOWN_GRACE`] more, so a stalled client never holds up the server's stop.

use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::SinkExt;
use futures_util::stream::SplitSink;
use tokio_util::sync::CancellationToken;

/// Time a WebSocket task may still spend on its client once shutdown has begun, per phase (the
/// send in progress, then the remaining acks of the ingest socket).
pub(crate) const SHUTDOWN_GRACE: Duration = Duration::from_millis(1500);

/// Time given to a close frame.
pub(crate) const CLOSE_TIMEOUT: Duration = Duration::from_millis(500);

/// The sink half of a server WebSocket.
pub(crate) type Sink = SplitSink<WebSocket, Message>;

/// How a send ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Sent {
    Ok,
    /// The connection is gone (the client closed it, or a write failed).
    Closed,
    /// The client did not take the frame within the write timeout, or within
    /// [`SHUTDOWN_GRACE`] after shutdown began: drop it.
    Stalled,
}

/// Send `msg` within `write_timeout`, and within [`SHUTDOWN_GRACE`] of `cancel` if it is
/// cancelled meanwhile.
pub(crate) async fn send(sink: &mut Sink, msg: Message, write_timeout: Duration, cancel: &CancellationToken) -> Sent {
    let grace_over = async {
        cancel.cancelled().await;
        tokio::time::sleep(SHUTDOWN_GRACE).await;
    };
    tokio::select! {
        r = tokio::time::timeout(write_timeout, sink.send(msg)) => match r {
            Ok(Ok(())) => Sent::Ok,
            Ok(Err(_)) => Sent::Closed,
            Err(_) => Sent::Stalled,
        },
        _ = grace_over => Sent::Stalled,
    }
}

/// Send a close frame (`code`, `reason`), giving up after [`CLOSE_TIMEOUT`].
pub(crate) async fn close(sink: &mut Sink, code: u16, reason: &'static str) {
    let frame = CloseFrame { code, reason: reason.into() };
    let _ = tokio::time::timeout(CLOSE_TIMEOUT, sink.send(Message::Close(Some(frame)))).await;
}

/// Drop a client that does not read: a close 1008 is attempted (the caller then drops the socket).
pub(crate) async fn drop_stalled(sink: &mut Sink, metrics: &crate::metrics::Metrics, endpoint: &'static str) {
    metrics.ws_client_dropped(endpoint);
    tracing::info!(endpoint, "dropping a WebSocket client that does not read (write timeout)");
    close(sink, 1008, "client does not read; write timeout").await;
}

/// The close code and reason for a frame that could not be read: 1009 when over the size limit,
/// 1007 for invalid UTF-8 in a text frame, 1002 (protocol error) otherwise.
pub(crate) fn close_for_read_error(e: &axum::Error) -> (u16, &'static str) {
    let text = e.to_string();
    if text.contains("too long") || text.contains("too big") {
        (1009, "frame or message larger than the server's limit")
    } else if text.contains("UTF-8") {
        (1007, "a text frame is not valid UTF-8")
    } else {
        (1002, "unreadable frame")
    }
}
