//! Ingestion over REST (`POST /api/v1/reports`, `/imu`, `/gps`, `/nodes/{node}/positions`,
//! `PUT /api/v1/nodes/{node}`): the bodies are parsed here and submitted to the transport-neutral
//! ingest service (`crate::ingest`), which validates the whole batch and commits it; the answer
//! is `200 {"accepted": N}` once committed, or the rejection with its HTTP status.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use serde::Deserialize;

use super::AppState;
use super::error::{ApiError, AppJson};
use crate::ingest::registry::NodeOut;
use crate::ingest::rejection::objects;
use crate::ingest::{Accepted, BatchId, PositionIn, Rejection, Submission, Until};
use crate::model::{GpsFix, ImuSample, NodeSpec, RssiReport};

/// Every ingest body may carry `until`: see `crate::ingest`.
#[derive(Debug, Deserialize)]
pub struct ReportsBody {
    #[serde(deserialize_with = "objects")]
    pub reports: Vec<RssiReport>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

#[derive(Debug, Deserialize)]
pub struct ImuBody {
    #[serde(deserialize_with = "objects")]
    pub imu: Vec<ImuSample>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

#[derive(Debug, Deserialize)]
pub struct GpsBody {
    #[serde(deserialize_with = "objects")]
    pub gps: Vec<GpsFix>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

#[derive(Debug, Deserialize)]
pub struct PositionsBody {
    #[serde(deserialize_with = "objects")]
    pub positions: Vec<PositionIn>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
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

impl ReportsBody {
    /// The submission this body carries (REST, MQTT).
    pub fn submission(self) -> Result<Submission, Rejection> {
        Ok(Submission::Reports { items: self.reports, until: Until::from_fields(self.until, self.quiet)? })
    }
}

impl ImuBody {
    pub fn submission(self) -> Result<Submission, Rejection> {
        Ok(Submission::Imu { items: self.imu, until: Until::from_fields(self.until, self.quiet)? })
    }
}

impl GpsBody {
    pub fn submission(self) -> Result<Submission, Rejection> {
        Ok(Submission::Gps { items: self.gps, until: Until::from_fields(self.until, self.quiet)? })
    }
}

impl PositionsBody {
    /// The submission of `node`'s positions.
    pub fn submission(self, node: String) -> Result<Submission, Rejection> {
        Ok(Submission::Positions { node, items: self.positions, until: Until::from_fields(self.until, self.quiet)? })
    }
}

/// The header that may carry a batch id instead of the body's `batch_id`.
pub const IDEMPOTENCY_KEY: &str = "idempotency-key";

/// Submit what a body carries under its batch id (body `batch_id` or `Idempotency-Key`); a body
/// that carries no valid submission is counted like any refusal.
async fn submit(
    state: &AppState,
    headers: &HeaderMap,
    batch_id: Option<String>,
    s: Result<Submission, Rejection>,
) -> Result<Json<Accepted>, ApiError> {
    let r = s.and_then(|s| {
        let header = match headers.get(IDEMPOTENCY_KEY).map(|v| v.to_str()) {
            None => None,
            Some(Ok(v)) => Some(v.to_owned()),
            Some(Err(_)) => {
                return Err(Rejection::invalid(
                    None,
                    "Idempotency-Key",
                    "must be 1 to 128 printable ASCII characters",
                    "invalid_batch_id",
                ));
            }
        };
        Ok((s, BatchId::from_parts(batch_id, header)?))
    });
    let (s, id) = r.inspect_err(|e| state.ingest.count_rejection(e, 1))?;
    Ok(Json(state.ingest.submit_with_id(s, id).await?))
}

pub async fn post_reports(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<ReportsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

pub async fn post_imu(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<ImuBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

pub async fn post_gps(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<GpsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

pub async fn post_positions(
    State(state): State<AppState>,
    Path(node): Path<String>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<PositionsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission(node)).await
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
    state.ingest.declare_node(spec.clone(), partial).await?;
    state
        .ingest
        .registry()
        .snapshot(&state.metrics)
        .into_iter()
        .find(|n| n.node == spec.node)
        .map(Json)
        .ok_or_else(|| ApiError::Rejected(Rejection::Internal("node vanished from the registry".into())))
}
