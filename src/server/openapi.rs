//! The OpenAPI 3.0 document of the API of `docs/API.md` (issue 5; no `docs/METHOD.md` equations here),
//! built with `serde_json::json!`, served at `/api/v1/openapi.json`, with a self-contained viewer
//! page at `/api/v1/docs` (no downloads). [`ROUTES`] lists every route of the server so the
//! integration tests can check the router against the document; [`ROUTE_ROLES`] says which role
//! each needs where tokens are configured.

mod paths;
mod schemas;

use axum::Router;
use axum::http::header;
use axum::response::{Html, IntoResponse};
use axum::routing::get;
use serde_json::{Value, json};

use crate::server::auth::Role;

/// Every route of the server as `(method, path)`, paths in OpenAPI (and axum 0.8) `{param}` form.
/// `GET /api/v1/live` and `GET /api/v1/ingest` are WebSocket upgrades.
pub const ROUTES: &[(&str, &str)] = &[
    ("POST", "/api/v1/reports"),
    ("POST", "/api/v1/imu"),
    ("POST", "/api/v1/gps"),
    ("PUT", "/api/v1/nodes/{node}"),
    ("POST", "/api/v1/nodes/{node}/positions"),
    ("GET", "/api/v1/nodes"),
    ("GET", "/api/v1/uavs"),
    ("GET", "/api/v1/uavs/{uav}/track"),
    ("PUT", "/api/v1/uavs/{uav}"),
    ("GET", "/api/v1/live"),
    ("GET", "/api/v1/ingest"),
    ("GET", "/healthz"),
    ("GET", "/metrics"),
    ("GET", "/api/v1/openapi.json"),
    ("GET", "/api/v1/docs"),
    ("GET", "/"),
];

/// The role each route needs where tokens are configured (`None` = public), in [`ROUTES`] order.
/// Wire the routers with the matching `require_*` middleware of `server::auth`.
pub const ROUTE_ROLES: &[(&str, &str, Option<Role>)] = &[
    ("POST", "/api/v1/reports", Some(Role::Ingest)),
    ("POST", "/api/v1/imu", Some(Role::Ingest)),
    ("POST", "/api/v1/gps", Some(Role::Ingest)),
    ("PUT", "/api/v1/nodes/{node}", Some(Role::Admin)),
    ("POST", "/api/v1/nodes/{node}/positions", Some(Role::Ingest)),
    ("GET", "/api/v1/nodes", Some(Role::Read)),
    ("GET", "/api/v1/uavs", Some(Role::Read)),
    ("GET", "/api/v1/uavs/{uav}/track", Some(Role::Read)),
    ("PUT", "/api/v1/uavs/{uav}", Some(Role::Admin)),
    ("GET", "/api/v1/live", Some(Role::Read)),
    ("GET", "/api/v1/ingest", Some(Role::Ingest)),
    ("GET", "/healthz", None),
    ("GET", "/metrics", Some(Role::Read)),
    ("GET", "/api/v1/openapi.json", None),
    ("GET", "/api/v1/docs", None),
    ("GET", "/", None),
];

/// The OpenAPI 3.0.3 document of the whole API.
pub fn document() -> Value {
    json!({
        "openapi": "3.0.3",
        "info": {
            "title": "swarmloc",
            "version": env!("CARGO_PKG_VERSION"),
            "license": { "name": "MIT" },
            "description": "Ground-station server that positions a UAV swarm from the RSSI of its radio links when GPS \
                            fails. Reference nodes post what they hear; the server answers only after the batch is \
                            committed, estimates each UAV's position and streams fixes live. Times are Unix seconds; \
                            coordinates are metres in the local ENU frame of the node positions. Where tokens are \
                            configured, send `Authorization: Bearer <token>` (roles: read ⊂ ingest ⊂ admin).",
        },
        "servers": [{ "url": "/" }],
        "tags": [
            { "name": "reports", "description": "RSSI ingestion." }, { "name": "imu", "description": "IMU ingestion." },
            { "name": "nodes", "description": "Reference nodes." }, { "name": "uavs", "description": "Fixes and tracks." },
            { "name": "live", "description": "Live fixes (WebSocket)." }, { "name": "ingest", "description": "WebSocket ingestion." },
            { "name": "server", "description": "Health, metrics, documents and the web map." },
            { "name": "openapi.json", "description": "This document." }, { "name": "docs", "description": "The API page." },
        ],
        "paths": paths::paths(),
        "components": {
            "schemas": schemas::schemas(),
            "responses": schemas::responses(),
            "securitySchemes": schemas::security_schemes(),
        },
    })
}

async fn serve_document() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], document().to_string())
}

async fn serve_viewer() -> Html<&'static str> {
    Html(include_str!("openapi/viewer.html"))
}

/// `GET /api/v1/openapi.json` and the viewer page `GET /api/v1/docs`.
pub fn router() -> Router {
    Router::new().route("/api/v1/openapi.json", get(serve_document)).route("/api/v1/docs", get(serve_viewer))
}

#[cfg(test)]
mod tests;
