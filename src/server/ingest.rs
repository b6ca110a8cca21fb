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
pub(crate) struct ReportsBody {
    #[serde(deserialize_with = "objects")]
    pub reports: Vec<RssiReport>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct ImuBody {
    #[serde(deserialize_with = "objects")]
    pub imu: Vec<ImuSample>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct GpsBody {
    #[serde(deserialize_with = "objects")]
    pub gps: Vec<GpsFix>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct PositionsBody {
    #[serde(deserialize_with = "objects")]
    pub positions: Vec<PositionIn>,
    pub until: Option<f64>,
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): `crate::ingest::BatchId`.
    pub batch_id: Option<String>,
}

/// `PUT /api/v1/nodes/{node}`: x, y, z all null (or absent) for a moving node; or, on a server
/// with a WGS84 origin, `lat`, `lon`, `alt` (degrees, ellipsoidal metres) instead of x, y, z.
#[derive(Debug, Deserialize)]
pub(crate) struct NodeBody {
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub z: Option<f64>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub alt: Option<f64>,
    pub p0_dbm: Option<f64>,
    pub gamma: Option<f64>,
}

impl ReportsBody {
    /// The submission this body carries (REST, MQTT).
    pub(crate) fn submission(self) -> Result<Submission, Rejection> {
        Ok(Submission::Reports { items: self.reports, until: Until::from_fields(self.until, self.quiet)? })
    }
}

impl ImuBody {
    pub(crate) fn submission(self) -> Result<Submission, Rejection> {
        Ok(Submission::Imu { items: self.imu, until: Until::from_fields(self.until, self.quiet)? })
    }
}

impl GpsBody {
    pub(crate) fn submission(self) -> Result<Submission, Rejection> {
        Ok(Submission::Gps { items: self.gps, until: Until::from_fields(self.until, self.quiet)? })
    }
}

impl PositionsBody {
    /// The submission of `node`'s positions.
    pub(crate) fn submission(self, node: String) -> Result<Submission, Rejection> {
        Ok(Submission::Positions { node, items: self.positions, until: Until::from_fields(self.until, self.quiet)? })
    }
}

/// The header that may carry a batch id instead of the body's `batch_id`.
pub(crate) const IDEMPOTENCY_KEY: &str = "idempotency-key";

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

pub(crate) async fn post_reports(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<ReportsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

pub(crate) async fn post_imu(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<ImuBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

pub(crate) async fn post_gps(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<GpsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

pub(crate) async fn post_positions(
    State(state): State<AppState>,
    Path(node): Path<String>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<PositionsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission(node)).await
}

/// `PUT /api/v1/nodes/{node}`: declare or replace a node; answers the stored node.
pub(crate) async fn put_node(
    State(state): State<AppState>,
    Path(node): Path<String>,
    AppJson(b): AppJson<NodeBody>,
) -> Result<Json<NodeOut>, ApiError> {
    let geo = node_geo(&b, state.config.origin.as_ref()).inspect_err(|e| {
        if let ApiError::Rejected(r) = e {
            state.ingest.count_rejection(r, 1);
        }
    })?;
    let (pos, partial) = match (b.x, b.y, b.z, geo) {
        (_, _, _, Some(enu)) => (Some(enu), false),
        (Some(x), Some(y), Some(z), None) => (Some([x, y, z]), false),
        (None, None, None, None) => (None, false),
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

/// The ENU position of a node declared by `lat`, `lon`, `alt`, if it is: all three given, no
/// x, y, z beside them, valid WGS84 values and a server with an origin to convert them from.
fn node_geo(b: &NodeBody, origin: Option<&crate::model::Origin>) -> Result<Option<[f64; 3]>, ApiError> {
    use crate::estimation::geodesy::{check_wgs84, wgs84_to_enu};
    let given = [("lat", b.lat), ("lon", b.lon), ("alt", b.alt)];
    if given.iter().all(|(_, v)| v.is_none()) {
        return Ok(None);
    }
    let invalid = |field: &str, problem: String| ApiError::invalid(None, field, problem, "invalid_value");
    let first = given.iter().find(|(_, v)| v.is_some()).map_or("lat", |(f, _)| *f);
    if b.x.is_some() || b.y.is_some() || b.z.is_some() {
        return Err(invalid(first, "give either x, y, z (ENU metres) or lat, lon, alt (WGS84), not both".into()));
    }
    if let Some((missing, _)) = given.iter().find(|(_, v)| v.is_none()) {
        return Err(invalid(missing, "lat, lon and alt must all be given (alt: ellipsoidal metres)".into()));
    }
    let Some(origin) = origin else {
        return Err(invalid(
            first,
            "this server has no WGS84 origin (serve --origin lat,lon,alt), so a position in latitude and \
             longitude cannot be placed: declare x, y, z in ENU metres or start the server with an origin"
                .into(),
        ));
    };
    let (lat, lon, alt) = (b.lat.unwrap_or_default(), b.lon.unwrap_or_default(), b.alt.unwrap_or_default());
    check_wgs84(lat, lon, alt).map_err(|(field, problem)| invalid(field, problem))?;
    Ok(Some(wgs84_to_enu(origin, lat, lon, alt)))
}

/// `PUT /api/v1/uavs/{uav}`: `{"mavlink_sysid": N}` (1…254) sends the UAV's fixes to its
/// autopilot over MAVLink (`--mavlink-out`); `null` stops that. One UAV per system id.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct UavBody {
    pub mavlink_sysid: Option<serde_json::Value>,
}

pub(crate) async fn put_uav(
    State(state): State<AppState>,
    Path(uav): Path<String>,
    AppJson(b): AppJson<UavBody>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let invalid = |field: &str, problem: String| ApiError::invalid(None, field, problem, "invalid_value");
    let r = async {
        crate::model::check_id(&uav).map_err(|p| invalid("uav", format!("the UAV id in the path {p}")))?;
        let sysid = match b.mavlink_sysid {
            None => return Err(invalid("mavlink_sysid", "is required (a MAVLink system id 1…254, or null)".into())),
            Some(serde_json::Value::Null) => None,
            Some(v) => Some(v.as_u64().filter(|n| (1..=254).contains(n)).map(|n| n as u8).ok_or_else(|| {
                invalid("mavlink_sysid", format!("{v} must be a MAVLink system id, an integer 1…254 (or null)"))
            })?),
        };
        let _change = state.sysids.lock().await;
        if let Some(s) = sysid
            && let Some(other) = state.sysids.holder(s, &uav)
        {
            return Err(invalid("mavlink_sysid", format!("system id {s} is already UAV {other:?}'s")));
        }
        state.writer.commit(crate::storage::writer::Batch::UavMavlink { uav: uav.clone(), sysid }).await?;
        state.sysids.apply(&uav, sysid);
        Ok(Json(serde_json::json!({ "uav": uav, "mavlink_sysid": sysid })))
    }
    .await;
    if let Err(ApiError::Rejected(e)) = &r {
        state.ingest.count_rejection(e, 1);
    }
    r
}
