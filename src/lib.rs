//! swarmloc — positions a UAV swarm from the signal strength of its radio links when GPS fails.
//!
//! The crate is layered; imports point downward only:
//!
//! ```text
//!   cli ──────────────┐            (clap commands: serve, demo, simulate, evaluate, ...)
//!   server            │            (the edges: axum HTTP/WebSocket, MQTT; engine shards, live hub)
//!      │              │
//!   ingest ── storage │            (submit → accepted | rejection; SQLite or PostgreSQL through one interface)
//!   cluster           │            (cluster mode: the ingest stream, leases and buckets on NATS JetStream)
//!   metrics           │            (counters, per-node statistics, Prometheus text)
//!      │              │
//!   eval ─────────────┤            (replay a trace through the engine, score against truth)
//!      │              │
//!   engine            │            (per-UAV / per-link filter state, causal streaming API, and
//!      │              │             the one scheduler: watermarks and the fix grid)
//!      │              │
//!   trace             │            (CSV trace I/O with file/line/column errors, simulator)
//!      │              │
//!   estimation ───────┘            (pure math: channel, EKFs, multilateration, Allan; no I/O)
//!   model                          (plain data records shared by every layer)
//! ```
//!
//! README.md "Architecture" draws the data path of a report through the server and says how to
//! add a range filter or a transport.

pub mod cli;
pub mod cluster;
pub(crate) mod config;
pub mod engine;
pub mod estimation;
pub mod eval;
#[doc(hidden)]
pub mod fuzzing;
pub(crate) mod ingest;
pub(crate) mod metrics;
pub mod model;
pub mod server;
pub mod storage;
pub(crate) mod telemetry;
pub mod trace;
