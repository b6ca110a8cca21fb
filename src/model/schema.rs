//! The JSON schemas of the fields that the ingestion API validates, built from the same constants
//! as the validation ([`check_id`](super::check_id), [`RSSI_MIN_DBM`](super::RSSI_MIN_DBM), ...):
//! the types of the API name them with `#[schema(schema_with = ...)]`, so the OpenAPI document
//! says what the server enforces and cannot drift from it.
//!
//! Two rules depend on the server, not on the value alone, and are marked with an extension that
//! `server::openapi` fills from the server's configuration: the time window
//! ([`TIME_WINDOW_EXT`], relative to the server's clock) and the site ([`SITE_EXT`]).

use serde_json::json;
use utoipa::openapi::Object;
use utoipa::openapi::extensions::Extensions;
use utoipa::openapi::schema::{ObjectBuilder, SchemaType, Type};

use super::{GAMMA_MAX, ID_PATTERN, MAX_COORD_M, MAX_ID_CHARS, RSSI_MAX_DBM, RSSI_MIN_DBM};

/// Extension of a time field: `{"future_margin_s": .., "max_age_s": ..}` of the server.
pub const TIME_WINDOW_EXT: &str = "x-swarmloc-time-window";
/// Extension of a coordinate: `{"radius_m": .., "center": "origin" | "nodes-median"}`.
pub const SITE_EXT: &str = "x-swarmloc-site";

fn ext(key: &str) -> Option<Extensions> {
    Some(Extensions::from_iter([(key.to_string(), json!(true))]))
}

fn id(what: &str) -> Object {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .min_length(Some(1))
        .max_length(Some(MAX_ID_CHARS))
        .pattern(Some(ID_PATTERN))
        .description(Some(format!(
            "{what} Non-empty, at most {MAX_ID_CHARS} characters, no comma, no double quote, no control \
             character, no white space at either end."
        )))
        .build()
}

/// A UAV id.
pub fn uav_id() -> Object {
    id("UAV id.")
}

/// A node id in a path or a declaration.
pub fn node_id() -> Object {
    id("Reference node id.")
}

/// The node of a report: an id of a node declared before (`PUT /api/v1/nodes/{node}`).
pub fn declared_node() -> Object {
    let mut o = id("Reference node id; the node must have been declared with PUT /api/v1/nodes/{node}.");
    o.extensions = Some(Extensions::from_iter([("x-swarmloc-declared-node".to_string(), json!(true))]));
    o
}

fn quiet(items: Object, description: &str) -> utoipa::openapi::schema::Array {
    utoipa::openapi::schema::ArrayBuilder::new()
        .schema_type(SchemaType::Array(vec![Type::Array, Type::Null]))
        .items(items)
        .description(Some(description))
        .build()
}

/// `quiet` of a report batch: declared nodes with nothing to send before `until`.
pub fn quiet_nodes() -> utoipa::openapi::schema::Array {
    quiet(
        declared_node(),
        "With until (required when quiet is an array): further nodes with nothing to send before it.",
    )
}

/// `quiet` of the other batches: further sources (UAVs of an imu or gps batch).
pub fn quiet_sources() -> utoipa::openapi::schema::Array {
    quiet(
        id("A source: a UAV of an imu or gps batch."),
        "With until (required when quiet is an array): further sources with nothing to send before it.",
    )
}

/// `quiet` of a positions batch: nothing (the batch is its node's only), empty or null.
pub fn quiet_empty() -> utoipa::openapi::schema::Array {
    let mut a = quiet(id("A source."), "Empty or null: a positions batch is for its node only.");
    a.max_items = Some(0);
    a
}

/// A time on the nodes' clock (Unix s), inside the server's time window.
pub fn time() -> Object {
    ObjectBuilder::new()
        .schema_type(Type::Number)
        .description(Some(
            "Unix time in seconds on the reference nodes' synchronised clock. Refused (422, reason `time`) when \
             more than the server's margin ahead of its clock or older than its horizon: see the extension \
             x-swarmloc-time-window.",
        ))
        .extensions(ext(TIME_WINDOW_EXT))
        .build()
}

/// The watermark of a batch (null or absent: none).
pub fn until_or_null() -> Object {
    ObjectBuilder::new()
        .schema_type(SchemaType::Array(vec![Type::Number, Type::Null]))
        .description(Some(
            "The sender has sent everything of this batch's sources before this time (Unix s): a watermark. Not \
             before the batch's newest item (reason `until_before_items`), and not ahead of the server's clock by \
             more than its margin (x-swarmloc-time-window).",
        ))
        .extensions(ext(TIME_WINDOW_EXT))
        .build()
}

/// A received signal strength (dBm).
pub fn rssi_dbm() -> Object {
    ObjectBuilder::new()
        .schema_type(Type::Number)
        .minimum(Some(RSSI_MIN_DBM))
        .maximum(Some(RSSI_MAX_DBM))
        .description(Some(format!("Received signal strength, dBm, {RSSI_MIN_DBM} to {RSSI_MAX_DBM}.")))
        .build()
}

/// A declared P0 (dBm at 1 m), or null.
pub fn p0_dbm() -> Object {
    ObjectBuilder::new()
        .schema_type(SchemaType::Array(vec![Type::Number, Type::Null]))
        .minimum(Some(RSSI_MIN_DBM))
        .maximum(Some(RSSI_MAX_DBM))
        .description(Some("RSS at 1 m, dBm, as calibrated; null or absent = to be estimated."))
        .build()
}

/// A declared path-loss exponent, or null.
pub fn gamma() -> Object {
    ObjectBuilder::new()
        .schema_type(SchemaType::Array(vec![Type::Number, Type::Null]))
        .exclusive_minimum(Some(0.0))
        .maximum(Some(GAMMA_MAX))
        .description(Some(format!("Path-loss exponent in (0, {GAMMA_MAX}]; null or absent = to be estimated.")))
        .build()
}

fn coordinate(description: &str, nullable: bool) -> Object {
    let b = ObjectBuilder::new();
    let b = if nullable {
        b.schema_type(SchemaType::Array(vec![Type::Number, Type::Null]))
    } else {
        b.schema_type(Type::Number)
    };
    b.minimum(Some(-MAX_COORD_M))
        .maximum(Some(MAX_COORD_M))
        .description(Some(format!(
            "{description} At most {MAX_COORD_M:e} m from 0, and inside the server's site (x-swarmloc-site; \
             reason `out_of_site`)."
        )))
        .extensions(ext(SITE_EXT))
        .build()
}

/// East, north, up (m) of a position inside the site.
pub fn east() -> Object {
    coordinate("East, m.", false)
}
pub fn north() -> Object {
    coordinate("North, m.", false)
}
pub fn up() -> Object {
    coordinate("Up, m.", false)
}
/// The same, null for a moving node.
pub fn east_or_null() -> Object {
    coordinate("East, m; null for a moving node.", true)
}
pub fn north_or_null() -> Object {
    coordinate("North, m; null for a moving node.", true)
}
pub fn up_or_null() -> Object {
    coordinate("Up, m; null for a moving node.", true)
}
