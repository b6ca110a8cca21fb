//! swarmloc — positions a UAV swarm from the signal strength of its radio links when GPS fails.
//!
//! The crate is layered; imports point downward only:
//!
//! ```text
//!   cli ──────────────┐            (clap commands: serve, demo, simulate, evaluate, ...)
//!   server ── storage │            (axum HTTP/WebSocket transport; SQLite through one interface)
//!      │              │
//!   eval ─────────────┤            (replay a trace through the engine, score against truth)
//!      │              │
//!   engine            │            (per-UAV / per-link filter state, causal streaming API)
//!      │              │
//!   trace             │            (CSV trace I/O with file/line/column errors, simulator)
//!      │              │
//!   estimation ───────┘            (pure math: channel, EKFs, multilateration, Allan; no I/O)
//!   model                          (plain data records shared by every layer)
//! ```
//!
//! See `ARCHITECTURE.md` for the data path of a report through the server.

pub mod cli;
pub mod config;
pub mod engine;
pub mod estimation;
pub mod eval;
pub mod ingest;
pub mod metrics;
pub mod model;
pub mod server;
pub mod storage;
pub mod telemetry;
pub mod trace;
