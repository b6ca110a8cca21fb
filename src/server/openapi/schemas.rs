//! `components` of the OpenAPI document: the JSON schemas of docs/API.md's bodies and frames (field
//! names of `docs/TRACE_FORMAT.md`), the shared error responses and the security schemes.

use serde_json::{Value, json};

fn num(description: &str) -> Value {
    json!({ "type": "number", "description": description })
}

fn nullable_num(description: &str) -> Value {
    json!({ "type": "number", "nullable": true, "description": description })
}

/// An id (`uav`, `node`): non-empty, at most 64 bytes, no comma, no control character.
fn id(description: &str) -> Value {
    json!({
        "type": "string", "minLength": 1, "maxLength": 64, "pattern": "^[^,\\u0000-\\u001f\\u007f]+$",
        "description": format!("{description} Non-empty, at most 64 bytes of UTF-8, no comma, no control character."),
    })
}

const T: &str = "Unix time in seconds on the reference nodes' synchronised clock. Refused when more than the \
                 configured margin (default 5 s) ahead of the server clock or older than the horizon (default 1 h).";

/// `components.schemas`.
pub(super) fn schemas() -> Value {
    json!({
        "Error": {
            "type": "object", "required": ["error", "details"],
            "description": "Every 4xx/5xx body. `details` names each bad item of a batch (empty otherwise).",
            "properties": {
                "error": { "type": "string", "description": "A human sentence saying what is wrong." },
                "details": { "type": "array", "items": { "$ref": "#/components/schemas/Problem" } },
            },
            "example": { "error": "item 3: rssi_dbm must be a finite number between -130 and 20 dBm",
                         "details": [{ "index": 3, "field": "rssi_dbm", "problem": "must be a finite number between -130 and 20 dBm" }] },
        },
        "Problem": {
            "type": "object", "required": ["field", "problem"],
            "properties": {
                "index": { "type": "integer", "minimum": 0, "description": "Index of the item in the batch, when the problem is in one item." },
                "field": { "type": "string", "description": "The JSON field." },
                "problem": { "type": "string", "description": "What is wrong with it." },
            },
        },
        "Accepted": {
            "type": "object", "required": ["accepted"],
            "description": "The whole batch is committed to the database: a crash after this answer loses none of it.",
            "properties": {
                "accepted": { "type": "integer", "minimum": 0 },
                "duplicates": { "type": "integer", "minimum": 1, "description": "Reports of the batch already stored (same uav, node and t): not stored or applied again. Absent when none." },
            },
        },
        "RssiReport": {
            "type": "object", "required": ["t", "uav", "node", "rssi_dbm"],
            "description": "Node `node` heard UAV `uav` at time `t` with strength `rssi_dbm` (a row of rssi.csv).",
            "properties": {
                "t": num(T), "uav": id("UAV id."), "node": id("Reference node id (declared with PUT /api/v1/nodes/{node})."),
                "rssi_dbm": { "type": "number", "minimum": -130, "maximum": 20, "description": "Received signal strength, dBm." },
            },
            "example": { "t": 1765620000.1, "uav": "uav-1", "node": "gs-a", "rssi_dbm": -71 },
        },
        "ReportBatch": {
            "type": "object", "required": ["reports"],
            "properties": { "reports": { "type": "array", "items": { "$ref": "#/components/schemas/RssiReport" } }, "until": { "type": "number", "description": "The sender has sent everything of this batch's sources before this time (Unix s): a watermark." }, "quiet": { "type": "array", "items": { "type": "string" }, "description": "With until: further sources (nodes for reports, UAVs for imu/gps) with nothing to send before it." }, "batch_id": { "type": "string", "minLength": 1, "maxLength": 128, "description": "The batch's id for retries (or the Idempotency-Key header): a batch sent again under the same id within 24 h gets the first answer and is not stored again." } },
        },
        "ImuSample": {
            "type": "object", "required": ["t", "uav", "vx", "vy", "vz"],
            "description": "The UAV's own inertial estimate (a row of imu.csv).",
            "properties": {
                "t": num(T), "uav": id("UAV id."),
                "vx": num("East velocity, m/s."), "vy": num("North velocity, m/s."), "vz": num("Up velocity, m/s."),
                "alt": nullable_num("Barometric altitude in the ENU frame, m; null when unknown."),
            },
        },
        "GpsFix": {
            "type": "object", "required": ["t", "uav", "x", "y", "z"],
            "description": "A trusted position of the UAV while its GPS works (ENU, m): the default filter calibrates the nodes' P0 and γ from the reports heard meanwhile.",
            "properties": {
                "t": num(T), "uav": id("UAV id."),
                "x": num("East, m."), "y": num("North, m."), "z": num("Up, m."),
            },
        },
        "GpsBatch": {
            "type": "object", "required": ["gps"],
            "properties": { "gps": { "type": "array", "items": { "$ref": "#/components/schemas/GpsFix" } }, "until": { "type": "number", "description": "The sender has sent everything of this batch's sources before this time (Unix s): a watermark." }, "quiet": { "type": "array", "items": { "type": "string" }, "description": "With until: further sources (nodes for reports, UAVs for imu/gps) with nothing to send before it." }, "batch_id": { "type": "string", "minLength": 1, "maxLength": 128, "description": "The batch's id for retries (or the Idempotency-Key header): a batch sent again under the same id within 24 h gets the first answer and is not stored again." } },
        },
        "ImuBatch": {
            "type": "object", "required": ["imu"],
            "properties": { "imu": { "type": "array", "items": { "$ref": "#/components/schemas/ImuSample" } }, "until": { "type": "number", "description": "The sender has sent everything of this batch's sources before this time (Unix s): a watermark." }, "quiet": { "type": "array", "items": { "type": "string" }, "description": "With until: further sources (nodes for reports, UAVs for imu/gps) with nothing to send before it." }, "batch_id": { "type": "string", "minLength": 1, "maxLength": 128, "description": "The batch's id for retries (or the Idempotency-Key header): a batch sent again under the same id within 24 h gets the first answer and is not stored again." } },
        },
        "NodeDeclaration": {
            "type": "object",
            "description": "A reference node. x, y and z all numbers = fixed node; all null or absent = moving node (positions via POST /api/v1/nodes/{node}/positions). On a server with a WGS84 origin a fixed node may be given by lat, lon and alt instead of x, y and z (not both; without an origin: 422 naming `lat`).",
            "properties": {
                "x": nullable_num("East, m."), "y": nullable_num("North, m."), "z": nullable_num("Up, m."),
                "lat": { "type": "number", "minimum": -90, "maximum": 90, "description": "WGS84 latitude, degrees (instead of x, y, z; needs the server's origin)." },
                "lon": { "type": "number", "minimum": -180, "maximum": 180, "description": "WGS84 longitude, degrees." },
                "alt": { "type": "number", "description": "WGS84 ellipsoidal altitude, m." },
                "p0_dbm": { "type": "number", "nullable": true, "minimum": -130, "maximum": 20, "description": "RSS at 1 m, dBm, as calibrated; null = to be estimated." },
                "gamma": { "type": "number", "nullable": true, "minimum": 0, "exclusiveMinimum": true, "maximum": 10, "description": "Path-loss exponent; null = to be estimated." },
            },
        },
        "Node": {
            "type": "object", "required": ["node", "x", "y", "z", "p0_dbm", "gamma"],
            "properties": {
                "node": id("Node id."),
                "x": nullable_num("East, m; for a moving node its latest known position (null until it sent one)."),
                "y": nullable_num("North, m."), "z": nullable_num("Up, m."),
                "p0_dbm": nullable_num("RSS at 1 m, dBm."), "gamma": nullable_num("Path-loss exponent."),
                "moving": { "type": "boolean", "description": "Declared with x, y, z null: positions come from POST /api/v1/nodes/{node}/positions." },
                "position_t": num("Moving nodes only (absent otherwise): time of the position in x, y, z."),
                "last_heard_t": nullable_num("Time of the last report heard from this node; null if never."),
                "reports_per_s": nullable_num("Reports per second over the last 10 s."),
                "clock_lead_s": num("How far the node's clock runs ahead of the server's, s (newest report time of a batch minus its commit time, smoothed); slightly negative when healthy; absent until heard."),
                "clock_ahead": { "type": "boolean", "description": "The node's clock leads the server's by more than 0.5 s." },
                "channel_estimate": {
                    "type": "object",
                    "description": "The default filter's current estimate of the node's channel: the prior (declared values, or the defaults with wide σ) until GPS periods calibrate it.",
                    "required": ["p0_dbm", "p0_sigma_db", "gamma", "gamma_sigma", "p0_gamma_cov", "reports"],
                    "properties": {
                        "p0_dbm": num("Estimated RSS at 1 m, dBm."), "p0_sigma_db": num("Its standard deviation, dB."),
                        "gamma": num("Estimated path-loss exponent."), "gamma_sigma": num("Its standard deviation."),
                        "p0_gamma_cov": num("Covariance of P0 and γ, dB (they trade off along the ranges heard)."),
                        "reports": { "type": "integer", "minimum": 0, "description": "Reports that have updated the estimate." },
                    },
                },
            },
        },
        "NodePosition": {
            "type": "object", "required": ["t", "x", "y", "z"],
            "properties": { "t": num(T), "x": num("East, m."), "y": num("North, m."), "z": num("Up, m.") },
        },
        "PositionBatch": {
            "type": "object", "required": ["positions"],
            "properties": { "positions": { "type": "array", "items": { "$ref": "#/components/schemas/NodePosition" } }, "until": { "type": "number", "description": "The sender has sent everything of this batch's sources before this time (Unix s): a watermark." }, "quiet": { "type": "array", "items": { "type": "string" }, "description": "With until: further sources (nodes for reports, UAVs for imu/gps) with nothing to send before it." }, "batch_id": { "type": "string", "minLength": 1, "maxLength": 128, "description": "The batch's id for retries (or the Idempotency-Key header): a batch sent again under the same id within 24 h gets the first answer and is not stored again." } },
        },
        "UavStatus": {
            "type": "object", "required": ["t", "fix"],
            "description": "What the engine last said about a UAV: whether the last fix due could be given, why not, and the whiteness check of its filter (`tight`).",
            "properties": {
                "t": num("Time of the last fix that was due, Unix s."),
                "fix": { "type": "boolean", "description": "Whether it could be given." },
                "reason": { "type": "string", "enum": ["too_few_links", "singular_geometry", "not_converged", "not_initialised", "numerical", "unavailable"], "description": "Why not." },
                "detail": { "type": "string", "description": "The reason as a sentence, e.g. `too few fresh links: 2 of 3`." },
                "last_fix_t": num("Time of the last fix given, Unix s."),
                "innovation_rho1": num("Lag-one correlation of the filter's consecutive normalised RSS innovations of a link; above 0.1 the covariance is likely understated (shadowing not modelled)."),
                "innovation_pairs": { "type": "integer", "minimum": 0, "description": "Pairs of innovations behind `innovation_rho1`." },
                "innovations_correlated": { "type": "boolean", "description": "`innovation_rho1` is above 0.1 and beyond what a white sequence of that many pairs gives: shadowing is not modelled (the fix's covariance is widened for it)." },
            }
        },
        "UavWithoutFix": {
            "type": "object", "required": ["uav", "status"],
            "description": "A UAV heard that has never had a fix (listed with `all=true`).",
            "properties": { "uav": id("UAV id."), "status": { "$ref": "#/components/schemas/UavStatus" } }
        },
        "Fix": {
            "type": "object", "required": ["uav", "t", "x", "y", "z", "cov", "method"],
            "description": "A position estimate of one UAV in the local ENU frame; lat/lon/alt only when the server has a WGS84 origin.",
            "properties": {
                "uav": id("UAV id."), "t": num("Time of the fix, Unix s."),
                "x": num("East, m."), "y": num("North, m."), "z": num("Up, m."),
                "cov": { "type": "array", "items": { "type": "number" }, "minItems": 6, "maxItems": 6,
                         "description": "Position covariance, m²: [sxx, syy, szz, sxy, sxz, syz]." },
                "method": { "type": "string", "enum": crate::engine::MethodKind::ALL.map(|m| m.name()) },
                "links": { "type": "integer", "minimum": 0, "description": "Links (nodes) that contributed." },
                "gdop": { "type": "number", "description": "Geometric dilution of precision of the contributing nodes." },
                "lat": num("WGS84 latitude, degrees."), "lon": num("WGS84 longitude, degrees."), "alt": num("WGS84 altitude, m."),
                "vel": { "type": "array", "nullable": true, "items": { "type": "number" }, "minItems": 3, "maxItems": 3,
                         "description": "ENU velocity [vx, vy, vz], m/s, for the methods that estimate it (tight); null for the range methods." },
                "vel_cov": { "type": "array", "nullable": true, "items": { "type": "number" }, "minItems": 6, "maxItems": 6,
                             "description": "Velocity covariance, (m/s)²: [sxx, syy, szz, sxy, sxz, syz]; null with vel." },
                "status": { "$ref": "#/components/schemas/UavStatus" },
                "mavlink_sysid": { "type": "integer", "minimum": 1, "maximum": 254, "description": "GET /api/v1/uavs only, for a UAV that has one: its MAVLink system id (PUT /api/v1/uavs/{uav})." },
            },
        },
        "UavConfig": {
            "type": "object", "required": ["mavlink_sysid"], "additionalProperties": false,
            "description": "A UAV's MAVLink system id: GPS_INPUT / ODOMETRY go out for it (serve --mavlink-out); null: none.",
            "properties": { "uav": id("UAV id (in answers)."),
                "mavlink_sysid": { "type": "integer", "nullable": true, "minimum": 1, "maximum": 254, "description": "MAVLink system id of the UAV's autopilot." } },
        },
        "GeoJsonTrack": {
            "type": "object", "required": ["type"],
            "description": "A FeatureCollection of one LineString feature. format=geojson: RFC 7946, WGS84 [lon, lat, alt] (needs the server's origin, else 422); format=geojson-local: ENU [x, y, z] metres with properties.crs = \"local-enu\" (not RFC 7946). Properties: uav, coordTimes (ISO 8601 UTC, one per coordinate), times (Unix s, API version 1), crs.",
            "properties": { "type": { "type": "string", "enum": ["FeatureCollection"] }, "features": { "type": "array", "items": { "type": "object" } } },
        },
        "LiveFrame": {
            "description": "A server frame of /api/v1/live.",
            "oneOf": [{ "$ref": "#/components/schemas/LiveFix" }, { "$ref": "#/components/schemas/LiveLagged" }],
            "discriminator": { "propertyName": "type", "mapping": { "fix": "#/components/schemas/LiveFix", "lagged": "#/components/schemas/LiveLagged" } },
        },
        "LiveFix": {
            "allOf": [
                { "type": "object", "required": ["type"], "properties": { "type": { "type": "string", "enum": ["fix"] } } },
                { "$ref": "#/components/schemas/Fix" },
            ],
        },
        "LiveLagged": {
            "type": "object", "required": ["type", "missed"],
            "description": "The client fell behind and `missed` frames were dropped; the latest fix of every UAV follows.",
            "properties": { "type": { "type": "string", "enum": ["lagged"] }, "missed": { "type": "integer", "minimum": 1 } },
        },
        "IngestFrame": {
            "description": "A client text frame of /api/v1/ingest: one batch with a sequence number, all or nothing like the REST batches.",
            "oneOf": [
                { "type": "object", "required": ["seq", "reports"], "properties": {
                    "seq": { "type": "integer", "minimum": 0 }, "batch_id": { "type": "string", "minLength": 1, "maxLength": 128 },
                    "reports": { "type": "array", "items": { "$ref": "#/components/schemas/RssiReport" } } } },
                { "type": "object", "required": ["seq", "imu"], "properties": {
                    "seq": { "type": "integer", "minimum": 0 },
                    "imu": { "type": "array", "items": { "$ref": "#/components/schemas/ImuSample" } } } },
                { "type": "object", "required": ["seq", "node", "positions"], "properties": {
                    "seq": { "type": "integer", "minimum": 0 }, "node": id("Moving reference node."),
                    "positions": { "type": "array", "items": { "$ref": "#/components/schemas/NodePosition" } } } },
            ],
        },
        "IngestAck": {
            "description": "The server's answer to one ingest frame, sent after the batch is committed (or refused).",
            "oneOf": [
                { "type": "object", "required": ["ack", "accepted"], "properties": {
                    "ack": { "type": "integer" }, "accepted": { "type": "integer", "minimum": 0 },
                    "duplicates": { "type": "integer", "minimum": 1 } } },
                { "type": "object", "required": ["ack", "error"], "properties": {
                    "ack": { "type": "integer" }, "error": { "$ref": "#/components/schemas/Error" } } },
            ],
        },
    })
}

fn error_response(description: &str) -> Value {
    json!({ "description": description, "content": { "application/json": { "schema": { "$ref": "#/components/schemas/Error" } } } })
}

/// `components.responses`: the shared error answers.
pub(super) fn responses() -> Value {
    let mut unauthorized = error_response("Missing or wrong token (only where tokens are configured).");
    unauthorized["headers"] = json!({ "WWW-Authenticate": { "schema": { "type": "string" }, "description": "`Bearer realm=\"swarmloc\"`, with `error=\"invalid_token\"` for a wrong token." } });
    let mut limited = error_response("Too many requests for this token (or client IP without tokens).");
    limited["headers"] =
        json!({ "Retry-After": { "schema": { "type": "integer", "minimum": 1 }, "description": "Seconds to wait." } });
    json!({
        "BadRequest": error_response("Malformed JSON (the sentence names line and column) or a bad query parameter."),
        "Unauthorized": unauthorized,
        "Forbidden": error_response("The token's role may not do this."),
        "NotFound": error_response("No such UAV or node."),
        "PayloadTooLarge": error_response("The body is larger than the limit (default 4 MiB)."),
        "UnsupportedMediaType": error_response("The body is not declared as JSON: send `Content-Type: application/json`."),
        "Unprocessable": error_response("Valid JSON with invalid values; `details` names index and field of each. Nothing of the batch is stored."),
        "TooManyRequests": limited,
        "Unavailable": error_response("The server is starting (Retry-After: 1), shutting down, or its database is unavailable."),
    })
}

/// `components.securitySchemes`.
pub(super) fn security_schemes() -> Value {
    json!({
        "bearerAuth": { "type": "http", "scheme": "bearer",
            "description": "A token of role read, ingest or admin (admin ⊇ ingest ⊇ read) configured with --tokens-file or SWARMLOC_TOKENS. \
                            Without any configured token the server accepts every request and listens on loopback only." },
        "tokenQuery": { "type": "apiKey", "in": "query", "name": "token",
            "description": "The same token as a query parameter, for browsers' WebSockets (URL-encode it). A WebSocket may instead offer the subprotocol `bearer.<token>`, which the server echoes." },
    })
}
