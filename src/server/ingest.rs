//! Ingestion over REST (`POST /api/v1/reports`, `/imu`, `/gps`, `/nodes/{node}/positions`,
//! `PUT /api/v1/nodes/{node}`): the bodies are parsed here and submitted to the transport-neutral
//! ingest service (`crate::ingest`), which validates the whole batch and commits it; the answer
//! is `200 {"accepted": N}` once committed, or the rejection with its HTTP status.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use serde::Deserialize;
use utoipa::ToSchema;

use super::AppState;
use super::error::{ApiError, AppJson};
use crate::ingest::registry::NodeOut;
use crate::ingest::rejection::objects;
use crate::ingest::{Accepted, BatchId, PositionIn, Rejection, Submission, Until};
use crate::model::{GpsFix, ImuSample, NodeSpec, RssiReport, schema};

/// A batch of RSSI reports, all or nothing; `until` (with `quiet`) is the sender's watermark.
#[derive(Debug, Deserialize, ToSchema)]
#[schema(as = ReportBatch)]
pub(crate) struct ReportsBody {
    #[serde(deserialize_with = "objects")]
    pub reports: Vec<RssiReport>,
    #[schema(schema_with = schema::until_or_null)]
    pub until: Option<f64>,
    #[schema(schema_with = schema::quiet_nodes)]
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): a batch sent again under the
    /// same id within 24 h gets the first answer and is not stored again.
    #[schema(schema_with = crate::ingest::batch_id_schema)]
    pub batch_id: Option<String>,
}

/// A batch of IMU samples, all or nothing; `until` (with `quiet`) is the sender's watermark.
#[derive(Debug, Deserialize, ToSchema)]
#[schema(as = ImuBatch)]
pub(crate) struct ImuBody {
    #[serde(deserialize_with = "objects")]
    pub imu: Vec<ImuSample>,
    #[schema(schema_with = schema::until_or_null)]
    pub until: Option<f64>,
    #[schema(schema_with = schema::quiet_sources)]
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): a batch sent again under the
    /// same id within 24 h gets the first answer and is not stored again.
    #[schema(schema_with = crate::ingest::batch_id_schema)]
    pub batch_id: Option<String>,
}

/// A batch of GPS positions of UAVs, all or nothing; `until` (with `quiet`) is the sender's
/// watermark.
#[derive(Debug, Deserialize, ToSchema)]
#[schema(as = GpsBatch)]
pub(crate) struct GpsBody {
    #[serde(deserialize_with = "objects")]
    pub gps: Vec<GpsFix>,
    #[schema(schema_with = schema::until_or_null)]
    pub until: Option<f64>,
    #[schema(schema_with = schema::quiet_sources)]
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): a batch sent again under the
    /// same id within 24 h gets the first answer and is not stored again.
    #[schema(schema_with = crate::ingest::batch_id_schema)]
    pub batch_id: Option<String>,
}

/// A batch of positions of the moving node of the path, all or nothing; `until` is its watermark.
#[derive(Debug, Deserialize, ToSchema)]
#[schema(as = PositionBatch)]
pub(crate) struct PositionsBody {
    #[serde(deserialize_with = "objects")]
    pub positions: Vec<PositionIn>,
    #[schema(schema_with = schema::until_or_null)]
    pub until: Option<f64>,
    #[schema(schema_with = schema::quiet_empty)]
    pub quiet: Option<Vec<String>>,
    /// The batch's id for retries (or the `Idempotency-Key` header): a batch sent again under the
    /// same id within 24 h gets the first answer and is not stored again.
    #[schema(schema_with = crate::ingest::batch_id_schema)]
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

/// The declaration's schema: its fields' bounds are those of `model::schema` and
/// `check_wgs84`; which fields go together (x, y, z all numbers, all null, or lat, lon, alt
/// instead) is a rule across fields that a derived schema cannot say, so it is written here, beside
/// the type and `put_node`, which enforces it.
impl utoipa::PartialSchema for NodeBody {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{AllOfBuilder, AnyOfBuilder, ObjectBuilder, SchemaType, Type};
        let typed = |t: Type| ObjectBuilder::new().schema_type(t).build();
        let bounded = |(lo, hi): (f64, f64), what: &str| {
            ObjectBuilder::new()
                .schema_type(SchemaType::Array(vec![Type::Number, Type::Null]))
                .minimum(Some(lo))
                .maximum(Some(hi))
                .description(Some(what))
                .build()
        };
        let (lat, lon, alt) = crate::estimation::geodesy::WGS84_BOUNDS;
        let base = ObjectBuilder::new()
            .schema_type(Type::Object)
            .property("x", schema::east_or_null())
            .property("y", schema::north_or_null())
            .property("z", schema::up_or_null())
            .property("lat", bounded(lat, "WGS84 latitude, degrees (instead of x, y, z; needs the server's origin)."))
            .property("lon", bounded(lon, "WGS84 longitude, degrees."))
            .property("alt", bounded(alt, "WGS84 ellipsoidal altitude, m."))
            .property("p0_dbm", schema::p0_dbm())
            .property("gamma", schema::gamma());
        // Which fields go together: x, y, z numbers and no lat, lon, alt (fixed); all six null or
        // absent (moving); lat, lon, alt numbers and no x, y, z (fixed, in WGS84).
        let branch = |title: &str, numbers: [&str; 3], nulls: [&str; 3], required: bool| {
            let mut b = ObjectBuilder::new().title(Some(title));
            for n in numbers {
                b = b.property(n, typed(if required { Type::Number } else { Type::Null }));
                if required {
                    b = b.required(n);
                }
            }
            for n in nulls {
                b = b.property(n, typed(Type::Null));
            }
            b.build()
        };
        let (xyz, geo) = (["x", "y", "z"], ["lat", "lon", "alt"]);
        let together = AnyOfBuilder::new()
            .item(branch("fixed", xyz, geo, true))
            .item(branch("moving", xyz, geo, false))
            .item(branch("wgs84", geo, xyz, true));
        AllOfBuilder::new()
            .description(Some(
                "A reference node. x, y and z all numbers = fixed node; all null or absent = moving node (positions \
                 via POST /api/v1/nodes/{node}/positions). On a server with a WGS84 origin a fixed node may be given by \
                 lat, lon and alt instead of x, y and z (without an origin: 422 naming lat, reason no_origin).",
            ))
            .item(base)
            .item(together)
            .into()
    }
}

impl utoipa::ToSchema for NodeBody {
    fn name() -> std::borrow::Cow<'static, str> {
        "NodeDeclaration".into()
    }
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

/// The `{node}` of a path.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
pub(crate) struct NodePath {
    #[param(schema_with = schema::node_id)]
    pub node: String,
}

/// The `{uav}` of a path.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
pub(crate) struct UavPath {
    #[param(schema_with = schema::uav_id)]
    pub uav: String,
}

/// The `Idempotency-Key` header of the batch routes, as the document states it.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Header)]
#[allow(dead_code)] // only its parameter description is used (the handlers read `HeaderMap`)
pub(crate) struct IdempotencyKey {
    /// The batch's id for retries, instead of the body's batch_id (the same if both are given;
    /// otherwise 422, reason batch_id_mismatch): 1 to 128 printable ASCII characters.
    #[param(rename = "Idempotency-Key", value_type = String, required = false, min_length = 1, max_length = 128, pattern = "^[ -~]*$")]
    idempotency_key: Option<String>,
}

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

#[utoipa::path(post, path = "/api/v1/reports", operation_id = "postReports", tag = "reports",
    summary = "Ingest a batch of RSSI reports",
    description = "All or nothing; answered after the commit. An exact duplicate of a stored report (same uav, node and t) is not stored again (counted in duplicates).",
    params(IdempotencyKey), request_body = ReportsBody,
    responses((status = 200, description = "The batch is committed.", body = Accepted)))]
pub(crate) async fn post_reports(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<ReportsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

#[utoipa::path(post, path = "/api/v1/imu", operation_id = "postImu", tag = "imu",
    summary = "Ingest a batch of IMU samples", description = "All or nothing; answered after the commit.",
    params(IdempotencyKey), request_body = ImuBody,
    responses((status = 200, description = "The batch is committed.", body = Accepted)))]
pub(crate) async fn post_imu(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<ImuBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

#[utoipa::path(post, path = "/api/v1/gps", operation_id = "postGps", tag = "gps",
    summary = "Ingest a batch of GPS positions of UAVs",
    description = "Trusted positions while a UAV's GPS works: position measurements for the default filter, and the reference against which it calibrates each node's P0 and γ.",
    params(IdempotencyKey), request_body = GpsBody,
    responses((status = 200, description = "The batch is committed.", body = Accepted)))]
pub(crate) async fn post_gps(
    State(state): State<AppState>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<GpsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission()).await
}

#[utoipa::path(post, path = "/api/v1/nodes/{node}/positions", operation_id = "postNodePositions", tag = "nodes",
    summary = "Ingest positions of a moving reference node",
    description = "The node must be declared as moving (x, y, z null): 422 naming node otherwise (reason unknown_node or not_moving).",
    params(NodePath, IdempotencyKey),
    request_body = PositionsBody,
    responses((status = 200, description = "The batch is committed.", body = Accepted)))]
pub(crate) async fn post_positions(
    State(state): State<AppState>,
    Path(NodePath { node }): Path<NodePath>,
    headers: HeaderMap,
    AppJson(mut b): AppJson<PositionsBody>,
) -> Result<Json<Accepted>, ApiError> {
    let id = b.batch_id.take();
    submit(&state, &headers, id, b.submission(node)).await
}

#[utoipa::path(put, path = "/api/v1/nodes/{node}", operation_id = "putNode", tag = "nodes",
    summary = "Declare or change a reference node",
    description = "Declares the node, or replaces its declaration; answers the stored node in the form of GET /api/v1/nodes.",
    params(NodePath),
    request_body = NodeBody,
    responses((status = 200, description = "The stored node.", body = NodeOut)))]
/// `PUT /api/v1/nodes/{node}`: declare or replace a node; answers the stored node.
pub(crate) async fn put_node(
    State(state): State<AppState>,
    Path(NodePath { node }): Path<NodePath>,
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
        return Err(ApiError::invalid(
            None,
            first,
            "this server has no WGS84 origin (serve --origin lat,lon,alt), so a position in latitude and \
             longitude cannot be placed: declare x, y, z in ENU metres or start the server with an origin",
            "no_origin",
        ));
    };
    let (lat, lon, alt) = (b.lat.unwrap_or_default(), b.lon.unwrap_or_default(), b.alt.unwrap_or_default());
    check_wgs84(lat, lon, alt).map_err(|(field, problem)| invalid(field, problem))?;
    Ok(Some(wgs84_to_enu(origin, lat, lon, alt)))
}

/// `PUT /api/v1/uavs/{uav}`: `{"mavlink_sysid": N}` (1…254) sends the UAV's fixes to its
/// autopilot over MAVLink (`--mavlink-out`); `null` stops that. One UAV per system id.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = UavConfig)]
pub(crate) struct UavBody {
    /// MAVLink system id of the UAV's autopilot (1…254): GPS_INPUT / ODOMETRY go out for it
    /// (serve --mavlink-out); null: none. One UAV per system id (reason `sysid_taken`).
    #[schema(value_type = Option<u8>, minimum = 1, maximum = 254, required = true)]
    #[serde(default, deserialize_with = "present")]
    pub mavlink_sysid: Option<serde_json::Value>,
}

/// A field that may be null: `Some(Value::Null)` when given as null, `None` only when absent.
fn present<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<serde_json::Value>, D::Error> {
    serde_json::Value::deserialize(d).map(Some)
}

/// The answer of `PUT /api/v1/uavs/{uav}`: the UAV's setting as stored.
#[derive(Debug, serde::Serialize, ToSchema)]
#[schema(as = UavConfigStored)]
pub(crate) struct UavOut {
    #[schema(schema_with = schema::uav_id)]
    pub uav: String,
    #[schema(minimum = 1, maximum = 254)]
    pub mavlink_sysid: Option<u8>,
}

#[utoipa::path(put, path = "/api/v1/uavs/{uav}", operation_id = "putUav", tag = "uavs",
    summary = "Set a UAV's MAVLink system id",
    description = "With a system id (1…254) every fix of the UAV goes to the --mavlink-out endpoints as GPS_INPUT (and ODOMETRY if configured), sent in that vehicle's name; null stops it. One UAV per system id (422 naming mavlink_sysid, reason sysid_taken, otherwise). Stored (table uav_mavlink). The UAV need not have been heard yet.",
    params(UavPath),
    request_body = UavBody,
    responses((status = 200, description = "The UAV's setting as stored.", body = UavOut)))]
pub(crate) async fn put_uav(
    State(state): State<AppState>,
    Path(UavPath { uav }): Path<UavPath>,
    AppJson(b): AppJson<UavBody>,
) -> Result<Json<UavOut>, ApiError> {
    let invalid = |field: &str, problem: String| ApiError::invalid(None, field, problem, "invalid_value");
    let r = async {
        crate::model::check_id(&uav).map_err(|p| invalid("uav", format!("the UAV id in the path {p}")))?;
        let sysid = match b.mavlink_sysid {
            None => return Err(invalid("mavlink_sysid", "is required (a MAVLink system id 1…254, or null)".into())),
            Some(serde_json::Value::Null) => None,
            // An integer, as JSON Schema counts them (185.0 is one).
            Some(v) => {
                Some(v.as_f64().filter(|n| n.fract() == 0.0 && (1.0..=254.0).contains(n)).map(|n| n as u8).ok_or_else(
                    || invalid("mavlink_sysid", format!("{v} must be a MAVLink system id, an integer 1…254 (or null)")),
                )?)
            }
        };
        let _change = state.sysids.lock().await;
        if let Some(s) = sysid
            && let Some(other) = state.sysids.holder(s, &uav)
        {
            let problem = format!("system id {s} is already UAV {other:?}'s");
            return Err(ApiError::invalid(None, "mavlink_sysid", problem, "sysid_taken"));
        }
        state.writer.commit(crate::storage::writer::Batch::UavMavlink { uav: uav.clone(), sysid }).await?;
        state.sysids.apply(&uav, sysid);
        Ok(Json(UavOut { uav, mavlink_sysid: sysid }))
    }
    .await;
    if let Err(ApiError::Rejected(e)) = &r {
        state.ingest.count_rejection(e, 1);
    }
    r
}
