//! Ingestion, whatever carries it: a batch is submitted ([`Ingest::submit`]), validated whole
//! (`validate`), committed through the group-commit writer, and only then accepted — or it is
//! refused with a [`Rejection`] (a reason, a sentence and the problems by item and field). The
//! edges — REST (`server::ingest`), the ingest WebSocket (`server::ingest_ws`), MQTT
//! (`server::mqtt`) — only parse their framing and map the outcome to a status, an ack or an
//! error message.
//!
//! A batch may carry `until`: the sender has sent everything of the sources it names (the nodes
//! of a report batch, the UAVs of an IMU or GPS batch, the node of a positions batch, and those
//! it lists in `quiet`: sources with nothing to send) before that time. The scheduler then need not wait for their next item to know that nothing earlier is
//! coming (`crate::engine::schedule`): fixes leave as soon as the data that can change them has
//! arrived.

pub(crate) mod live_uavs;
pub(crate) mod registry;
pub(crate) mod rejection;
pub(crate) mod validate;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;

pub use self::live_uavs::{DEFAULT_MAX_UAVS, DEFAULT_UAV_IDLE_S};
use self::live_uavs::{LiveUavs, Named};
pub(crate) use self::registry::Registry;
use self::registry::newest_position;
pub(crate) use self::rejection::Rejection;
pub(crate) use self::validate::TimeRule;
use crate::metrics::Metrics;
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};
use crate::storage::writer::{BatchKey, Outcome, StoredAnswer};
use crate::storage::{Batch, NodeRecord, WriterHandle};

/// One batch as a transport delivers it.
#[derive(Debug, Clone, PartialEq)]
pub enum Submission {
    Reports {
        items: Vec<RssiReport>,
        until: Option<Until>,
    },
    Imu {
        items: Vec<ImuSample>,
        until: Option<Until>,
    },
    Gps {
        items: Vec<GpsFix>,
        until: Option<Until>,
    },
    /// Positions of the moving node `node`.
    Positions {
        node: String,
        items: Vec<PositionIn>,
        until: Option<Until>,
    },
}

/// A batch's watermark: its sources — those of its items, and `quiet` (nodes for a report
/// batch, UAVs for an IMU or GPS batch) with nothing to send — have sent everything before `t`.
#[derive(Debug, Clone, PartialEq)]
pub struct Until {
    pub t: f64,
    pub quiet: Vec<String>,
}

impl Until {
    /// From a body's `until` and `quiet` fields: `quiet` without `until` is an error.
    pub fn from_fields(until: Option<f64>, quiet: Option<Vec<String>>) -> Result<Option<Self>, Rejection> {
        match (until, quiet) {
            (Some(t), quiet) => Ok(Some(Until { t, quiet: quiet.unwrap_or_default() })),
            (None, None) => Ok(None),
            (None, Some(_)) => Err(Rejection::invalid(None, "quiet", "is only meaningful with until", "invalid_value")),
        }
    }
}

/// A position of a moving node, as posted (the node is named by the path, frame or topic).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, utoipa::ToSchema)]
#[schema(as = NodePosition)]
pub struct PositionIn {
    #[schema(schema_with = crate::model::schema::time)]
    pub t: f64,
    #[schema(schema_with = crate::model::schema::east)]
    pub x: f64,
    #[schema(schema_with = crate::model::schema::north)]
    pub y: f64,
    #[schema(schema_with = crate::model::schema::up)]
    pub z: f64,
}

/// What an accepted batch was: `accepted` items, of which `duplicates` reports were already
/// stored (same UAV, node and t) and were not stored or applied again (omitted when 0, so a
/// version 1 answer is unchanged).
///
/// The whole batch is committed to the database: a crash after this answer loses none of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct Accepted {
    #[schema(minimum = 0)]
    pub accepted: usize,
    /// Reports of the batch already stored (same uav, node and t): not stored or applied again.
    /// Absent when none.
    #[serde(skip_serializing_if = "is_zero")]
    #[schema(minimum = 1, required = false)]
    pub duplicates: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Longest batch id (bytes).
pub(crate) const MAX_BATCH_ID_LEN: usize = 128;

/// The schema of a batch id (`batch_id`, `Idempotency-Key`): [`BatchId::check`]'s rule, or null.
pub fn batch_id_schema() -> utoipa::openapi::Object {
    use utoipa::openapi::schema::{ObjectBuilder, SchemaType, Type};
    ObjectBuilder::new()
        .schema_type(SchemaType::Array(vec![Type::String, Type::Null]))
        .min_length(Some(1))
        .max_length(Some(MAX_BATCH_ID_LEN))
        .pattern(Some("^[ -~]*$"))
        .description(Some(format!(
            "The batch's id for retries (or the Idempotency-Key header): 1 to {MAX_BATCH_ID_LEN} printable ASCII \
             characters. A batch sent again under the same id within 24 h gets the first answer and is not stored \
             again."
        )))
        .build()
}

/// The id a client gives a batch so that a retry is answered as the first time without storing
/// again (docs/API.md "Retries and batch ids"): `batch_id` / `Idempotency-Key`, or a WebSocket
/// frame's `seq` with the connection's `client_id`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BatchId {
    Explicit(String),
    Seq { client: String, seq: String },
}

impl BatchId {
    /// A batch id as given in `field`: 1 to [`MAX_BATCH_ID_LEN`] printable ASCII characters.
    pub fn check(id: &str, field: &str) -> Result<(), Rejection> {
        if id.is_empty() || id.len() > MAX_BATCH_ID_LEN || !id.bytes().all(|b| (0x20..0x7f).contains(&b)) {
            return Err(Rejection::invalid(
                None,
                field,
                format!("must be 1 to {MAX_BATCH_ID_LEN} printable ASCII characters"),
                "invalid_batch_id",
            ));
        }
        Ok(())
    }

    /// The explicit id of a body's `batch_id` and/or an `Idempotency-Key` header: both given
    /// must agree.
    pub fn from_parts(body: Option<String>, header: Option<String>) -> Result<Option<Self>, Rejection> {
        if let Some(b) = &body {
            Self::check(b, "batch_id")?;
        }
        if let Some(h) = &header {
            Self::check(h, "Idempotency-Key")?;
        }
        match (body, header) {
            (Some(b), Some(h)) if b != h => Err(Rejection::invalid(
                None,
                "batch_id",
                "differs from the Idempotency-Key header; send one, or the same in both",
                "batch_id_mismatch",
            )),
            (b, h) => Ok(b.or(h).map(BatchId::Explicit)),
        }
    }

    fn key(&self) -> String {
        match self {
            BatchId::Explicit(id) => format!("b:{id}"),
            BatchId::Seq { client, seq } => format!("ws:{}:{client}:{seq}", client.len()),
        }
    }

    fn field(&self) -> &'static str {
        match self {
            BatchId::Explicit(_) => "batch_id",
            BatchId::Seq { .. } => "seq",
        }
    }
}

/// A stable fingerprint of a submission's content (FNV-1a 64 of its debug text, which writes
/// every f64 exactly): the same batch sent again has the same one.
fn fingerprint(s: &Submission) -> String {
    format!("{:016x}", crate::cluster::fnv1a64(format!("{s:?}").as_bytes()))
}

/// The ingest service (cheap to clone): validation rules, the writer, the node registry, the
/// counters.
#[derive(Clone)]
pub struct Ingest {
    writer: WriterHandle,
    /// Cluster mode: batches go to the workers over NATS JetStream instead of to `writer`
    /// (which then writes only node declarations and UAV settings).
    bus: Option<crate::cluster::Bus>,
    registry: Registry,
    metrics: Metrics,
    future_margin_s: f64,
    max_age_s: f64,
    site_radius_m: f64,
    site_from_origin: bool,
    live_uavs: LiveUavs,
    /// False while the server resumes its engine from stored inputs: a batch stored then would
    /// reach the engine twice (in the replay and from the writer), so it is refused.
    ready: Arc<AtomicBool>,
}

/// Server clock, Unix seconds.
pub(crate) fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl Ingest {
    /// Data more than `future_margin_s` ahead of the server clock or `max_age_s` old is refused.
    pub fn new(
        writer: WriterHandle,
        registry: Registry,
        metrics: Metrics,
        future_margin_s: f64,
        max_age_s: f64,
    ) -> Self {
        let site_radius_m = validate::DEFAULT_SITE_RADIUS_M;
        let live_uavs = LiveUavs::new(0, DEFAULT_UAV_IDLE_S);
        Self {
            writer,
            bus: None,
            registry,
            metrics,
            future_margin_s,
            max_age_s,
            site_radius_m,
            site_from_origin: false,
            live_uavs,
            ready: Arc::new(AtomicBool::new(true)),
        }
    }

    /// Cluster mode: accepted batches are published to the workers' partitions over `bus` and
    /// acknowledged once JetStream has them (`crate::cluster`).
    pub fn with_bus(mut self, bus: crate::cluster::Bus) -> Self {
        self.bus = Some(bus);
        self
    }

    /// Refuse every submission ([`Rejection::Starting`]) until `ready` is set.
    pub fn with_ready(mut self, ready: Arc<AtomicBool>) -> Self {
        self.ready = ready;
        self
    }

    /// Whether submissions are taken (false while the server starts).
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    /// At most `max_uavs` UAVs live at once (0: no cap), a UAV being live until `idle_s`
    /// without data (`--max-uavs`, `--uav-idle-s`; [`live_uavs`]).
    pub fn with_uav_cap(mut self, max_uavs: usize, idle_s: f64) -> Self {
        self.live_uavs = LiveUavs::new(max_uavs, idle_s);
        self
    }

    /// Positions farther than `radius_m` from the site's centre are refused (`--site-radius-m`);
    /// `from_origin`: the centre is the WGS84 origin's (0, 0, 0), not the fixed nodes' median
    /// ([`validate::Site`]).
    pub fn with_site(mut self, radius_m: f64, from_origin: bool) -> Self {
        self.site_radius_m = radius_m;
        self.site_from_origin = from_origin;
        self
    }

    /// The site as the registry has it now (without `except`, a node being declared).
    pub fn site(&self, except: Option<&str>) -> validate::Site {
        let nodes = self.registry.fixed_positions(except);
        validate::Site::new(self.site_radius_m, self.site_from_origin, nodes.into_iter())
    }

    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    fn rule(&self) -> TimeRule {
        TimeRule { now: now(), future_margin_s: self.future_margin_s, max_age_s: self.max_age_s }
    }

    /// Count a refusal of `n` items (at least one) under its reason.
    pub fn count_rejection(&self, r: &Rejection, n: usize) {
        self.metrics.reports_rejected(r.reason(), n.max(1) as u64);
    }

    /// Validate, commit and accept one batch; a refused batch is counted and nothing of it kept.
    pub async fn submit(&self, s: Submission) -> Result<Accepted, Rejection> {
        self.submit_with_id(s, None).await
    }

    /// [`Ingest::submit`] under a batch id: a batch id already committed (within 24 h) is
    /// answered as the first time, before validation, and nothing is stored again; the same id
    /// with a different content is a 422 (`batch_id_reused`).
    pub async fn submit_with_id(&self, s: Submission, id: Option<BatchId>) -> Result<Accepted, Rejection> {
        let n = match &s {
            Submission::Reports { items, .. } => items.len(),
            Submission::Imu { items, .. } => items.len(),
            Submission::Gps { items, .. } => items.len(),
            Submission::Positions { items, .. } => items.len(),
        };
        let r = async {
            if !self.is_ready() {
                return Err(Rejection::Starting);
            }
            let key = match &id {
                None => None,
                Some(id) => {
                    let key = BatchKey { key: id.key(), fingerprint: fingerprint(&s) };
                    let found = match &self.bus {
                        Some(bus) => bus.lookup(&key.key).await?,
                        None => self.writer.lookup(&key.key).await?,
                    };
                    if let Some(a) = found {
                        return self.replay(id, &key, a);
                    }
                    Some(key)
                }
            };
            match self.submit_inner(s, key.clone()).await? {
                (a, None) => Ok(a),
                (_, Some(stored)) => match (&id, &key) {
                    (Some(id), Some(key)) => self.replay(id, key, stored),
                    _ => Err(Rejection::Internal("a replay of a batch without a batch id".into())),
                },
            }
        }
        .await;
        if let Err(e) = &r {
            self.count_rejection(e, n);
        }
        r
    }

    /// The first answer of a batch id, if the content is the same.
    fn replay(&self, id: &BatchId, key: &BatchKey, a: StoredAnswer) -> Result<Accepted, Rejection> {
        if a.fingerprint != key.fingerprint {
            return Err(Rejection::invalid(
                None,
                id.field(),
                "was already used for a different batch in the last 24 h; give each batch its own id",
                "batch_id_reused",
            ));
        }
        self.metrics.batch_replayed();
        Ok(Accepted { accepted: a.accepted, duplicates: a.duplicates })
    }

    /// The batch's answer, or (`Some`) the stored answer of its batch id when the writer found
    /// it already committed (a concurrent retry).
    async fn submit_inner(
        &self,
        s: Submission,
        key: Option<BatchKey>,
    ) -> Result<(Accepted, Option<StoredAnswer>), Rejection> {
        let rule = self.rule();
        check(&s, &rule, &self.registry, &self.site(None))?;
        match s {
            Submission::Reports { items, until } => {
                let mark = until.map(|u| Batch::Until {
                    nodes: distinct(items.iter().map(|r| &r.node).chain(&u.quiet)),
                    uavs: Vec::new(),
                    t: u.t,
                });
                let added = self.admit_uavs(items.iter().map(|r| r.uav.as_str()), &[], rule.now)?;
                self.commit_admitted(Batch::Reports(items), key, mark, added).await
            }
            Submission::Imu { items, until } => {
                let quiet = until.as_ref().map(|u| u.quiet.clone()).unwrap_or_default();
                let mark = uav_mark(until, items.iter().map(|r| (r.t, &r.uav)), &rule)?;
                let added = self.admit_uavs(items.iter().map(|r| r.uav.as_str()), &quiet, rule.now)?;
                self.commit_admitted(Batch::Imu(items), key, mark, added).await
            }
            Submission::Gps { items, until } => {
                let quiet = until.as_ref().map(|u| u.quiet.clone()).unwrap_or_default();
                let mark = uav_mark(until, items.iter().map(|r| (r.t, &r.uav)), &rule)?;
                let added = self.admit_uavs(items.iter().map(|r| r.uav.as_str()), &quiet, rule.now)?;
                self.commit_admitted(Batch::Gps(items), key, mark, added).await
            }
            Submission::Positions { node, items, until } => {
                let items = node_positions(&node, &items);
                let newest = newest_position(items.iter().map(|p| (p.t, [p.x, p.y, p.z])));
                let mark = until.map(|u| Batch::Until { nodes: vec![node.clone()], uavs: Vec::new(), t: u.t });
                let a = self.commit(Batch::NodePositions(items), key, mark).await?;
                // Committed: `GET /api/v1/nodes` shows it from now on (read-your-writes).
                if let Some((t, pos)) = newest {
                    self.registry.moved(&node, t, pos);
                }
                Ok(a)
            }
        }
    }

    /// Declare or replace a node (`partial`: only some of x, y, z were given).
    pub async fn declare_node(&self, spec: NodeSpec, partial: bool) -> Result<(), Rejection> {
        let r = async {
            validate::node(&spec, partial, &self.site(Some(&spec.node)))?;
            self.writer.commit(Batch::Node(spec.clone())).await?;
            if let Some(bus) = &self.bus {
                bus.declare_node(&spec).await?;
            }
            self.registry.upsert(NodeRecord::from_spec(&spec));
            Ok(())
        }
        .await;
        if let Err(e) = &r {
            self.count_rejection(e, 1);
        }
        r
    }

    /// The UAVs of a batch (its items', then `quiet`) under the cap on live UAVs; the ones it
    /// made live are returned for [`Ingest::commit_admitted`].
    fn admit_uavs<'a>(
        &self,
        items: impl Iterator<Item = &'a str>,
        quiet: &'a [String],
        now: f64,
    ) -> Result<Vec<String>, Rejection> {
        let named = items
            .enumerate()
            .map(|(i, uav)| Named { index: Some(i), field: "uav", uav })
            .chain(quiet.iter().enumerate().map(|(i, q)| Named { index: Some(i), field: "quiet", uav: q.as_str() }));
        self.live_uavs.admit(named, now)
    }

    /// [`Ingest::commit`], taking back the UAVs `added` made live when the commit fails.
    async fn commit_admitted(
        &self,
        batch: Batch,
        key: Option<BatchKey>,
        mark: Option<Batch>,
        added: Vec<String>,
    ) -> Result<(Accepted, Option<StoredAnswer>), Rejection> {
        let r = self.commit(batch, key, mark).await;
        if r.is_err() {
            self.live_uavs.forget(&added);
        }
        r
    }

    /// Commit `batch`; its watermark (if any) follows it through the writer, in order, without
    /// waiting for a commit of its own.
    /// `key`: the batch's batch id; `Some(answer)` back when it was already committed.
    async fn commit(
        &self,
        batch: Batch,
        key: Option<BatchKey>,
        mark: Option<Batch>,
    ) -> Result<(Accepted, Option<StoredAnswer>), Rejection> {
        let n = batch.rows();
        let mut duplicates = 0;
        if let Some(bus) = &self.bus {
            let a = bus.commit_then(batch, key.as_ref(), mark).await?;
            self.metrics.reports_accepted(n as u64);
            return Ok((a, None));
        }
        if n > 0 {
            match self.writer.commit_then(batch, key, mark).await? {
                Outcome::Stored { duplicates: d } => duplicates = d,
                Outcome::Replay(a) => {
                    return Ok((Accepted { accepted: a.accepted, duplicates: a.duplicates }, Some(a)));
                }
            }
            self.metrics.reports_accepted(n as u64);
            self.metrics.reports_duplicate(duplicates as u64);
        } else if let Some(m) = mark {
            self.writer.commit_then(m, None, None).await?;
        }
        Ok((Accepted { accepted: n, duplicates }, None))
    }
}

/// Every rule a submission must pass before it is committed (`validate`), against the
/// registered nodes of `registry` and the `site`: what [`Ingest::submit`] checks, whatever the
/// transport. Pure (no I/O): the fuzz targets call it too (`fuzz/`).
pub(crate) fn check(
    s: &Submission,
    rule: &TimeRule,
    registry: &Registry,
    site: &validate::Site,
) -> Result<(), Rejection> {
    match s {
        Submission::Reports { items, until } => {
            let quiet = until.as_ref().map_or(&[][..], |u| &u.quiet[..]);
            let names = items.iter().map(|r| r.node.as_str()).chain(quiet.iter().map(String::as_str));
            let known = registry.known_all(names);
            validate::reports(items, rule, &known)?;
            validate::until(until.as_ref(), items.iter().map(|r| r.t), rule, Some(&known))
        }
        Submission::Imu { items, until } => {
            validate::imu(items, rule)?;
            validate::until(until.as_ref(), items.iter().map(|r| r.t), rule, None)
        }
        Submission::Gps { items, until } => {
            validate::gps(items, rule, site)?;
            validate::until(until.as_ref(), items.iter().map(|r| r.t), rule, None)
        }
        Submission::Positions { node, items, until } => {
            if let Err(p) = validate::check_id(node) {
                return Err(Rejection::invalid(None, "node", p, "invalid_id"));
            }
            let items = node_positions(node, items);
            validate::positions(&items, rule, registry.lookup(node), site)?;
            if until.as_ref().is_some_and(|u| !u.quiet.is_empty()) {
                return Err(Rejection::invalid(
                    None,
                    "quiet",
                    "a positions batch is for its node only",
                    "invalid_value",
                ));
            }
            validate::until(until.as_ref(), items.iter().map(|p| p.t), rule, None)
        }
    }
}

fn node_positions(node: &str, items: &[PositionIn]) -> Vec<NodePosition> {
    items.iter().map(|p| NodePosition { t: p.t, node: node.to_owned(), x: p.x, y: p.y, z: p.z }).collect()
}

/// The watermark of an IMU or GPS batch (`items`: time and UAV of each), validated: for its
/// UAVs and the quiet ones.
fn uav_mark<'a>(
    until: Option<Until>,
    items: impl Iterator<Item = (f64, &'a String)> + Clone,
    rule: &TimeRule,
) -> Result<Option<Batch>, Rejection> {
    validate::until(until.as_ref(), items.clone().map(|(t, _)| t), rule, None)?;
    Ok(until.map(|u| Batch::Until {
        nodes: Vec::new(),
        uavs: distinct(items.map(|(_, uav)| uav).chain(&u.quiet)),
        t: u.t,
    }))
}

/// The names in first-seen order, each once (a batch of 1 000 UAVs' IMU samples names 1 000
/// UAVs: a set, not a scan of the list for each).
fn distinct<'a>(names: impl Iterator<Item = &'a String>) -> Vec<String> {
    let mut seen: std::collections::HashSet<&str> = std::collections::HashSet::new();
    names.filter(|n| seen.insert(n.as_str())).cloned().collect()
}
