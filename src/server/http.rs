//! Serving HTTP/1.1 connections with bounds a hostile or broken client cannot lift (issue 9
//! item 7): a header-read timeout, an idle keep-alive timeout and a connection cap.
//!
//! - `--header-read-timeout-s` (10 s): a client must send a whole request head within it (hyper's
//!   `header_read_timeout`), or the connection is closed. A slow-loris client that sends a header
//!   line now and then is closed after it.
//! - `--idle-timeout-s` (60 s): a keep-alive connection with no request in flight and no byte
//!   either way for that long is closed (hyper also starts the header-read timer while it waits
//!   for the next request, so an idle connection is in fact closed after the shorter of the two).
//! - `--max-connections` (512): connections open at once. One more is answered
//!   `503 Service Unavailable` with `Retry-After: 1`, a short JSON body and `Connection: close`
//!   (after the start of its request is read; 1.5 s in all, by at most [`MAX_REFUSING`] tasks,
//!   beyond which it is closed at once), and counted in `swarmloc_http_connections_refused_total`. An upgraded WebSocket keeps its place
//!   until it closes ([`ConnSlot`]).
//!
//! A failed `accept` (out of file descriptors) is logged and retried after 50 ms instead of
//! spinning. At shutdown the listener is closed, every connection is asked to finish its request
//! in flight and close, and connections still open after `HTTP_DRAIN` are dropped.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::pin::pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::ConnectInfo;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::Service;

use crate::metrics::Metrics;

/// One connection's place under `--max-connections`, in the request extensions: a WebSocket
/// handler moves it into its task, so an upgraded connection keeps its place until it closes.
#[derive(Debug, Clone)]
pub struct ConnSlot(#[allow(dead_code)] Arc<OwnedSemaphorePermit>);

/// Most refusals (the `503` of a connection over the cap) being written at once.
pub(crate) const MAX_REFUSING: usize = 64;

/// The connection bounds (from `serve`'s options).
#[derive(Debug, Clone, Copy)]
pub(crate) struct HttpLimits {
    pub header_read_timeout: Duration,
    pub idle_timeout: Duration,
    pub max_connections: usize,
}

const REFUSAL_BODY: &str = r#"{"error":"too many connections: the server's connection limit (--max-connections) is reached; retry shortly","details":[]}"#;

/// Serve `router` on `listener` until `stop` is cancelled, then drain for at most `drain`.
pub(crate) async fn serve(
    listener: TcpListener,
    router: Router,
    limits: HttpLimits,
    metrics: Metrics,
    stop: CancellationToken,
    drain: Duration,
) {
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let refusing = Arc::new(Semaphore::new(MAX_REFUSING));
    let conns = TaskTracker::new();
    let conn_stop = CancellationToken::new();
    loop {
        let accepted = tokio::select! {
            _ = stop.cancelled() => break,
            a = listener.accept() => a,
        };
        let (stream, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                // EMFILE/ENFILE and the like: wait a little rather than spin on the error.
                tracing::warn!(error = %e, "accepting a connection failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let _ = stream.set_nodelay(true);
        match slots.clone().try_acquire_owned() {
            Ok(permit) => {
                let router = router.clone();
                let stop = conn_stop.clone();
                conns.spawn(connection(stream, peer, router, limits, stop, ConnSlot(Arc::new(permit))));
            }
            Err(_) => {
                metrics.http_connection_refused();
                if let Ok(p) = refusing.clone().try_acquire_owned() {
                    tokio::spawn(async move {
                        refuse(stream).await;
                        drop(p);
                    });
                } // else: dropped at once (closed)
            }
        }
    }
    drop(listener);
    conn_stop.cancel();
    conns.close();
    if tokio::time::timeout(drain, conns.wait()).await.is_err() {
        tracing::warn!("some HTTP connections did not finish within {drain:?} of shutdown; closing them");
    }
}

async fn refuse(mut stream: TcpStream) {
    let answer = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{REFUSAL_BODY}",
        REFUSAL_BODY.len()
    );
    // Take the start of the request first, so that the client reads the 503 as the answer to it
    // (an answer before the request is sent is a protocol error to most clients).
    let mut head = [0u8; 4096];
    let _ = tokio::time::timeout(Duration::from_millis(500), stream.read(&mut head)).await;
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        stream.write_all(answer.as_bytes()).await?;
        stream.shutdown().await
    })
    .await;
}

/// Activity of one connection: requests in flight and the time of the last byte either way.
#[derive(Debug)]
struct Activity {
    in_flight: AtomicUsize,
    last_ms: AtomicU64,
    start: Instant,
}

impl Activity {
    fn touch(&self) {
        self.last_ms.store(self.start.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    fn idle_for(&self) -> Duration {
        let last = self.last_ms.load(Ordering::Relaxed);
        Duration::from_millis((self.start.elapsed().as_millis() as u64).saturating_sub(last))
    }
}

async fn connection(
    stream: TcpStream,
    peer: SocketAddr,
    router: Router,
    limits: HttpLimits,
    stop: CancellationToken,
    slot: ConnSlot,
) {
    let activity =
        Arc::new(Activity { in_flight: AtomicUsize::new(0), last_ms: AtomicU64::new(0), start: Instant::now() });
    let io = TokioIo::new(Watched { inner: stream, activity: activity.clone() });
    let a = activity.clone();
    let svc = hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
        req.extensions_mut().insert(ConnectInfo(peer));
        req.extensions_mut().insert(slot.clone());
        let mut router = router.clone();
        let a = a.clone();
        a.in_flight.fetch_add(1, Ordering::Relaxed);
        async move {
            let r: Result<_, Infallible> = router.call(req).await;
            a.in_flight.fetch_sub(1, Ordering::Relaxed);
            a.touch();
            r
        }
    });
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder.timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout).keep_alive(true);
    let mut conn = pin!(builder.serve_connection(io, svc).with_upgrades());
    let idle = async {
        loop {
            tokio::time::sleep(limits.idle_timeout / 4).await;
            if activity.in_flight.load(Ordering::Relaxed) == 0 && activity.idle_for() >= limits.idle_timeout {
                return;
            }
        }
    };
    let mut idle = pin!(idle);
    tokio::select! {
        r = conn.as_mut() => { log_end(r); return; }
        _ = stop.cancelled() => {}
        _ = idle.as_mut() => tracing::debug!(%peer, "closing an idle keep-alive connection"),
    }
    // Finish the request in flight (if any), then close.
    conn.as_mut().graceful_shutdown();
    log_end(conn.await);
}

fn log_end(r: Result<(), hyper::Error>) {
    if let Err(e) = r {
        tracing::debug!(error = %e, "HTTP connection ended with an error");
    }
}

/// A stream that notes the time of every read and write.
struct Watched {
    inner: TcpStream,
    activity: Arc<Activity>,
}

impl tokio::io::AsyncRead for Watched {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = std::pin::Pin::new(&mut self.inner).poll_read(cx, buf);
        if buf.filled().len() > before {
            self.activity.touch();
        }
        r
    }
}

impl tokio::io::AsyncWrite for Watched {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let r = std::pin::Pin::new(&mut self.inner).poll_write(cx, buf);
        if matches!(r, std::task::Poll::Ready(Ok(n)) if n > 0) {
            self.activity.touch();
        }
        r
    }

    fn poll_write_vectored(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let r = std::pin::Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        if matches!(r, std::task::Poll::Ready(Ok(n)) if n > 0) {
            self.activity.touch();
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
