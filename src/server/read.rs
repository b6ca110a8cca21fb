//! Reading: `GET /api/v1/nodes`, `GET /api/v1/uavs`, `GET /api/v1/uavs/{uav}/track` (JSON, CSV,
//! GeoJSON or GPX) and `GET /healthz`.

use std::fmt::Write as _;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::error::{ApiError, AppQuery};
use super::live::FixOut;
use super::pipeline::UavStatus;
use crate::ingest::registry::NodeOut;

/// Largest track answered at once (ask again from the last `t` for more).
pub(crate) const MAX_TRACK_FIXES: i64 = 1_000_000;

#[utoipa::path(get, path = "/api/v1/nodes", operation_id = "getNodes", tag = "nodes",
    summary = "List the reference nodes with their status",
    responses((status = 200, description = "Every node.", body = Vec<NodeOut>)))]
pub(crate) async fn nodes(State(state): State<AppState>) -> Json<Vec<NodeOut>> {
    let mut nodes = state.registry.snapshot(&state.metrics);
    for n in &mut nodes {
        n.channel_estimate = state.engine_stats.channel_of(&n.node);
    }
    Json(nodes)
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct UavsQuery {
    /// Also list the UAVs heard that have no fix yet (as `{"uav", "status"}`).
    pub all: Option<bool>,
}

/// A UAV of `GET /api/v1/uavs`: its latest fix, or (with `all=true`) only its status.
#[derive(Debug, Serialize, ToSchema)]
#[serde(untagged)]
pub(crate) enum UavEntry {
    Fix(Box<UavFix>),
    NoFix(UavWithoutFix),
}

/// The latest fix of a UAV with what the engine last said about it.
#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct UavFix {
    #[serde(flatten)]
    pub fix: FixOut,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub status: Option<UavStatus>,
    /// The UAV's MAVLink system id, if it has one (`PUT /api/v1/uavs/{uav}`).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 254)]
    pub mavlink_sysid: Option<u8>,
}

/// A UAV heard that has never had a fix (listed with `all=true`).
#[derive(Debug, Serialize, ToSchema)]
#[serde(deny_unknown_fields)] // only for the schema: `additionalProperties: false` tells it from a fix
pub(crate) struct UavWithoutFix {
    #[schema(schema_with = crate::model::schema::uav_id)]
    pub uav: String,
    pub status: UavStatus,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 254)]
    pub mavlink_sysid: Option<u8>,
}

impl UavEntry {
    fn uav(&self) -> &str {
        match self {
            UavEntry::Fix(f) => &f.fix.uav,
            UavEntry::NoFix(n) => &n.uav,
        }
    }
}

/// `GET /api/v1/uavs`: the latest fix of each UAV (API version 1), each with its `status` (is
/// the last fix due given, and if not why; the whiteness check of its filter). With `all=true`,
/// also the UAVs that have never had a fix, as `{"uav", "status"}`.
#[utoipa::path(get, path = "/api/v1/uavs", operation_id = "getUavs", tag = "uavs",
    summary = "The latest fix of every UAV, with its status",
    description = "Latest fix per UAV, each with status (UavStatus); with all=true also {uav, status} for the UAVs heard that never had a fix.",
    params(UavsQuery),
    responses((status = 200, description = "One entry per UAV, by id.", body = Vec<UavEntry>)))]
pub(crate) async fn uavs(State(state): State<AppState>, AppQuery(q): AppQuery<UavsQuery>) -> Json<Vec<UavEntry>> {
    let status = state.engine_stats.uav_status.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    let mut out: Vec<UavEntry> = Vec::new();
    for f in state.live.latest().iter() {
        let uav = &f.fix.uav;
        let (status, mavlink_sysid) = (status.get(uav).cloned(), state.sysids.get(uav));
        out.push(UavEntry::Fix(Box::new(UavFix { fix: f.fix.clone(), status, mavlink_sysid })));
    }
    if q.all == Some(true) {
        let with_fix: std::collections::HashSet<String> = out.iter().map(|e| e.uav().to_owned()).collect();
        for (uav, s) in &status {
            if !with_fix.contains(uav) {
                let mavlink_sysid = state.sysids.get(uav);
                out.push(UavEntry::NoFix(UavWithoutFix { uav: uav.clone(), status: s.clone(), mavlink_sysid }));
            }
        }
    }
    out.sort_by(|a, b| a.uav().cmp(b.uav()));
    Json(out)
}

/// The track formats, in the order of the document.
pub(crate) const TRACK_FORMATS: [&str; 5] = ["json", "csv", "geojson", "geojson-local", "gpx"];

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct TrackQuery {
    /// Start of the window, Unix s (default: no bound).
    pub from: Option<f64>,
    /// End of the window, Unix s (default: no bound).
    pub to: Option<f64>,
    /// Answer format. geojson and gpx are WGS84 and need the server's origin (422 naming
    /// `format`, reason `no_origin`, otherwise); geojson-local is the ENU variant.
    #[param(value_type = Option<String>, schema_with = track_format_schema)]
    pub format: Option<String>,
    /// Most fixes answered, at least 1 (the first ones of the window; at most 1 000 000 whatever
    /// the limit: ask again from the last `t` for more).
    #[param(minimum = 1)]
    pub limit: Option<i64>,
}

fn track_format_schema() -> utoipa::openapi::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new().schema_type(Type::String).enum_values(Some(TRACK_FORMATS)).default(Some(json!("json"))).build()
}

#[utoipa::path(get, path = "/api/v1/uavs/{uav}/track", operation_id = "getTrack", tag = "uavs",
    summary = "The stored fixes of one UAV in a time window",
    params(super::ingest::UavPath, TrackQuery),
    responses(
        (status = 200, description = "The fixes in time order.", content(
            (Vec<FixOut> = "application/json", example = json!([])),
            (GeoJsonTrack = "application/geo+json"),
            (String = "text/csv"),
            (String = "application/gpx+xml"))),
        (status = 404, description = "No such UAV has been seen.", body = crate::ingest::rejection::ErrorBody)))]
pub(crate) async fn track(
    State(state): State<AppState>,
    Path(super::ingest::UavPath { uav }): Path<super::ingest::UavPath>,
    AppQuery(q): AppQuery<TrackQuery>,
) -> Result<Response, ApiError> {
    let from = q.from.unwrap_or(f64::NEG_INFINITY);
    let to = q.to.unwrap_or(f64::INFINITY);
    if from.is_nan() || to.is_nan() {
        return Err(ApiError::invalid_param("from", "from and to must be numbers (Unix seconds)", "invalid_value"));
    }
    if q.limit.is_some_and(|l| l < 1) {
        return Err(ApiError::invalid_param("limit", "must be at least 1", "invalid_value"));
    }
    let limit = q.limit.unwrap_or(MAX_TRACK_FIXES).min(MAX_TRACK_FIXES);
    let format = q.format.as_deref().unwrap_or("json");
    if !TRACK_FORMATS.contains(&format) {
        return Err(ApiError::invalid_param(
            "format",
            "must be json, csv, geojson, geojson-local or gpx",
            "invalid_value",
        ));
    }
    let origin = state.config.origin;
    if origin.is_none() && matches!(format, "geojson" | "gpx") {
        return Err(ApiError::invalid_param(
            "format",
            format!(
                "{format} coordinates are WGS84 latitude and longitude (RFC 7946, GPX 1.1), and this server has no \
                 WGS84 origin to convert its ENU metres with: start it with --origin lat,lon,alt, or ask \
                 format=geojson-local (ENU metres, documented in docs/API.md), json or csv"
            ),
            "no_origin",
        ));
    }
    let Some(rows) = state.store.track(&uav, from, to, limit).await? else {
        return Err(ApiError::NotFound(format!("no UAV named {uav:?} has been seen")));
    };
    let fixes: Vec<FixOut> = rows.iter().map(|r| FixOut::new(r, origin.as_ref())).collect();
    Ok(match format {
        "csv" => {
            ([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], to_csv(&fixes, origin.is_some())).into_response()
        }
        "geojson" | "geojson-local" => {
            let local = format == "geojson-local";
            let ct = if local { "application/json" } else { "application/geo+json" };
            ([(header::CONTENT_TYPE, ct)], Json(to_geojson(&uav, &fixes, local))).into_response()
        }
        "gpx" => ([(header::CONTENT_TYPE, "application/gpx+xml")], to_gpx(&uav, &fixes)).into_response(),
        _ => Json(fixes).into_response(),
    })
}

fn to_csv(fixes: &[FixOut], geo: bool) -> String {
    let mut s = String::from("t,uav,x,y,z,sxx,syy,szz,sxy,sxz,syz,method,links,gdop");
    s.push_str(if geo { ",lat,lon,alt" } else { "" });
    s.push_str(",vx,vy,vz,svxx,svyy,svzz,svxy,svxz,svyz\n");
    for f in fixes {
        let c = f.cov;
        let _ = write!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            f.t, f.uav, f.x, f.y, f.z, c[0], c[1], c[2], c[3], c[4], c[5], f.method, f.links, f.gdop
        );
        if geo {
            let o = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
            let _ = write!(s, ",{},{},{}", o(f.lat), o(f.lon), o(f.alt));
        }
        match (f.vel, f.vel_cov) {
            (Some(v), Some(c)) => {
                let _ = write!(s, ",{},{},{},{},{},{},{},{},{}", v[0], v[1], v[2], c[0], c[1], c[2], c[3], c[4], c[5]);
            }
            _ => s.push_str(",,,,,,,,,"),
        }
        s.push('\n');
    }
    s
}

/// A track as GeoJSON: a FeatureCollection of one LineString feature. `format=geojson`: RFC 7946,
/// WGS84 `[lon, lat, alt]`; `format=geojson-local`: ENU `[x, y, z]` metres with
/// `properties.crs = "local-enu"` (not RFC 7946).
#[derive(Debug, Serialize, ToSchema)]
#[schema(as = GeoJsonTrack)]
pub(crate) struct GeoJsonTrack {
    #[serde(rename = "type")]
    #[schema(value_type = String, pattern = "^FeatureCollection$")]
    kind: &'static str,
    #[schema(min_items = 1, max_items = 1)]
    features: [TrackFeature; 1],
}

#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct TrackFeature {
    #[serde(rename = "type")]
    #[schema(value_type = String, pattern = "^Feature$")]
    kind: &'static str,
    geometry: LineString,
    properties: TrackProperties,
}

#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct LineString {
    #[serde(rename = "type")]
    #[schema(value_type = String, pattern = "^LineString$")]
    kind: &'static str,
    /// `[lon, lat, alt]` (geojson) or `[x, y, z]` (geojson-local), one per fix.
    coordinates: Vec<[f64; 3]>,
}

#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct TrackProperties {
    uav: String,
    /// The time of each coordinate, ISO 8601 UTC.
    #[serde(rename = "coordTimes")]
    coord_times: Vec<String>,
    /// The time of each coordinate, Unix s (API version 1).
    times: Vec<f64>,
    /// `wgs84` or `local-enu`.
    #[schema(value_type = String)]
    crs: &'static str,
}

/// One LineString feature (RFC 7946): WGS84 `[lon, lat, alt]` coordinates, the fix times as
/// ISO 8601 UTC in `coordTimes` (the convention of GPX converters), as Unix seconds in `times`
/// (API version 1's name, kept). `local`: the documented variant for servers without an origin,
/// coordinates ENU `[x, y, z]` metres with `"crs": "local-enu"` — not RFC 7946 GeoJSON.
fn to_geojson(uav: &str, fixes: &[FixOut], local: bool) -> GeoJsonTrack {
    let coordinates: Vec<[f64; 3]> = fixes
        .iter()
        .filter_map(|f| match (local, f.lon, f.lat, f.alt) {
            (false, Some(lon), Some(lat), Some(alt)) => Some([lon, lat, alt]),
            (false, ..) => None,
            (true, ..) => Some([f.x, f.y, f.z]),
        })
        .collect();
    let used = |f: &&FixOut| local || f.lat.is_some();
    let times: Vec<f64> = fixes.iter().filter(used).map(|f| f.t).collect();
    let coord_times: Vec<String> = fixes.iter().filter(used).map(|f| super::utc::iso8601(f.t)).collect();
    GeoJsonTrack {
        kind: "FeatureCollection",
        features: [TrackFeature {
            kind: "Feature",
            geometry: LineString { kind: "LineString", coordinates },
            properties: TrackProperties {
                uav: uav.to_owned(),
                coord_times,
                times,
                crs: if local { "local-enu" } else { "wgs84" },
            },
        }],
    }
}

/// A GPX 1.1 track: one `<trk>` of one `<trkseg>`, a `<trkpt lat lon>` per fix with `<ele>`
/// (ellipsoidal metres: GPX does not say which height, so docs/API.md does) and `<time>`.
fn to_gpx(uav: &str, fixes: &[FixOut]) -> String {
    let mut s = String::from(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<gpx version=\"1.1\" creator=\"swarmloc\" \
         xmlns=\"http://www.topografix.com/GPX/1/1\">\n",
    );
    let _ = writeln!(s, "  <trk><name>{}</name><trkseg>", xml_escape(uav));
    for f in fixes {
        if let (Some(lat), Some(lon), Some(alt)) = (f.lat, f.lon, f.alt) {
            let _ = writeln!(
                s,
                "    <trkpt lat=\"{lat:.9}\" lon=\"{lon:.9}\"><ele>{alt:.3}</ele><time>{}</time></trkpt>",
                super::utc::iso8601(f.t)
            );
        }
    }
    s.push_str("  </trkseg></trk>\n</gpx>\n");
    s
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// The body of `GET /healthz`.
#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct Health {
    /// `ok` (200), `starting` or `unavailable` (503).
    #[schema(value_type = String, pattern = "^(ok|starting|unavailable)$")]
    status: &'static str,
    /// The database answers and its file is still there.
    database: bool,
    /// The last commit succeeded and none is overdue.
    writer: bool,
    /// Every engine shard is alive.
    engine: bool,
    /// Reports that arrived after their time had been processed.
    late_reports: u64,
    /// Fixes made since the start.
    fixes: u64,
    /// Why the server is not healthy (503 only).
    #[serde(skip_serializing_if = "Option::is_none")]
    reason: Option<String>,
}

/// `GET /healthz`: `200` when the database answers, its file is still there, the last commit
/// succeeded, no commit is overdue (`--commit-overdue-s`) and every engine shard is alive;
/// otherwise `503` with the `reason` (and `Retry-After` when the database is full).
#[utoipa::path(get, path = "/healthz", operation_id = "healthz", tag = "server",
    summary = "Health check",
    description = "200 when the database and the engine are up, the last commit succeeded and none is overdue; 503 names the reason.",
    responses((status = 200, description = "Healthy.", body = Health), (status = 503, description = "Not healthy, or starting.", body = Health)))]
pub(crate) async fn healthz(State(state): State<AppState>) -> Response {
    use crate::storage::writer::WriterProblem;
    let db = state.store.check().await.is_ok();
    let file = state.store.file_problem();
    let writer = state.writer.health().problem(Duration::from_secs_f64(state.config.commit_overdue_s));
    let s = &state.engine_stats;
    let engine = s.healthy(Duration::from_secs(5));
    let starting = !state.ingest.is_ready();
    let reason = if starting {
        Some("starting: the engine is resuming from the stored inputs of the last --resume-s; ingestion opens when it is done".to_string())
    } else if !db {
        Some("the database does not answer".to_string())
    } else if let Some(f) = &file {
        Some(f.clone())
    } else if let Some(w) = &writer {
        Some(w.to_string())
    } else if !engine {
        Some("an engine shard has stopped or is stuck".to_string())
    } else {
        None
    };
    let body = Health {
        status: if reason.is_none() {
            "ok"
        } else if starting {
            "starting"
        } else {
            "unavailable"
        },
        database: db && file.is_none(),
        writer: writer.is_none(),
        engine,
        late_reports: s.late.load(std::sync::atomic::Ordering::Relaxed),
        fixes: s.fixes.load(std::sync::atomic::Ordering::Relaxed),
        reason,
    };
    if body.reason.is_none() {
        return (StatusCode::OK, Json(body)).into_response();
    }
    let mut r = (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response();
    if starting {
        r.headers_mut().insert(header::RETRY_AFTER, 1.into());
    } else if writer == Some(WriterProblem::Full) {
        let s = crate::ingest::rejection::STORAGE_FULL_RETRY_AFTER_S;
        r.headers_mut().insert(header::RETRY_AFTER, s.into());
    }
    r
}
