//! The OpenAPI 3.1 document of the API of `docs/API.md`, served at `/api/v1/openapi.json`, with a
//! self-contained viewer page at `/api/v1/docs` (no downloads).
//!
//! The document is derived from the types: every operation is the `#[utoipa::path]` of its
//! handler, every schema the `ToSchema` of the type the handler reads or answers, and the bounds
//! of the validated fields come from the validation's own constants (`crate::model::schema`).
//! [`document`] then adds what follows from the server's configuration and from [`ROUTE_ROLES`]:
//! security and the error answers of each route (tokens configured or not), the time window and
//! the site. [`ROUTES`] lists every route of the server so the integration tests can check the
//! router against the document.

use std::sync::Arc;

use axum::Router;
use axum::http::header;
use axum::response::{Html, IntoResponse};
use axum::routing::get;
use serde_json::{Value, json};
use utoipa::OpenApi;

use crate::ingest::rejection::BEYOND_SCHEMA_REASONS;
use crate::model::schema::{SITE_EXT, TIME_WINDOW_EXT};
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

/// What of the server's configuration the document states.
#[derive(Debug, Clone, PartialEq)]
pub struct DocConfig {
    /// Tokens are configured: the routes with a role need one.
    pub tokens: bool,
    /// The server has a WGS84 origin: the site's centre is (0, 0, 0).
    pub origin: bool,
    /// `--site-radius-m`.
    pub site_radius_m: f64,
    /// `--future-margin-s`, `--max-age-s`.
    pub future_margin_s: f64,
    pub max_age_s: f64,
    /// `--max-body-bytes`.
    pub max_body_bytes: usize,
}

impl DocConfig {
    pub fn of(c: &super::ServerConfig) -> Self {
        Self {
            tokens: c.auth.enabled(),
            origin: c.origin.is_some(),
            site_radius_m: c.site_radius_m,
            future_margin_s: c.future_margin_s,
            max_age_s: c.max_age_s,
            max_body_bytes: c.max_body_bytes,
        }
    }
}

/// The upgrade headers of the WebSocket routes, as the document states them.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Header)]
#[allow(dead_code)] // only its parameter descriptions are used (axum's `WebSocketUpgrade` reads them)
pub(crate) struct WsHeaders {
    /// `websocket`.
    #[param(rename = "Upgrade", pattern = "^[Ww][Ee][Bb][Ss][Oo][Cc][Kk][Ee][Tt]$")]
    upgrade: String,
    /// Includes `Upgrade`.
    #[param(rename = "Connection")]
    connection: String,
    /// `13`.
    #[param(rename = "Sec-WebSocket-Version", pattern = "^13$")]
    version: String,
    /// 16 random bytes in base64 (RFC 6455).
    #[param(rename = "Sec-WebSocket-Key", pattern = "^[A-Za-z0-9+/]{22}==$")]
    key: String,
    /// May offer `bearer.<token>` instead of the Authorization header (browsers); the server then
    /// selects it.
    #[param(rename = "Sec-WebSocket-Protocol")]
    protocol: Option<String>,
}

#[derive(OpenApi)]
#[openapi(
    info(title = "swarmloc", license(name = "MIT"),
        description = "Ground-station server that positions a UAV swarm from the RSSI of its radio links when GPS fails. \
                       Reference nodes post what they hear; the server answers only after the batch is committed, estimates \
                       each UAV's position and streams fixes live. Times are Unix seconds; coordinates are metres in the local \
                       ENU frame of the node positions."),
    paths(
        super::ingest::post_reports, super::ingest::post_imu, super::ingest::post_gps, super::ingest::put_node,
        super::ingest::post_positions, super::read::nodes, super::read::uavs, super::read::track,
        super::ingest::put_uav, super::live::handler, super::ingest_ws::handler, super::read::healthz,
        super::serve_metrics, serve_document, serve_viewer, super::web::index,
    ),
    components(schemas(super::ingest_ws::Frame)),
    tags(
        (name = "reports", description = "RSSI ingestion."), (name = "imu", description = "IMU ingestion."),
        (name = "gps", description = "GPS positions of UAVs."),
        (name = "nodes", description = "Reference nodes."), (name = "uavs", description = "Fixes and tracks."),
        (name = "live", description = "Live fixes (WebSocket)."), (name = "ingest", description = "WebSocket ingestion."),
        (name = "server", description = "Health, metrics, documents and the web map."),
    ),
)]
struct ApiDoc;

/// The OpenAPI 3.1 document of the whole API, as a server of configuration `cfg` enforces it.
pub fn document(cfg: &DocConfig) -> Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).unwrap_or_default();
    doc["info"]["version"] = json!(env!("CARGO_PKG_VERSION"));
    doc["servers"] = json!([{ "url": "/" }]);
    doc["x-swarmloc-beyond-schema-reasons"] = json!(BEYOND_SCHEMA_REASONS);
    let auth = if cfg.tokens {
        "Tokens are configured on this server: send `Authorization: Bearer <token>` (roles: read ⊂ ingest ⊂ admin)."
    } else {
        "No token is configured on this server: every route is open (it listens on loopback only unless \
         --insecure). A server with tokens (--tokens-file) declares bearerAuth on each route with a role."
    };
    let description = doc["info"]["description"].as_str().unwrap_or_default().to_owned();
    doc["info"]["description"] = json!(format!(
        "{description} {auth} A 422 names each bad item and field with a `reason`; the reasons listed in \
         x-swarmloc-beyond-schema-reasons depend on the server's state or relate two parts of a request, so no \
         schema can rule them out; every other rule is in the schemas."
    ));
    doc["components"]["responses"] = responses(cfg);
    doc["components"]["securitySchemes"] = security_schemes();
    if let Some(paths) = doc["paths"].as_object_mut() {
        for (path, item) in paths.iter_mut() {
            let Some(item) = item.as_object_mut() else { continue };
            for (method, op) in item.iter_mut() {
                complete_operation(&method.to_uppercase(), path, op, cfg);
            }
        }
    }
    // The JSON answer of a track is an array of fixes, or the ENU GeoJSON of geojson-local.
    let track = &mut doc["paths"]["/api/v1/uavs/{uav}/track"]["get"]["responses"]["200"]["content"];
    let fixes = track["application/json"]["schema"].take();
    track["application/json"]["schema"] = json!({ "oneOf": [fixes, schema_ref("GeoJsonTrack")] });
    // `quiet` (an array) needs `until`: a rule across fields.
    for name in ["ReportBatch", "ImuBatch", "GpsBatch", "PositionBatch", "IngestFrame"] {
        doc["components"]["schemas"][name]["if"] =
            json!({ "required": ["quiet"], "properties": { "quiet": { "type": "array" } } });
        doc["components"]["schemas"][name]["then"] =
            json!({ "required": ["until"], "properties": { "until": { "type": "number" } } });
    }
    configure(&mut doc, cfg);
    doc
}

fn schema_ref(name: &str) -> Value {
    json!({ "$ref": format!("#/components/schemas/{name}") })
}

/// The time window and the site into every field marked with their extension.
fn configure(v: &mut Value, cfg: &DocConfig) {
    match v {
        Value::Object(m) => {
            if m.contains_key(TIME_WINDOW_EXT) {
                m.insert(
                    TIME_WINDOW_EXT.into(),
                    json!({ "future_margin_s": cfg.future_margin_s, "max_age_s": cfg.max_age_s }),
                );
            }
            if m.contains_key(SITE_EXT) {
                let center = if cfg.origin { "origin" } else { "nodes-median" };
                m.insert(SITE_EXT.into(), json!({ "radius_m": cfg.site_radius_m, "center": center }));
                // Around the origin the site's bounds are known, coordinate by coordinate.
                if cfg.origin {
                    let r = cfg.site_radius_m.min(crate::model::MAX_COORD_M);
                    m.insert("minimum".into(), json!(-r));
                    m.insert("maximum".into(), json!(r));
                }
            }
            m.values_mut().for_each(|x| configure(x, cfg));
        }
        Value::Array(a) => a.iter_mut().for_each(|x| configure(x, cfg)),
        _ => {}
    }
}

/// The role `ROUTE_ROLES` gives `(method, path)`.
fn role_of(method: &str, path: &str) -> Option<Role> {
    ROUTE_ROLES.iter().find(|(m, p, _)| *m == method && *p == path).and_then(|r| r.2)
}

/// Security, role and the shared error answers of one operation.
fn complete_operation(method: &str, path: &str, op: &mut Value, cfg: &DocConfig) {
    let role = role_of(method, path);
    let api = path.starts_with("/api/v1/") && role.is_some();
    // A path parameter is always required (OpenAPI 3.1 §4.8.12.1); `schema_with` loses it.
    if let Some(ps) = op.get_mut("parameters").and_then(Value::as_array_mut) {
        ps.iter_mut().filter(|p| p["in"] == "path").for_each(|p| p["required"] = json!(true));
    }
    let has_body = op.get("requestBody").is_some();
    let has_query = op["parameters"].as_array().is_some_and(|ps| ps.iter().any(|p| p["in"] == "query"));
    let mut codes: Vec<&str> = Vec::new();
    if has_body {
        codes.extend(["400", "413", "415", "422"]);
    }
    if has_query || op["parameters"].as_array().is_some_and(|ps| ps.iter().any(|p| p["in"] == "path")) {
        codes.extend(["400", "422"]);
    }
    if api {
        codes.extend(["408", "503"]);
    }
    if role.is_some() {
        codes.push("429");
    }
    if cfg.tokens && role.is_some() {
        codes.extend(["401", "403"]);
    }
    codes.sort_unstable();
    codes.dedup();
    let responses = op["responses"].as_object_mut().expect("every operation answers");
    for code in codes {
        let name = match code {
            "400" => "BadRequest",
            "401" => "Unauthorized",
            "403" => "Forbidden",
            "408" => "Timeout",
            "413" => "PayloadTooLarge",
            "415" => "UnsupportedMediaType",
            "422" => "Unprocessable",
            "429" => "TooManyRequests",
            _ => "Unavailable",
        };
        responses.entry(code).or_insert_with(|| json!({ "$ref": format!("#/components/responses/{name}") }));
    }
    let needs = match (role, cfg.tokens) {
        (Some(r), true) => {
            op["security"] = json!([{ "bearerAuth": [] }, { "tokenQuery": [] }]);
            format!(" Needs a token of role `{r}` or higher.")
        }
        (Some(r), false) => {
            op["security"] = json!([]);
            format!(" Needs a token of role `{r}` or higher on a server with tokens; this one has none.")
        }
        (None, _) => {
            op["security"] = json!([]);
            " No token needed.".to_string()
        }
    };
    op["x-swarmloc-role"] = json!(role.map(Role::as_str));
    let description = op["description"].as_str().or(op["summary"].as_str()).unwrap_or_default().to_owned();
    op["description"] = json!(description + &needs);
}

fn error_response(description: &str) -> Value {
    json!({ "description": description, "content": { "application/json": { "schema": schema_ref("Error") } } })
}

/// `components.responses`: the shared error answers.
fn responses(cfg: &DocConfig) -> Value {
    let mut unauthorized = error_response("Missing or wrong token.");
    unauthorized["headers"] = json!({ "WWW-Authenticate": { "schema": { "type": "string" }, "description": "`Bearer realm=\"swarmloc\"`, with `error=\"invalid_token\"` for a wrong token." } });
    let mut limited = error_response(
        "Too many requests for this token (or client IP without tokens), too many failed authentications from this address (--auth-failures-per-min), or too many UAVs live at once (--max-uavs).",
    );
    limited["headers"] =
        json!({ "Retry-After": { "schema": { "type": "integer", "minimum": 1 }, "description": "Seconds to wait." } });
    let mut unavailable = error_response(
        "The server is starting (Retry-After: 1), shutting down, or its database is unavailable or full.",
    );
    unavailable["headers"] = json!({ "Retry-After": { "schema": { "type": "integer", "minimum": 1 }, "description": "Seconds to wait, when a retry may succeed." } });
    json!({
        "BadRequest": error_response("Malformed JSON (the sentence names line and column) or a query string that does not parse."),
        "Unauthorized": unauthorized,
        "Forbidden": error_response("The token's role may not do this."),
        "Timeout": error_response("The request took longer than --request-timeout-s; a batch may have been stored all the same: retry it with the same batch id."),
        "PayloadTooLarge": error_response(&format!("The body is larger than the limit ({} bytes, --max-body-bytes).", cfg.max_body_bytes)),
        "UnsupportedMediaType": error_response("The body is declared as something other than JSON."),
        "Unprocessable": error_response("Valid JSON with invalid values; `details` names index, field and reason of each. Nothing of the batch is stored."),
        "TooManyRequests": limited,
        "Unavailable": unavailable,
    })
}

/// `components.securitySchemes`.
fn security_schemes() -> Value {
    json!({
        "bearerAuth": { "type": "http", "scheme": "bearer",
            "description": "A token of role read, ingest or admin (admin ⊇ ingest ⊇ read) configured with --tokens-file or SWARMLOC_TOKENS." },
        "tokenQuery": { "type": "apiKey", "in": "query", "name": "token",
            "description": "The same token as a query parameter, for browsers' WebSockets (URL-encode it). A WebSocket may instead offer the subprotocol `bearer.<token>`, which the server echoes." },
    })
}

/// `GET /api/v1/openapi.json`: this document.
#[utoipa::path(get, path = "/api/v1/openapi.json", operation_id = "openapi", tag = "server",
    summary = "This OpenAPI document",
    description = "OpenAPI 3.1, as this server's configuration enforces it (security, time window, site).",
    responses((status = 200, description = "The document.", content_type = "application/json", body = Object)))]
async fn serve_document(axum::extract::State(text): axum::extract::State<Arc<str>>) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], text.to_string())
}

/// `GET /api/v1/docs`: a page listing the document.
#[utoipa::path(get, path = "/api/v1/docs", operation_id = "docs", tag = "server",
    summary = "A page listing this API (self-contained, no downloads)",
    responses((status = 200, description = "HTML page.", content_type = "text/html", body = String)))]
async fn serve_viewer() -> Html<&'static str> {
    Html(include_str!("openapi/viewer.html"))
}

/// `GET /api/v1/openapi.json` (the document of a server of configuration `cfg`) and the viewer
/// page `GET /api/v1/docs`.
pub fn router(cfg: &DocConfig) -> Router {
    let text: Arc<str> = document(cfg).to_string().into();
    Router::new()
        .route("/api/v1/openapi.json", get(serve_document))
        .with_state(text)
        .route("/api/v1/docs", get(serve_viewer))
}

#[cfg(test)]
mod tests;
