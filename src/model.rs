//! Plain data records shared by every layer: the fields of `docs/TRACE_FORMAT.md`, which are also the
//! JSON fields of the ingestion API (`docs/API.md`). No behaviour lives here.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub mod schema;

/// A reference node as declared in `nodes.csv` or `PUT /api/v1/nodes/{node}`.
///
/// `pos` is `None` for a node that moves (its positions arrive as [`NodePosition`]s).
/// `p0_dbm` (RSS at 1 m) and `gamma` (path-loss exponent) are `None` when not calibrated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeSpec {
    pub node: String,
    pub pos: Option<[f64; 3]>,
    pub p0_dbm: Option<f64>,
    pub gamma: Option<f64>,
}

/// Longest node or UAV id, in characters (Unicode scalar values, as JSON Schema's `maxLength`
/// counts them).
pub const MAX_ID_CHARS: usize = 64;
/// The id rule of [`check_id`] as an ECMA-262 pattern (the OpenAPI document's): no comma, no
/// double quote, no control character (Unicode Cc), no white space (Unicode White_Space) at
/// either end. A test holds the two together.
pub const ID_PATTERN: &str = "^[^,\"\\u0000-\\u001f\\u007f-\\u009f \\u00a0\\u1680\\u2000-\\u200a\\u2028\\u2029\\u202f\\u205f\\u3000]\
                              ([^,\"\\u0000-\\u001f\\u007f-\\u009f]*\
                              [^,\"\\u0000-\\u001f\\u007f-\\u009f \\u00a0\\u1680\\u2000-\\u200a\\u2028\\u2029\\u202f\\u205f\\u3000])?$";
/// Accepted RSS range (dBm), for reports and a node's P0.
pub const RSSI_MIN_DBM: f64 = -130.0;
pub const RSSI_MAX_DBM: f64 = 20.0;
/// No coordinate of any local frame is farther than this (m) from its 0, coordinate by
/// coordinate: beyond the Earth's radius, whatever the frame (ENU, a map grid, ECEF).
pub const MAX_COORD_M: f64 = 1e7;
/// Largest accepted path-loss exponent (free space is 2, dense indoor rarely above 6).
pub const GAMMA_MAX: f64 = 10.0;

/// Why `id` is not a valid node or UAV id, if it is not. This is the one id rule: every ingest
/// route (REST, WebSocket, MQTT), live subscriptions, the trace reader and writer, the nodes file
/// and `export` apply it, so that whatever the server accepts can be exported and read back as the
/// same text. A valid id is non-empty, at most [`MAX_ID_CHARS`] characters, has no comma and no double
/// quote (the trace format is CSV without quoting, and other CSV readers take `"` as quoting), no
/// control characters (line breaks, tabs), and no white space at either end (the trace reader
/// trims values, so `" u1"` would come back as `"u1"`, another UAV).
pub fn check_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("must not be empty".into());
    }
    let chars = id.chars().count();
    if chars > MAX_ID_CHARS {
        return Err(format!("must be at most {MAX_ID_CHARS} characters (is {chars})"));
    }
    if id.contains(',') {
        return Err("must not contain a comma".into());
    }
    if id.contains('"') {
        return Err("must not contain a double quote".into());
    }
    if id.chars().any(char::is_control) {
        return Err("must not contain control characters".into());
    }
    if id.starts_with(char::is_whitespace) || id.ends_with(char::is_whitespace) {
        return Err("must not begin or end with white space".into());
    }
    Ok(())
}

/// One problem of a node declaration: the field (`node`, `x`, `y`, `z`, `p0_dbm`, `gamma`) and why.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecProblem {
    pub field: &'static str,
    pub problem: String,
}

impl NodeSpec {
    /// Every problem of this declaration, under the one set of node rules that the routes, the
    /// trace reader, the nodes file, `export` and the engine all apply: a valid id ([`check_id`]),
    /// a finite position, P0 within [`RSSI_MIN_DBM`]…[`RSSI_MAX_DBM`], 0 < γ ≤ [`GAMMA_MAX`].
    pub fn problems(&self) -> Vec<SpecProblem> {
        let mut out = Vec::new();
        if let Err(problem) = check_id(&self.node) {
            out.push(SpecProblem { field: "node", problem });
        }
        if let Some(pos) = self.pos {
            for (field, v) in ["x", "y", "z"].into_iter().zip(pos) {
                if !v.is_finite() {
                    out.push(SpecProblem { field, problem: "must be a finite number".into() });
                }
            }
        }
        if let Some(v) = self.p0_dbm
            && !(v.is_finite() && (RSSI_MIN_DBM..=RSSI_MAX_DBM).contains(&v))
        {
            out.push(SpecProblem {
                field: "p0_dbm",
                problem: format!("{v} must be between {RSSI_MIN_DBM} and {RSSI_MAX_DBM} dBm, or empty"),
            });
        }
        if let Some(g) = self.gamma
            && !(g.is_finite() && g > 0.0 && g <= GAMMA_MAX)
        {
            out.push(SpecProblem {
                field: "gamma",
                problem: format!("{g} must be a number in (0, {GAMMA_MAX}], or empty"),
            });
        }
        out
    }
}

/// One received message: node `node` heard UAV `uav` at time `t` with strength `rssi_dbm`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(example = json!({ "t": 1765620000.1, "uav": "uav-1", "node": "gs-a", "rssi_dbm": -71 }))]
pub struct RssiReport {
    #[schema(schema_with = schema::time)]
    pub t: f64,
    #[schema(schema_with = schema::uav_id)]
    pub uav: String,
    #[schema(schema_with = schema::declared_node)]
    pub node: String,
    #[schema(schema_with = schema::rssi_dbm)]
    pub rssi_dbm: f64,
}

/// The UAV's own inertial estimate: ENU velocity (m/s) and optional barometric altitude (m, ENU z).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ImuSample {
    #[schema(schema_with = schema::time)]
    pub t: f64,
    #[schema(schema_with = schema::uav_id)]
    pub uav: String,
    /// East velocity, m/s.
    pub vx: f64,
    /// North velocity, m/s.
    pub vy: f64,
    /// Up velocity, m/s.
    pub vz: f64,
    /// Barometric altitude in the ENU frame, m; null or absent when unknown.
    pub alt: Option<f64>,
}

/// A trusted position of a UAV (its GPS still works), ENU metres: what the `tight` filter
/// calibrates the nodes' channels against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GpsFix {
    #[schema(schema_with = schema::time)]
    pub t: f64,
    #[schema(schema_with = schema::uav_id)]
    pub uav: String,
    #[schema(schema_with = schema::east)]
    pub x: f64,
    #[schema(schema_with = schema::north)]
    pub y: f64,
    #[schema(schema_with = schema::up)]
    pub z: f64,
}

/// A position of a moving reference node at time `t` (ENU metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodePosition {
    pub t: f64,
    pub node: String,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// WGS84 origin of the local ENU frame, from `trace.json` or the server configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Origin {
    pub lat: f64,
    pub lon: f64,
    pub alt: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_set_of_node_rules() {
        let ok = NodeSpec { node: "gs-a".into(), pos: Some([0.0, 1.0, 2.0]), p0_dbm: Some(-40.0), gamma: Some(2.1) };
        assert!(ok.problems().is_empty());
        assert!(NodeSpec { pos: None, p0_dbm: None, gamma: None, ..ok.clone() }.problems().is_empty());
        let bad =
            NodeSpec { node: "a,b".into(), pos: Some([0.0, f64::NAN, 0.0]), p0_dbm: Some(-200.0), gamma: Some(12.0) };
        let fields: Vec<&str> = bad.problems().iter().map(|p| p.field).collect();
        assert_eq!(fields, vec!["node", "y", "p0_dbm", "gamma"]);
        for g in [0.0, -1.0, f64::INFINITY, 10.000_001] {
            assert_eq!(NodeSpec { gamma: Some(g), ..ok.clone() }.problems()[0].field, "gamma", "{g}");
        }
        assert!(NodeSpec { gamma: Some(10.0), ..ok }.problems().is_empty());
    }
}
