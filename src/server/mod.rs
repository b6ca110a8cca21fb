//! The ground-station server: axum HTTP + WebSocket transport over the engine and storage.
//! (Skeleton: to be written.)

pub mod auth;
pub mod metrics;
pub mod openapi;
pub mod web;
