//! The ground-station server: axum HTTP + WebSocket transport over the engine and storage.
//!
//! Data path of a report: `ingest.rs` / `ingest_ws.rs` parse and `validate.rs` checks the whole
//! batch → the group-commit writer (`storage::writer`) commits it, and only then is it
//! acknowledged → the committed batch goes to `pipeline.rs`, whose shard threads run it through
//! the per-source watermarks and fix grid (`crate::engine::schedule`) into the engine → fixes are stored (same
//! writer) and broadcast (`live.rs`).
//!
//! [`run`] serves on a given listener until a shutdown future completes (tests bind
//! `127.0.0.1:0`); [`serve`] binds the configured address and stops on Ctrl-C or SIGTERM.
//! Connections are served by `http.rs` (header-read and idle timeouts, a connection cap);
//! every WebSocket send is bounded by `ws.rs` (write timeout, shutdown grace), so shutdown
//! completes in under 5 s whatever the clients do.
//! Shutdown order: stop accepting and close WebSockets (1001), finish in-flight requests, commit
//! everything queued, flush the engine's window and store the last fixes, checkpoint the WAL.

pub mod auth;
pub(crate) mod cluster;
pub(crate) mod error;
pub(crate) mod guard;
pub(crate) mod http;
pub(crate) mod ingest;
pub mod ingest_ws;
pub(crate) mod live;
pub mod mavlink;
pub(crate) mod mavlink_in;
pub mod mqtt;
pub mod openapi;
pub(crate) mod pipeline;
pub(crate) mod read;
mod tasks;
mod utc;
pub mod web;
pub(crate) mod ws;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, bail};
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request};
use axum::http::StatusCode;
use axum::middleware::from_fn_with_state;
use axum::routing::{get, post, put};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower_http::trace::{DefaultOnFailure, TraceLayer};

use self::live::LiveHub;
use self::pipeline::{Pipeline, PipelineConfig, PipelineStats};
use crate::engine::EngineConfig;
use crate::engine::schedule::ScheduleConfig;
use crate::ingest::Ingest;
use crate::ingest::registry::Registry;
use crate::metrics::{self, Metrics};
use crate::model::{NodeSpec, Origin};
use crate::storage::writer::Writer;
use crate::storage::{NodeRecord, Store, SyncMode, WriterHandle};

/// Everything the server is configured with (from `swarmloc serve`'s options).
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Address to listen on (`serve` only; `run` takes a listener).
    pub bind: SocketAddr,
    /// The database: a SQLite file or a PostgreSQL URL (created or migrated at start-up).
    pub db: crate::storage::DbLocation,
    pub engine: EngineConfig,
    pub auth: auth::Auth,
    /// Allow a non-loopback bind without tokens.
    pub insecure: bool,
    /// WGS84 origin of the ENU frame: fixes then also carry lat/lon/alt.
    pub origin: Option<Origin>,
    pub sync: SyncMode,
    /// Engine worker threads (UAVs are sharded over them).
    pub shards: usize,
    /// When inputs are applied and fixes are due (`crate::engine::schedule`).
    pub schedule: ScheduleConfig,
    /// Raw rows older than this (s) are deleted; 0 keeps them forever.
    pub retention_s: f64,
    /// Fixes older than this (s) are deleted; 0 (the default) keeps them forever. At least
    /// `resume_s` when set.
    pub fix_retention_s: f64,
    /// Seconds of stored inputs replayed into fresh filters at start-up.
    pub resume_s: f64,
    /// A UAV without data for this long (s) stops counting against `max_uavs` and its filter is
    /// evicted (it starts afresh when it returns). At least `resume_s`.
    pub uav_idle_s: f64,
    /// UAVs live at once (data within `uav_idle_s`); a batch naming one more is refused with
    /// 429 `too_many_uavs`. 0: no cap.
    pub max_uavs: usize,
    pub max_body_bytes: usize,
    pub max_ws_message_bytes: usize,
    /// Reject data more than this far (s) ahead of the server clock.
    pub future_margin_s: f64,
    /// Reject data older than this (s).
    pub max_age_s: f64,
    /// Reject positions (node declarations, moving-node positions, GPS) farther than this (m)
    /// from the site's centre: (0, 0, 0) with an `origin`, else the fixed nodes' median.
    pub site_radius_m: f64,
    pub request_timeout_s: f64,
    /// A client must send a whole request head within this (s), from the connection's opening or
    /// the end of the previous answer (`http.rs`).
    pub header_read_timeout_s: f64,
    /// A keep-alive connection idle this long (s) is closed.
    pub idle_timeout_s: f64,
    /// HTTP connections open at once; one more is answered 503 and closed.
    pub max_connections: usize,
    /// Time a WebSocket client has to take one frame (a live fix, an ack) before it is dropped
    /// with close 1008 (`ws.rs`).
    pub ws_write_timeout_s: f64,
    /// `/healthz` is 503 when a commit has been in progress longer than this (s).
    pub commit_overdue_s: f64,
    /// Cap on the database size (bytes; 0 = none): writes beyond it are refused like on a full
    /// disk (503 with `Retry-After`).
    pub max_db_bytes: u64,
    /// Live fixes buffered per client before it is told it lagged.
    pub live_buffer: usize,
    /// MQTT ingestion (`--mqtt`), off when `None`.
    pub mqtt: Option<mqtt::MqttConfig>,
    /// MAVLink out (`--mavlink-out`), off when `None`; needs `origin`.
    pub mavlink: Option<mavlink::MavlinkConfig>,
    /// MAVLink in (`--mavlink-in udpin:ADDR:PORT`), off when `None`; needs `origin`.
    pub mavlink_in: Option<SocketAddr>,
    /// Without tokens, further `Host` names served besides localhost and this server's
    /// addresses (`guard.rs`; `*` = any).
    pub allowed_hosts: Vec<String>,
    /// Without tokens, web origins besides the server's own that may post and open WebSockets
    /// (`guard.rs`; `*` = any).
    pub allowed_origins: Vec<String>,
    /// Cluster mode (`--nats`): front end, worker or both over NATS JetStream; `None`: the
    /// single process.
    pub cluster: Option<crate::cluster::ClusterConfig>,
    /// Tests only: the resume of the engine waits for this before it starts, so that a test
    /// can see the server while it is starting. `None` in every real configuration.
    #[doc(hidden)]
    pub resume_gate: Option<Arc<tokio::sync::Notify>>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            bind: SocketAddr::from(([127, 0, 0, 1], 8080)),
            db: PathBuf::from("./swarmloc.db").into(),
            engine: EngineConfig::default(),
            auth: auth::Auth::disabled(),
            insecure: false,
            origin: None,
            sync: SyncMode::Full,
            shards: std::thread::available_parallelism().map_or(2, |n| n.get()),
            schedule: ScheduleConfig::default(),
            retention_s: 7.0 * 86_400.0,
            fix_retention_s: 0.0,
            resume_s: 30.0,
            uav_idle_s: DEFAULT_UAV_IDLE_S,
            max_uavs: DEFAULT_MAX_UAVS,
            max_body_bytes: 4 << 20,
            max_ws_message_bytes: 4 << 20,
            future_margin_s: 5.0,
            max_age_s: 3600.0,
            site_radius_m: crate::ingest::validate::DEFAULT_SITE_RADIUS_M,
            request_timeout_s: 30.0,
            ws_write_timeout_s: 10.0,
            header_read_timeout_s: 10.0,
            idle_timeout_s: 60.0,
            max_connections: 512,
            commit_overdue_s: 10.0,
            max_db_bytes: 0,
            live_buffer: 1024,
            mqtt: None,
            mavlink: None,
            mavlink_in: None,
            allowed_hosts: Vec::new(),
            allowed_origins: Vec::new(),
            cluster: None,
            resume_gate: None,
        }
    }
}

/// Shared state of every handler (cheap to clone).
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<ServerConfig>,
    pub store: Store,
    pub writer: WriterHandle,
    pub registry: Registry,
    /// The transport-neutral ingest service every ingest route submits to.
    pub ingest: Ingest,
    pub live: LiveHub,
    pub metrics: Metrics,
    pub auth: auth::Auth,
    pub engine_stats: Arc<PipelineStats>,
    /// UAV → MAVLink system id (`PUT /api/v1/uavs/{uav}`).
    pub sysids: mavlink::SysidMap,
    /// Cancelled when the server shuts down (closes WebSockets).
    pub cancel: CancellationToken,
    /// WebSocket tasks, awaited at shutdown.
    pub tracker: TaskTracker,
}

/// The routes of a cluster worker (`--role worker`): its health and metrics; the API is on the
/// front ends.
fn worker_app(state: AppState) -> Router {
    let metrics =
        metrics_router(state.metrics.clone()).route_layer(from_fn_with_state(state.auth.clone(), auth::require_read));
    Router::new().route("/healthz", get(read::healthz)).with_state(state).merge(metrics).fallback(worker_no_route)
}

async fn worker_no_route(uri: axum::http::Uri) -> axum::response::Response {
    not_found(format!(
        "no route {}: this instance is a cluster worker (--role worker), which serves /healthz and /metrics only; the API is on the front ends (--role frontend or all)",
        uri.path()
    ))
}

/// `404` with the JSON error shape.
fn not_found(error: String) -> axum::response::Response {
    use axum::response::IntoResponse;
    (StatusCode::NOT_FOUND, axum::Json(serde_json::json!({ "error": error, "details": [] }))).into_response()
}

/// The one router factory: every route with its auth middleware, plus web, OpenAPI and metrics.
pub fn app(state: AppState) -> Router {
    let a = state.auth.clone();
    let ingest = Router::new()
        .route("/api/v1/reports", post(ingest::post_reports))
        .route("/api/v1/imu", post(ingest::post_imu))
        .route("/api/v1/gps", post(ingest::post_gps))
        .route("/api/v1/nodes/{node}/positions", post(ingest::post_positions))
        .route("/api/v1/ingest", get(ingest_ws::handler))
        .route_layer(from_fn_with_state(a.clone(), auth::require_ingest));
    let read = Router::new()
        .route("/api/v1/nodes", get(read::nodes))
        .route("/api/v1/uavs", get(read::uavs))
        .route("/api/v1/uavs/{uav}/track", get(read::track))
        .route("/api/v1/live", get(live::handler))
        .route_layer(from_fn_with_state(a.clone(), auth::require_read));
    let admin = Router::new()
        .route("/api/v1/nodes/{node}", put(ingest::put_node))
        .route("/api/v1/uavs/{uav}", put(ingest::put_uav))
        .route_layer(from_fn_with_state(a.clone(), auth::require_admin));
    let a_metrics = a;
    let site_guard = Arc::new(guard::SiteGuard {
        enabled: !state.auth.enabled(),
        bound: Some(state.config.bind),
        allowed_hosts: guard::normalise_hosts(&state.config.allowed_hosts),
        allowed_origins: guard::normalise_origins(&state.config.allowed_origins),
    });
    let timeout = Duration::from_secs_f64(state.config.request_timeout_s);
    let api = Router::new()
        .merge(ingest)
        .merge(read)
        .merge(admin)
        .route("/healthz", get(read::healthz))
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(from_fn_with_state(timeout, request_timeout))
        .with_state(state.clone());
    // `/metrics` names nodes and rates: role `read`, like every read route (openapi::ROUTE_ROLES).
    let metrics = metrics_router(state.metrics.clone()).route_layer(from_fn_with_state(a_metrics, auth::require_read));
    api.merge(web::router())
        .merge(openapi::router(&openapi::DocConfig::of(&state.config)))
        .merge(metrics)
        .fallback(no_route)
        .method_not_allowed_fallback(wrong_method)
        .layer(from_fn_with_state(site_guard, guard::guard))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|req: &Request| {
                    let route = req.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str());
                    tracing::info_span!("http", method = %req.method(), route)
                })
                // A 5xx here is an answer the server chose (starting, shutting down, database
                // full, timeout), each logged where it is decided: a warning, not an error.
                .on_failure(DefaultOnFailure::new().level(tracing::Level::WARN)),
        )
}

/// `--request-timeout-s`: a request still running after it is answered `408`. A batch already
/// handed to the writer is not cut off by that (it commits all the same), so the answer says it
/// may have been stored and how to find out without storing it twice: retry with the same
/// batch id, which answers as the first time.
async fn request_timeout(
    axum::extract::State(limit): axum::extract::State<Duration>,
    req: Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(r) => r,
        Err(_) => {
            let body = serde_json::json!({
                "error": format!("the request took longer than --request-timeout-s ({} s)", limit.as_secs_f64()),
                "details": [{
                    "field": "batch_id",
                    "problem": "a batch may have been stored all the same: retry it with the same batch_id \
                                (or Idempotency-Key header) to get its answer without storing it twice",
                    "reason": "timeout",
                }],
            });
            (StatusCode::REQUEST_TIMEOUT, axum::Json(body)).into_response()
        }
    }
}

/// An unknown path: `404` with the JSON error shape, saying where the API is.
async fn no_route(method: axum::http::Method, uri: axum::http::Uri) -> axum::response::Response {
    not_found(format!(
        "no route {method} {}: the API is under /api/v1 (GET /api/v1/openapi.json lists every route; docs/API.md)",
        uri.path()
    ))
}

/// A known path with a method it does not take: `405` with the JSON error shape (axum keeps the
/// `Allow` header).
async fn wrong_method(method: axum::http::Method, uri: axum::http::Uri) -> axum::response::Response {
    use axum::response::IntoResponse;
    let body = serde_json::json!({
        "error": format!("{} does not take {method} (GET /api/v1/openapi.json lists its methods)", uri.path()),
        "details": [],
    });
    (StatusCode::METHOD_NOT_ALLOWED, axum::Json(body)).into_response()
}

#[utoipa::path(get, path = "/metrics", operation_id = "metrics", tag = "server",
    summary = "Prometheus metrics",
    responses((status = 200, description = "The text exposition format 0.0.4.", content_type = "text/plain; version=0.0.4", body = String)))]
pub(crate) async fn serve_metrics(
    axum::extract::State(m): axum::extract::State<Metrics>,
) -> impl axum::response::IntoResponse {
    ([(axum::http::header::CONTENT_TYPE, metrics::CONTENT_TYPE)], m.render())
}

/// `GET /metrics` (Prometheus text exposition of `crate::metrics`).
pub(crate) fn metrics_router(m: Metrics) -> Router {
    Router::new().route("/metrics", get(serve_metrics)).with_state(m)
}

/// The bind policy: without tokens, only loopback unless `insecure`.
pub fn check_bind(config: &ServerConfig, addr: SocketAddr) -> anyhow::Result<()> {
    auth::check_bind(addr, &config.auth, config.insecure)?;
    if config.insecure && !addr.ip().to_canonical().is_loopback() && !config.auth.enabled() {
        tracing::warn!(%addr, "serving without tokens on a non-loopback address (--insecure)");
    }
    Ok(())
}

fn check_config(c: &ServerConfig) -> anyhow::Result<()> {
    let pos = |v: f64| v.is_finite() && v > 0.0;
    if let Err(e) = c.schedule.validate() {
        bail!("--{e}");
    }
    for (name, v) in
        [("--future-margin-s", c.future_margin_s), ("--max-age-s", c.max_age_s), ("--site-radius-m", c.site_radius_m)]
    {
        if !pos(v) {
            bail!("{name} must be a positive number (got {v})");
        }
    }
    for (name, v) in
        [("--retention-s", c.retention_s), ("--fix-retention-s", c.fix_retention_s), ("--resume-s", c.resume_s)]
    {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} must be a finite number ≥ 0 (got {v})");
        }
    }
    if c.fix_retention_s > 0.0 && c.fix_retention_s < c.resume_s {
        bail!(
            "--fix-retention-s must be 0 (keep) or at least --resume-s ({} s): a restart recomputes the fixes of the inputs it replays (got {})",
            c.resume_s,
            c.fix_retention_s
        );
    }
    if !(c.uav_idle_s.is_finite() && c.uav_idle_s >= c.resume_s && c.uav_idle_s > 0.0) {
        bail!(
            "--uav-idle-s must be a positive number of seconds, at least --resume-s ({} s): a UAV evicted sooner would lose the inputs a restart replays (got {})",
            c.resume_s,
            c.uav_idle_s
        );
    }
    if !pos(c.request_timeout_s) {
        bail!("--request-timeout-s must be positive (got {})", c.request_timeout_s);
    }
    if !pos(c.commit_overdue_s) {
        bail!("--commit-overdue-s must be positive (got {})", c.commit_overdue_s);
    }
    for (name, v) in [("--header-read-timeout-s", c.header_read_timeout_s), ("--idle-timeout-s", c.idle_timeout_s)] {
        if !pos(v) {
            bail!("{name} must be a positive number (got {v})");
        }
    }
    if c.max_connections == 0 {
        bail!("--max-connections must be at least 1");
    }
    if !pos(c.ws_write_timeout_s) {
        bail!("--ws-write-timeout-s must be positive (got {})", c.ws_write_timeout_s);
    }
    if c.max_body_bytes == 0 || c.max_ws_message_bytes == 0 {
        bail!("--max-body-bytes and --max-ws-message-bytes must be positive");
    }
    Ok(())
}

pub use crate::ingest::{DEFAULT_MAX_UAVS, DEFAULT_UAV_IDLE_S};

/// Time in-flight HTTP requests get to finish once shutdown has begun.
pub const HTTP_DRAIN: Duration = Duration::from_secs(3);

/// Serve on `listener` until `shutdown` completes, then shut down gracefully (in under 5 s
/// whatever the clients do: `HTTP_DRAIN` for requests, `ws::SHUTDOWN_GRACE` for WebSockets).
pub async fn run(
    config: ServerConfig,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let addr = listener.local_addr().context("reading the listener's address")?;
    if config.mavlink.is_some() && config.origin.is_none() {
        anyhow::bail!(
            "--mavlink-out needs --origin lat,lon,alt: GPS_INPUT carries latitude and longitude, and the fixes are in local metres"
        );
    }
    if config.mavlink_in.is_some() && config.origin.is_none() {
        anyhow::bail!(
            "--mavlink-in needs --origin lat,lon,alt: a vehicle's altitude above mean sea level is taken relative to it"
        );
    }
    let mut config = config;
    // The address actually bound (the `Host` guard accepts it).
    config.bind = addr;
    check_bind(&config, addr)?;
    check_config(&config)?;
    let cluster = match &config.cluster {
        None => None,
        Some(c) => {
            if !matches!(config.db, crate::storage::DbLocation::Postgres(_)) {
                bail!("--nats needs --db postgres://…: every instance of a cluster shares one PostgreSQL database");
            }
            Some(crate::cluster::Cluster::connect(c.clone()).await?)
        }
    };
    let role = cluster.as_ref().map(|c| c.config.role);
    let store = Store::open_at(&config.db, config.sync)
        .await
        .with_context(|| format!("opening database {}", config.db))?
        .with_max_bytes(config.max_db_bytes)
        .await?;
    let metrics = Metrics::default();
    let (committed_tx, committed_rx) = mpsc::channel(64);
    let (writer, writer_handle, sink) = Writer::connect(&store, 4096, committed_tx).await?;
    let writer_stop = CancellationToken::new();
    let writer_task = tokio::spawn(writer.run(writer_stop.clone()));
    tokio::spawn(crate::storage::writer::checkpoint(store.clone(), writer_stop.clone()));

    let records = store.nodes().await?;
    // A node stored outside the site (before `--site-radius-m` existed, or with a larger one)
    // would poison every fix that uses it: the engine gets it without a position (its reports
    // are not used) until it is declared again.
    let site = crate::ingest::validate::Site::new(
        config.site_radius_m,
        config.origin.is_some(),
        records.iter().filter_map(|r| r.spec().pos),
    );
    let specs: Vec<NodeSpec> = records
        .iter()
        .map(NodeRecord::spec)
        .map(|mut s| {
            if s.pos.is_some_and(|p| !site.contains(p)) {
                tracing::warn!(node = %s.node, "stored node position outside the site (--site-radius-m); its reports are not used until it is declared again");
                s.pos = None;
            }
            s
        })
        .collect();
    let registry = Registry::new(records);
    for (node, t, pos) in store.latest_node_positions().await? {
        registry.moved(&node, t, pos);
    }
    let mut live = LiveHub::new(config.live_buffer, config.origin);
    for f in store.latest_fixes().await? {
        live.publish(&f);
    }
    if let Some(c) = cluster.as_ref().filter(|c| c.config.role.runs_engine()) {
        // This instance's fixes go to every front end of the cluster.
        let (tx, rx) = mpsc::unbounded_channel();
        live = live.with_tap(tx);
        tokio::spawn(cluster::publish_fixes(c.clone(), rx));
    }
    // The nodes' median moves when nodes are declared again: past start-up the engine's own
    // guard keeps to what cannot move (the origin's site, or the absolute bound).
    let engine_site = if site.from_origin { site } else { crate::ingest::validate::Site { center: None, ..site } };
    let pcfg = PipelineConfig {
        engine: config.engine.clone(),
        shards: config.shards.max(1),
        schedule: config.schedule,
        site: engine_site,
        uav_idle_s: config.uav_idle_s,
    };
    let sysids = mavlink::SysidMap::new(store.uav_mavlink().await?);

    let cancel = CancellationToken::new();
    let tracker = TaskTracker::new();
    // The server listens at once; until the engine has replayed the last `resume_s` of stored
    // inputs, `/healthz` says "starting" and ingestion is refused with 503 (a batch stored then
    // would reach the engine twice: in the replay and from the writer). MQTT and MAVLink in
    // start once it is done. Then committed batches flow to the engine.
    let ready = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ready_tx, ready_rx) = tokio::sync::watch::channel(false);
    let mut worker_task = None;
    let (engine_stats, dispatcher) = if let Some(c) = &cluster {
        // Cluster mode: batches go to the stream, the workers' partitions run the engine.
        if c.config.role.runs_engine() {
            let ctx = Arc::new(cluster::WorkerCtx {
                store: store.clone(),
                pipeline: PipelineConfig { shards: 1, ..pcfg },
                live: live.clone(),
                metrics: metrics.clone(),
                resume_s: config.resume_s,
            });
            worker_task = Some(tokio::spawn(cluster::run_worker(c.clone(), ctx, cancel.clone())));
        }
        if c.config.role.serves_api() {
            tokio::spawn(cluster::follow_nodes(c.clone(), registry.clone(), cancel.clone()));
            tokio::spawn(cluster::relay_fixes(c.clone(), live.clone(), cancel.clone()));
        }
        ready.store(true, std::sync::atomic::Ordering::Release);
        let _ = ready_tx.send(true);
        // This instance's own writer commits node declarations and UAV settings only; the
        // workers apply them from the stream.
        let mut committed = committed_rx;
        drop(sink);
        let drain = tokio::spawn(async move {
            while committed.recv().await.is_some() {}
            Ok(())
        });
        (Arc::new(PipelineStats::default()), drain)
    } else {
        let pipeline =
            Pipeline::start(&pcfg, &specs, sink, live.clone(), metrics.clone()).context("starting the engine")?;
        let engine_stats = pipeline.stats.clone();
        let dispatcher = {
            let (store, metrics, ready, cancel) = (store.clone(), metrics.clone(), ready.clone(), cancel.clone());
            let (resume_s, gate) = (config.resume_s, config.resume_gate.clone());
            tokio::spawn(async move {
                let started = std::time::Instant::now();
                let resumed = tokio::select! {
                    r = async {
                        if let Some(g) = gate {
                            g.notified().await;
                        }
                        tasks::resume(&store, resume_s, &metrics, &pipeline, |_| true).await
                    } => Some(r),
                    _ = cancel.cancelled() => None,
                };
                let result = match resumed {
                    Some(Err(e)) => {
                        tracing::error!(error = %format!("{e:#}"), "resuming the engine failed; stopping");
                        cancel.cancel();
                        Err(e)
                    }
                    Some(Ok(())) => {
                        ready.store(true, std::sync::atomic::Ordering::Release);
                        let _ = ready_tx.send(true);
                        tracing::info!(seconds = started.elapsed().as_secs_f64(), "engine resumed; ingestion open");
                        Ok(())
                    }
                    None => Ok(()),
                };
                tasks::dispatch(committed_rx, pipeline, metrics).await;
                result
            })
        };
        (engine_stats, dispatcher)
    };
    // Retention: by the instances that write inputs (a cluster's workers).
    let maint = role.is_none_or(crate::cluster::Role::runs_engine).then(|| {
        tokio::spawn(tasks::maintenance(
            writer_handle.clone(),
            store.clone(),
            metrics.clone(),
            config.retention_s,
            config.fix_retention_s,
            cancel.clone(),
        ))
    });
    let auth = config.auth.clone();
    let ingest =
        Ingest::new(writer_handle.clone(), registry.clone(), metrics.clone(), config.future_margin_s, config.max_age_s)
            .with_site(config.site_radius_m, config.origin.is_some())
            .with_uav_cap(config.max_uavs, config.uav_idle_s)
            .with_ready(ready);
    let ingest = match &cluster {
        Some(c) => ingest.with_bus(crate::cluster::Bus::new(c.clone())),
        None => ingest,
    };
    let state = AppState {
        config: Arc::new(config),
        store: store.clone(),
        writer: writer_handle,
        registry,
        ingest,
        live,
        metrics,
        auth,
        engine_stats,
        sysids,
        cancel: cancel.clone(),
        tracker: tracker.clone(),
    };
    let mqtt_task = state.config.mqtt.clone().map(|m| {
        let (ingest, live, cancel, ready) =
            (state.ingest.clone(), state.live.clone(), cancel.clone(), ready_rx.clone());
        tokio::spawn(async move {
            if once_ready(ready, &cancel).await {
                mqtt::run(m, ingest, live, cancel).await;
            }
        })
    });
    let mavlink_task = state.config.mavlink.clone().map(|m| {
        tokio::spawn(mavlink::run(m, state.live.clone(), state.sysids.clone(), state.metrics.clone(), cancel.clone()))
    });
    let mavlink_in_task = match (state.config.mavlink_in, state.config.origin) {
        (Some(a), Some(o)) => {
            let (ingest, sysids, metrics, cancel) =
                (state.ingest.clone(), state.sysids.clone(), state.metrics.clone(), cancel.clone());
            let ready = ready_rx.clone();
            Some(tokio::spawn(async move {
                if once_ready(ready, &cancel).await {
                    mavlink_in::run(a, ingest, sysids, o, metrics, cancel).await;
                }
            }))
        }
        _ => None,
    };
    tracing::info!(%addr, db = %state.config.db, role = role.map_or("single", crate::cluster::Role::name), "swarmloc server listening");
    let c = cancel.clone();
    tokio::spawn(async move {
        shutdown.await;
        c.cancel();
    });
    let limits = http::HttpLimits {
        header_read_timeout: Duration::from_secs_f64(state.config.header_read_timeout_s),
        idle_timeout: Duration::from_secs_f64(state.config.idle_timeout_s),
        max_connections: state.config.max_connections,
    };
    // Returns once `cancel` is cancelled and the connections have drained (at most `HTTP_DRAIN`).
    let router =
        if role == Some(crate::cluster::Role::Worker) { worker_app(state.clone()) } else { app(state.clone()) };
    http::serve(listener, router, limits, state.metrics.clone(), cancel.clone(), HTTP_DRAIN).await;
    cancel.cancel();
    tracker.close();
    tracker.wait().await;
    if let Some(t) = mqtt_task {
        let _ = t.await;
    }
    if let Some(t) = mavlink_task {
        let _ = t.await;
    }
    if let Some(t) = mavlink_in_task {
        let _ = t.await;
    }
    if let Some(t) = maint {
        let _ = t.await;
    }
    if let Some(t) = worker_task {
        let _ = t.await;
    }
    drop(state);
    writer_stop.cancel();
    let _ = writer_task.await;
    let resumed = dispatcher.await;
    store.close().await;
    tracing::info!("swarmloc server stopped");
    match resumed {
        Ok(r) => r.context("resuming the engine from stored inputs"),
        Err(e) => Err(anyhow::anyhow!("the engine's dispatcher failed: {e}")),
    }
}

/// Wait until the server is ready (the engine resumed); false if it is cancelled first.
async fn once_ready(mut ready: tokio::sync::watch::Receiver<bool>, cancel: &CancellationToken) -> bool {
    tokio::select! {
        r = ready.wait_for(|r| *r) => r.is_ok(),
        _ = cancel.cancelled() => false,
    }
}

/// Bind `config.bind` and [`run`] until Ctrl-C or SIGTERM.
pub async fn serve(config: ServerConfig) -> anyhow::Result<()> {
    check_bind(&config, config.bind)?;
    let listener = tokio::net::TcpListener::bind(config.bind)
        .await
        .with_context(|| format!("cannot listen on {} (--bind / SWARMLOC_BIND)", config.bind))?;
    run(config, listener, shutdown_signal()).await
}

async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    tracing::info!("shutdown requested");
}
