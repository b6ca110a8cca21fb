//! Reading: `GET /api/v1/nodes`, `GET /api/v1/uavs`, `GET /api/v1/uavs/{uav}/track` (JSON, CSV,
//! GeoJSON or GPX) and `GET /healthz`.

use std::fmt::Write as _;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::json;

use super::AppState;
use super::error::{ApiError, AppQuery};
use super::live::FixOut;
use crate::ingest::registry::NodeOut;

/// Largest track answered at once (ask again from the last `t` for more).
pub(crate) const MAX_TRACK_FIXES: i64 = 1_000_000;

pub(crate) async fn nodes(State(state): State<AppState>) -> Json<Vec<NodeOut>> {
    let mut nodes = state.registry.snapshot(&state.metrics);
    for n in &mut nodes {
        n.channel_estimate = state.engine_stats.channel_of(&n.node);
    }
    Json(nodes)
}

#[derive(Debug, Deserialize)]
pub(crate) struct UavsQuery {
    /// `all=true`: also the UAVs heard that have no fix yet (entries without a position).
    pub all: Option<bool>,
}

/// `GET /api/v1/uavs`: the latest fix of each UAV (API version 1), each with its `status` (is
/// the last fix due given, and if not why; the whiteness check of its filter). With `all=true`,
/// also the UAVs that have never had a fix, as `{"uav", "status"}`.
pub(crate) async fn uavs(State(state): State<AppState>, AppQuery(q): AppQuery<UavsQuery>) -> Response {
    let status = state.engine_stats.uav_status.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    let mut out: Vec<(String, serde_json::Value)> = Vec::new();
    let mut with_fix = std::collections::HashSet::new();
    for f in state.live.latest().iter() {
        let mut v = serde_json::to_value(&f.fix).unwrap_or_default();
        if let Some(s) = status.get(&f.fix.uav) {
            v["status"] = json!(s);
        }
        with_fix.insert(f.fix.uav.clone());
        out.push((f.fix.uav.clone(), v));
    }
    if q.all == Some(true) {
        for (uav, s) in &status {
            if !with_fix.contains(uav) {
                out.push((uav.clone(), json!({ "uav": uav, "status": s })));
            }
        }
    }
    for (uav, v) in &mut out {
        if let Some(s) = state.sysids.get(uav) {
            v["mavlink_sysid"] = json!(s);
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Json(out.into_iter().map(|(_, v)| v).collect::<Vec<_>>()).into_response()
}

#[derive(Debug, Deserialize)]
pub(crate) struct TrackQuery {
    pub from: Option<f64>,
    pub to: Option<f64>,
    pub format: Option<String>,
    pub limit: Option<i64>,
}

pub(crate) async fn track(
    State(state): State<AppState>,
    Path(uav): Path<String>,
    AppQuery(q): AppQuery<TrackQuery>,
) -> Result<Response, ApiError> {
    let from = q.from.unwrap_or(f64::NEG_INFINITY);
    let to = q.to.unwrap_or(f64::INFINITY);
    if from.is_nan() || to.is_nan() {
        return Err(ApiError::invalid_param("from", "from and to must be numbers (Unix seconds)", "invalid_value"));
    }
    let limit = q.limit.unwrap_or(MAX_TRACK_FIXES).clamp(1, MAX_TRACK_FIXES);
    let format = q.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "csv" | "geojson" | "geojson-local" | "gpx") {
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

/// One LineString feature (RFC 7946): WGS84 `[lon, lat, alt]` coordinates, the fix times as
/// ISO 8601 UTC in `coordTimes` (the convention of GPX converters), as Unix seconds in `times`
/// (API version 1's name, kept). `local`: the documented variant for servers without an origin,
/// coordinates ENU `[x, y, z]` metres with `"crs": "local-enu"` — not RFC 7946 GeoJSON.
fn to_geojson(uav: &str, fixes: &[FixOut], local: bool) -> serde_json::Value {
    let coords: Vec<[f64; 3]> = fixes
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
    json!({
        "type": "FeatureCollection",
        "features": [{
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": coords},
            "properties": {
                "uav": uav,
                "coordTimes": coord_times,
                "times": times,
                "crs": if local { "local-enu" } else { "wgs84" },
            },
        }],
    })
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

/// `GET /healthz`: `200` when the database answers, its file is still there, the last commit
/// succeeded, no commit is overdue (`--commit-overdue-s`) and every engine shard is alive;
/// otherwise `503` with the `reason` (and `Retry-After` when the database is full).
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
    let mut body = json!({
        "status": if reason.is_none() { "ok" } else if starting { "starting" } else { "unavailable" },
        "database": db && file.is_none(),
        "writer": writer.is_none(),
        "engine": engine,
        "late_reports": s.late.load(std::sync::atomic::Ordering::Relaxed),
        "fixes": s.fixes.load(std::sync::atomic::Ordering::Relaxed),
    });
    let Some(reason) = reason else { return (StatusCode::OK, Json(body)).into_response() };
    body["reason"] = json!(reason);
    let mut r = (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response();
    if starting {
        r.headers_mut().insert(header::RETRY_AFTER, 1.into());
    } else if writer == Some(WriterProblem::Full) {
        let s = crate::ingest::rejection::STORAGE_FULL_RETRY_AFTER_S;
        r.headers_mut().insert(header::RETRY_AFTER, s.into());
    }
    r
}
