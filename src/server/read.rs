//! Reading: `GET /api/v1/nodes`, `GET /api/v1/uavs`, `GET /api/v1/uavs/{uav}/track` (JSON, CSV
//! or GeoJSON) and `GET /healthz`.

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
pub const MAX_TRACK_FIXES: i64 = 1_000_000;

pub async fn nodes(State(state): State<AppState>) -> Json<Vec<NodeOut>> {
    let mut nodes = state.registry.snapshot(&state.metrics);
    for n in &mut nodes {
        n.channel_estimate = state.engine_stats.channel_of(&n.node);
    }
    Json(nodes)
}

#[derive(Debug, Deserialize)]
pub struct UavsQuery {
    /// `all=true`: also the UAVs heard that have no fix yet (entries without a position).
    pub all: Option<bool>,
}

/// `GET /api/v1/uavs`: the latest fix of each UAV (API version 1), each with its `status` (is
/// the last fix due given, and if not why; the whiteness check of its filter). With `all=true`,
/// also the UAVs that have never had a fix, as `{"uav", "status"}`.
pub async fn uavs(State(state): State<AppState>, AppQuery(q): AppQuery<UavsQuery>) -> Response {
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
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Json(out.into_iter().map(|(_, v)| v).collect::<Vec<_>>()).into_response()
}

#[derive(Debug, Deserialize)]
pub struct TrackQuery {
    pub from: Option<f64>,
    pub to: Option<f64>,
    pub format: Option<String>,
    pub limit: Option<i64>,
}

pub async fn track(
    State(state): State<AppState>,
    Path(uav): Path<String>,
    AppQuery(q): AppQuery<TrackQuery>,
) -> Result<Response, ApiError> {
    let from = q.from.unwrap_or(f64::NEG_INFINITY);
    let to = q.to.unwrap_or(f64::INFINITY);
    if from.is_nan() || to.is_nan() {
        return Err(ApiError::invalid(None, "from", "from and to must be numbers (Unix seconds)", "invalid_value"));
    }
    let limit = q.limit.unwrap_or(MAX_TRACK_FIXES).clamp(1, MAX_TRACK_FIXES);
    let format = q.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "csv" | "geojson") {
        return Err(ApiError::invalid(None, "format", "must be json, csv or geojson", "invalid_value"));
    }
    let Some(rows) = state.store.track(&uav, from, to, limit).await? else {
        return Err(ApiError::NotFound(format!("no UAV named {uav:?} has been seen")));
    };
    let origin = state.config.origin;
    let fixes: Vec<FixOut> = rows.iter().map(|r| FixOut::new(r, origin.as_ref())).collect();
    Ok(match format {
        "csv" => {
            ([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], to_csv(&fixes, origin.is_some())).into_response()
        }
        "geojson" => ([(header::CONTENT_TYPE, "application/geo+json")], Json(to_geojson(&uav, &fixes))).into_response(),
        _ => Json(fixes).into_response(),
    })
}

fn to_csv(fixes: &[FixOut], geo: bool) -> String {
    let mut s = String::from("t,uav,x,y,z,sxx,syy,szz,sxy,sxz,syz,method,links,gdop");
    s.push_str(if geo { ",lat,lon,alt\n" } else { "\n" });
    for f in fixes {
        let c = f.cov;
        let _ = write!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            f.t, f.uav, f.x, f.y, f.z, c[0], c[1], c[2], c[3], c[4], c[5], f.method, f.links, f.gdop
        );
        if let (Some(lat), Some(lon), Some(alt)) = (f.lat, f.lon, f.alt) {
            let _ = write!(s, ",{lat},{lon},{alt}");
        }
        s.push('\n');
    }
    s
}

/// One LineString feature. With an origin the coordinates are WGS84 `[lon, lat, alt]` as GeoJSON
/// requires; without one they are local ENU `[x, y, z]` metres (property `"crs": "local-enu"`).
fn to_geojson(uav: &str, fixes: &[FixOut]) -> serde_json::Value {
    let geo = fixes.first().is_some_and(|f| f.lat.is_some());
    let coords: Vec<[f64; 3]> = fixes
        .iter()
        .map(|f| match (f.lon, f.lat, f.alt) {
            (Some(lon), Some(lat), Some(alt)) => [lon, lat, alt],
            _ => [f.x, f.y, f.z],
        })
        .collect();
    let times: Vec<f64> = fixes.iter().map(|f| f.t).collect();
    json!({
        "type": "FeatureCollection",
        "features": [{
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": coords},
            "properties": {"uav": uav, "times": times, "crs": if geo { "wgs84" } else { "local-enu" }},
        }],
    })
}

/// `GET /healthz`: `200` when the database answers, its file is still there, the last commit
/// succeeded, no commit is overdue (`--commit-overdue-s`) and every engine shard is alive;
/// otherwise `503` with the `reason` (and `Retry-After` when the database is full).
pub async fn healthz(State(state): State<AppState>) -> Response {
    use crate::storage::writer::WriterProblem;
    let db = state.store.check().await.is_ok();
    let file = state.store.file_problem();
    let writer = state.writer.health().problem(Duration::from_secs_f64(state.config.commit_overdue_s));
    let s = &state.engine_stats;
    let engine = s.healthy(Duration::from_secs(5));
    let reason = if !db {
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
        "status": if reason.is_none() { "ok" } else { "unavailable" },
        "database": db && file.is_none(),
        "writer": writer.is_none(),
        "engine": engine,
        "late_reports": s.late.load(std::sync::atomic::Ordering::Relaxed),
        "fixes": s.fixes.load(std::sync::atomic::Ordering::Relaxed),
    });
    let Some(reason) = reason else { return (StatusCode::OK, Json(body)).into_response() };
    body["reason"] = json!(reason);
    let mut r = (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response();
    if writer == Some(WriterProblem::Full) {
        let s = crate::ingest::rejection::STORAGE_FULL_RETRY_AFTER_S;
        r.headers_mut().insert(header::RETRY_AFTER, s.into());
    }
    r
}
