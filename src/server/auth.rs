//! Tokens, roles, per-token rate limits and the bind policy.
//! (Skeleton: the interface the router relies on; the real checks are to be written.)

use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::Response;

/// What a token may do. `Admin` may do everything, `Ingest` may also read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    Read,
    Ingest,
    Admin,
}

/// The configured tokens and rate limits, shared by every request (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct Auth {}

impl Auth {
    /// No tokens configured: every request is allowed (the server then binds loopback only).
    pub fn disabled() -> Self {
        Self {}
    }

    /// Whether any token is configured.
    pub fn enabled(&self) -> bool {
        false
    }
}

/// Middleware: the request needs a token of at least [`Role::Read`].
pub async fn require_read(State(_auth): State<Auth>, req: Request, next: Next) -> Response {
    next.run(req).await
}

/// Middleware: the request needs a token of at least [`Role::Ingest`].
pub async fn require_ingest(State(_auth): State<Auth>, req: Request, next: Next) -> Response {
    next.run(req).await
}

/// Middleware: the request needs a token of [`Role::Admin`].
pub async fn require_admin(State(_auth): State<Auth>, req: Request, next: Next) -> Response {
    next.run(req).await
}
