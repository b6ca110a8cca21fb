//! `paths` of the OpenAPI document: one operation per route of docs/API.md, with its role.

use serde_json::{Map, Value, json};

use super::ROUTE_ROLES;
use crate::server::auth::Role;

fn schema_ref(name: &str) -> Value {
    json!({ "$ref": format!("#/components/schemas/{name}") })
}

fn json_body(name: &str) -> Value {
    json!({ "required": true, "content": { "application/json": { "schema": schema_ref(name) } } })
}

fn ok_json(description: &str, schema: Value) -> Value {
    json!({ "description": description, "content": { "application/json": { "schema": schema } } })
}

fn path_param(name: &str, description: &str) -> Value {
    json!({ "name": name, "in": "path", "required": true, "description": description,
            "schema": { "type": "string", "minLength": 1, "maxLength": 64 } })
}

fn query_param(name: &str, description: &str, schema: Value) -> Value {
    json!({ "name": name, "in": "query", "required": false, "description": description, "schema": schema })
}

/// The role `ROUTE_ROLES` gives `(method, path)`.
fn role_of(method: &str, path: &str) -> Option<Role> {
    ROUTE_ROLES.iter().find(|(m, p, _)| *m == method && *p == path).and_then(|r| r.2)
}

/// One operation: security and the shared error responses follow from the route's role.
fn op(
    method: &str,
    path: &str,
    id: &str,
    summary: &str,
    success: (&str, Value),
    errors: &[&str],
    mut extra: Value,
) -> Value {
    let role = role_of(method, path);
    let mut responses = Map::new();
    responses.insert(success.0.to_string(), success.1);
    let mut codes: Vec<&str> = errors.to_vec();
    if role.is_some() {
        codes.extend(["401", "403", "429"]);
    }
    codes.sort_unstable();
    codes.dedup();
    for code in codes {
        let name = match code {
            "400" => "BadRequest",
            "401" => "Unauthorized",
            "403" => "Forbidden",
            "404" => "NotFound",
            "413" => "PayloadTooLarge",
            "415" => "UnsupportedMediaType",
            "422" => "Unprocessable",
            "429" => "TooManyRequests",
            _ => "Unavailable",
        };
        responses.insert(code.to_string(), json!({ "$ref": format!("#/components/responses/{name}") }));
    }
    let (security, needs) = match role {
        Some(r) => (
            json!([{ "bearerAuth": [] }, { "tokenQuery": [] }]),
            format!(" Needs a token of role `{r}` or higher where tokens are configured."),
        ),
        None => (json!([]), " No token needed.".to_string()),
    };
    let mut o = json!({
        "operationId": id, "summary": summary, "tags": [path.split('/').nth(3).unwrap_or("server")],
        "security": security, "x-swarmloc-role": role.map(Role::as_str), "responses": responses,
    });
    let description = extra.get("description").and_then(Value::as_str).unwrap_or(summary).to_string() + &needs;
    if let (Some(o), Some(extra)) = (o.as_object_mut(), extra.as_object_mut()) {
        extra.insert("description".into(), Value::String(description));
        o.append(extra);
    }
    o
}

fn websocket_headers() -> Vec<Value> {
    vec![
        json!({ "name": "Upgrade", "in": "header", "required": true, "schema": { "type": "string", "enum": ["websocket"] } }),
        json!({ "name": "Sec-WebSocket-Protocol", "in": "header", "required": false,
                "description": "May offer `bearer.<token>` instead of the Authorization header (browsers); the server then selects it.",
                "schema": { "type": "string" } }),
    ]
}

/// `paths`.
pub(super) fn paths() -> Value {
    let accepted = || ("200", ok_json("The batch is committed.", schema_ref("Accepted")));
    let batch_errors = ["400", "413", "415", "422", "503"];
    let node_param = path_param("node", "Reference node id.");
    let mut live_params = websocket_headers();
    live_params.push(query_param(
        "uav",
        "Comma-separated UAV ids; without it, every UAV.",
        json!({ "type": "string" }),
    ));
    let mut ingest_params = websocket_headers();
    ingest_params.push(query_param(
        "client_id",
        "The client's id: each frame's seq, with it, is the frame's batch id (a frame sent again within 24 h is acked as the first time, storing nothing).",
        json!({ "type": "string", "minLength": 1, "maxLength": 128 }),
    ));
    let idem = json!({ "name": "Idempotency-Key", "in": "header", "required": false,
        "description": "The batch's id for retries, instead of the body's batch_id (the same if both are given).",
        "schema": { "type": "string", "minLength": 1, "maxLength": 128 } });
    json!({
        "/api/v1/reports": { "post": op("POST", "/api/v1/reports", "postReports", "Ingest a batch of RSSI reports",
            accepted(), &batch_errors,
            json!({ "description": "Ingest RSSI reports; all or nothing; answered after the commit. An exact duplicate of a stored report (same uav, node and t) is not stored again (counted in duplicates).", "parameters": [idem.clone()], "requestBody": json_body("ReportBatch") })) },
        "/api/v1/imu": { "post": op("POST", "/api/v1/imu", "postImu", "Ingest a batch of IMU samples",
            accepted(), &batch_errors, json!({ "parameters": [idem.clone()], "requestBody": json_body("ImuBatch") })) },
        "/api/v1/gps": { "post": op("POST", "/api/v1/gps", "postGps", "Ingest a batch of GPS positions of UAVs",
            accepted(), &batch_errors, json!({ "description": "Trusted positions while a UAV's GPS works: position measurements for the default filter, and the reference against which it calibrates each node's P0 and γ.", "parameters": [idem.clone()], "requestBody": json_body("GpsBatch") })) },
        "/api/v1/nodes": { "get": op("GET", "/api/v1/nodes", "getNodes", "List the reference nodes with their status",
            ("200", ok_json("Every node.", json!({ "type": "array", "items": schema_ref("Node") }))), &[], json!({})) },
        "/api/v1/nodes/{node}": { "put": op("PUT", "/api/v1/nodes/{node}", "putNode", "Declare or change a reference node",
            ("200", ok_json("The stored node.", schema_ref("Node"))), &["400", "413", "415", "422", "503"],
            json!({ "parameters": [node_param.clone()], "requestBody": json_body("NodeDeclaration") })) },
        "/api/v1/nodes/{node}/positions": { "post": op("POST", "/api/v1/nodes/{node}/positions", "postNodePositions",
            "Ingest positions of a moving reference node", accepted(), &batch_errors,
            json!({ "parameters": [node_param, idem], "requestBody": json_body("PositionBatch") })) },
        "/api/v1/uavs": { "get": op("GET", "/api/v1/uavs", "getUavs", "The latest fix of every UAV, with its status",
            ("200", ok_json("Latest fix per UAV, each with `status` (`UavStatus`); with `all=true` also `{uav, status}` for the UAVs that never had a fix.",
                json!({ "type": "array", "items": { "oneOf": [schema_ref("Fix"), schema_ref("UavWithoutFix")] } }))),
            &["400"],
            json!({ "parameters": [
                query_param("all", "Also list the UAVs heard that have no fix yet.", json!({ "type": "boolean", "default": false })),
            ] })) },
        "/api/v1/uavs/{uav}": { "put": op("PUT", "/api/v1/uavs/{uav}", "putUav", "Set a UAV's MAVLink system id",
            ("200", ok_json("The UAV's setting as stored.", schema_ref("UavConfig"))), &["400", "413", "415", "422", "503"],
            json!({ "description": "With a system id (1…254) every fix of the UAV goes to the --mavlink-out endpoints as GPS_INPUT (and ODOMETRY if configured), sent in that vehicle's name; null stops it. One UAV per system id (422 naming mavlink_sysid otherwise). Stored (table uav_mavlink).",
                    "parameters": [path_param("uav", "UAV id.")], "requestBody": json_body("UavConfig") })) },
        "/api/v1/uavs/{uav}/track": { "get": op("GET", "/api/v1/uavs/{uav}/track", "getTrack", "The stored fixes of one UAV in a time window",
            ("200", json!({ "description": "The fixes in time order.", "content": {
                "application/json": { "schema": { "type": "array", "items": schema_ref("Fix") } },
                "text/csv": { "schema": { "type": "string" } },
                "application/geo+json": { "schema": schema_ref("GeoJsonTrack") },
                "application/gpx+xml": { "schema": { "type": "string", "description": "GPX 1.1: one trk, one trkseg, a trkpt (lat, lon, ele = WGS84 ellipsoidal m, time) per fix." } } } })),
            &["400", "404", "422"],
            json!({ "parameters": [
                path_param("uav", "UAV id."),
                query_param("from", "Start of the window, Unix s (default: the beginning).", json!({ "type": "number" })),
                query_param("to", "End of the window, Unix s (default: now).", json!({ "type": "number" })),
                query_param("format", "Answer format. geojson and gpx are WGS84 and need the server's origin (422 naming `format` otherwise); geojson-local is the ENU variant.", json!({ "type": "string", "enum": ["json", "csv", "geojson", "geojson-local", "gpx"], "default": "json" })),
            ] })) },
        "/api/v1/live": { "get": op("GET", "/api/v1/live", "live", "Live fixes over a WebSocket",
            ("101", json!({ "description": "Switching to the WebSocket protocol. Server text frames are `LiveFrame`s: `{\"type\": \"fix\", ...}` per new fix, `{\"type\": \"lagged\", \"missed\": n}` when the client fell behind (then the latest fix of each UAV).",
                "content": { "application/json": { "schema": schema_ref("LiveFrame") } } })),
            &["400", "422"],
            json!({ "description": "WebSocket upgrade; the server sends fixes as they are made.", "parameters": live_params })) },
        "/api/v1/ingest": { "get": op("GET", "/api/v1/ingest", "ingest", "Ingest batches over a WebSocket",
            ("101", json!({ "description": "Switching to the WebSocket protocol. Each client text frame is an `IngestFrame`; the server answers each with an `IngestAck` once the batch is committed. Frames above the size limit close the connection (1009).",
                "content": { "application/json": { "schema": schema_ref("IngestAck") } } })),
            &["400"],
            json!({ "description": "WebSocket upgrade for sustained ingestion; same validation and durability as the REST batches.",
                    "parameters": ingest_params,
                    "x-websocket-client-frames": schema_ref("IngestFrame") })) },
        "/healthz": { "get": op("GET", "/healthz", "healthz", "Health check",
            ("200", json!({ "description": "The database and the engine are up, the last commit succeeded and none is overdue; 503 names the `reason`." })), &["503"], json!({})) },
        "/metrics": { "get": op("GET", "/metrics", "metrics", "Prometheus metrics",
            ("200", json!({ "description": "The text exposition format 0.0.4.",
                "content": { "text/plain; version=0.0.4": { "schema": { "type": "string" } } } })), &[], json!({})) },
        "/api/v1/openapi.json": { "get": op("GET", "/api/v1/openapi.json", "openapi", "This OpenAPI document",
            ("200", ok_json("OpenAPI 3.0 document.", json!({ "type": "object" }))), &[], json!({})) },
        "/api/v1/docs": { "get": op("GET", "/api/v1/docs", "docs", "A page listing this API (self-contained, no downloads)",
            ("200", json!({ "description": "HTML page.", "content": { "text/html": { "schema": { "type": "string" } } } })), &[], json!({})) },
        "/": { "get": op("GET", "/", "webMap", "The live web map",
            ("200", json!({ "description": "HTML page of the map; its assets are served beside it.", "content": { "text/html": { "schema": { "type": "string" } } } })), &[], json!({})) },
    })
}
