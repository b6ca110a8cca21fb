//! Ingestion over REST (`POST /api/v1/reports`, `/imu`, `/gps`, `/nodes/{node}/positions`,
//! `PUT /api/v1/nodes/{node}`): parse, validate the whole batch, commit through the group-commit
//! writer, answer `200 {"accepted": N}` only once committed. The same functions serve the
//! WebSocket ingestion (`ingest_ws.rs`).

use axum::Json;
use axum::extract::{Path, State};
use serde::{Deserialize, Serialize};

use super::AppState;
use super::error::{ApiError, AppJson};
use super::registry::{NodeOut, newest_position};
use super::validate::{self, TimeRule};
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};
use crate::storage::{Batch, NodeRecord};

#[derive(Debug, Deserialize)]
pub struct ReportsBody {
    pub reports: Vec<RssiReport>,
}

#[derive(Debug, Deserialize)]
pub struct ImuBody {
    pub imu: Vec<ImuSample>,
}

#[derive(Debug, Deserialize)]
pub struct GpsBody {
    pub gps: Vec<GpsFix>,
}

/// A position of a moving node, as posted (the node is in the path or the frame).
#[derive(Debug, Clone, Deserialize)]
pub struct PositionIn {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Deserialize)]
pub struct PositionsBody {
    pub positions: Vec<PositionIn>,
}

/// `PUT /api/v1/nodes/{node}`: x, y, z all null (or absent) for a moving node.
#[derive(Debug, Deserialize)]
pub struct NodeBody {
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub z: Option<f64>,
    pub p0_dbm: Option<f64>,
    pub gamma: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct Accepted {
    pub accepted: usize,
}

/// Server clock, Unix seconds.
pub fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn rule(state: &AppState) -> TimeRule {
    TimeRule { now: now(), future_margin_s: state.config.future_margin_s, max_age_s: state.config.max_age_s }
}

fn rejected<T>(state: &AppState, n: usize, r: Result<T, ApiError>) -> Result<T, ApiError> {
    if let Err(e) = &r {
        state.metrics.reports_rejected(e.reason(), n.max(1) as u64);
    }
    r
}

async fn commit(state: &AppState, batch: Batch) -> Result<usize, ApiError> {
    let n = batch.rows();
    if n == 0 {
        return Ok(0);
    }
    state.writer.commit(batch).await?;
    state.metrics.reports_accepted(n as u64);
    Ok(n)
}

pub async fn reports(state: &AppState, items: Vec<RssiReport>) -> Result<usize, ApiError> {
    let known = state.registry.known_all(items.iter().map(|r| r.node.as_str()));
    rejected(state, items.len(), validate::reports(&items, &rule(state), known))?;
    commit(state, Batch::Reports(items)).await
}

pub async fn imu(state: &AppState, items: Vec<ImuSample>) -> Result<usize, ApiError> {
    rejected(state, items.len(), validate::imu(&items, &rule(state)))?;
    commit(state, Batch::Imu(items)).await
}

pub async fn gps(state: &AppState, items: Vec<GpsFix>) -> Result<usize, ApiError> {
    rejected(state, items.len(), validate::gps(&items, &rule(state)))?;
    commit(state, Batch::Gps(items)).await
}

pub async fn positions(state: &AppState, node: String, items: Vec<PositionIn>) -> Result<usize, ApiError> {
    if let Err(p) = validate::check_id(&node) {
        return rejected(state, items.len(), Err(ApiError::invalid(None, "node", p, "invalid_id")));
    }
    let items: Vec<NodePosition> =
        items.into_iter().map(|p| NodePosition { t: p.t, node: node.clone(), x: p.x, y: p.y, z: p.z }).collect();
    let known = state.registry.lookup(&node);
    rejected(state, items.len(), validate::positions(&items, &rule(state), known))?;
    let newest = newest_position(items.iter().map(|p| (p.t, [p.x, p.y, p.z])));
    let n = commit(state, Batch::NodePositions(items)).await?;
    // Committed: `GET /api/v1/nodes` shows it from now on (read-your-writes for the poster).
    if let Some((t, pos)) = newest {
        state.registry.moved(&node, t, pos);
    }
    Ok(n)
}

pub async fn post_reports(
    State(state): State<AppState>,
    AppJson(body): AppJson<ReportsBody>,
) -> Result<Json<Accepted>, ApiError> {
    Ok(Json(Accepted { accepted: reports(&state, body.reports).await? }))
}

pub async fn post_imu(
    State(state): State<AppState>,
    AppJson(body): AppJson<ImuBody>,
) -> Result<Json<Accepted>, ApiError> {
    Ok(Json(Accepted { accepted: imu(&state, body.imu).await? }))
}

pub async fn post_gps(
    State(state): State<AppState>,
    AppJson(body): AppJson<GpsBody>,
) -> Result<Json<Accepted>, ApiError> {
    Ok(Json(Accepted { accepted: gps(&state, body.gps).await? }))
}

pub async fn post_positions(
    State(state): State<AppState>,
    Path(node): Path<String>,
    AppJson(body): AppJson<PositionsBody>,
) -> Result<Json<Accepted>, ApiError> {
    Ok(Json(Accepted { accepted: positions(&state, node, body.positions).await? }))
}

/// `PUT /api/v1/nodes/{node}`: declare or replace a node; answers the stored node.
pub async fn put_node(
    State(state): State<AppState>,
    Path(node): Path<String>,
    AppJson(b): AppJson<NodeBody>,
) -> Result<Json<NodeOut>, ApiError> {
    let (pos, partial) = match (b.x, b.y, b.z) {
        (Some(x), Some(y), Some(z)) => (Some([x, y, z]), false),
        (None, None, None) => (None, false),
        _ => (None, true),
    };
    let spec = NodeSpec { node, pos, p0_dbm: b.p0_dbm, gamma: b.gamma };
    rejected(&state, 1, validate::node(&spec, partial))?;
    state.writer.commit(Batch::Node(spec.clone())).await?;
    let record = NodeRecord::from_spec(&spec);
    state.registry.upsert(record);
    let out = state
        .registry
        .snapshot(&state.metrics)
        .into_iter()
        .find(|n| n.node == spec.node)
        .ok_or_else(|| ApiError::Internal("node vanished from the registry".into()))?;
    Ok(Json(out))
}
