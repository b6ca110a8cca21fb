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

pub mod registry;
pub mod rejection;
pub mod validate;

use serde::Serialize;

pub use self::registry::Registry;
use self::registry::newest_position;
pub use self::rejection::Rejection;
use self::validate::TimeRule;
use crate::metrics::Metrics;
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};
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
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
pub struct PositionIn {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// What an accepted batch was.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Accepted {
    pub accepted: usize,
}

/// The ingest service (cheap to clone): validation rules, the writer, the node registry, the
/// counters.
#[derive(Clone)]
pub struct Ingest {
    writer: WriterHandle,
    registry: Registry,
    metrics: Metrics,
    future_margin_s: f64,
    max_age_s: f64,
    site_radius_m: f64,
    site_from_origin: bool,
}

/// Server clock, Unix seconds.
pub fn now() -> f64 {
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
        Self { writer, registry, metrics, future_margin_s, max_age_s, site_radius_m, site_from_origin: false }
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
        let n = match &s {
            Submission::Reports { items, .. } => items.len(),
            Submission::Imu { items, .. } => items.len(),
            Submission::Gps { items, .. } => items.len(),
            Submission::Positions { items, .. } => items.len(),
        };
        let r = self.submit_inner(s).await;
        if let Err(e) = &r {
            self.count_rejection(e, n);
        }
        r
    }

    async fn submit_inner(&self, s: Submission) -> Result<Accepted, Rejection> {
        let rule = self.rule();
        match s {
            Submission::Reports { items, until } => {
                {
                    let quiet = until.as_ref().map_or(&[][..], |u| &u.quiet[..]);
                    let names = items.iter().map(|r| r.node.as_str()).chain(quiet.iter().map(String::as_str));
                    let known = self.registry.known_all(names);
                    validate::reports(&items, &rule, &known)?;
                    validate::until(until.as_ref(), items.iter().map(|r| r.t), &rule, Some(&known))?;
                }
                let mark = until.map(|u| Batch::Until {
                    nodes: distinct(items.iter().map(|r| &r.node).chain(&u.quiet)),
                    uavs: Vec::new(),
                    t: u.t,
                });
                self.commit(Batch::Reports(items), mark).await
            }
            Submission::Imu { items, until } => {
                validate::imu(&items, &rule)?;
                let mark = uav_mark(until, items.iter().map(|r| (r.t, &r.uav)), &rule)?;
                self.commit(Batch::Imu(items), mark).await
            }
            Submission::Gps { items, until } => {
                validate::gps(&items, &rule, &self.site(None))?;
                let mark = uav_mark(until, items.iter().map(|r| (r.t, &r.uav)), &rule)?;
                self.commit(Batch::Gps(items), mark).await
            }
            Submission::Positions { node, items, until } => {
                if let Err(p) = validate::check_id(&node) {
                    return Err(Rejection::invalid(None, "node", p, "invalid_id"));
                }
                let items: Vec<NodePosition> = items
                    .into_iter()
                    .map(|p| NodePosition { t: p.t, node: node.clone(), x: p.x, y: p.y, z: p.z })
                    .collect();
                validate::positions(&items, &rule, self.registry.lookup(&node), &self.site(None))?;
                if until.as_ref().is_some_and(|u| !u.quiet.is_empty()) {
                    return Err(Rejection::invalid(
                        None,
                        "quiet",
                        "a positions batch is for its node only",
                        "invalid_value",
                    ));
                }
                validate::until(until.as_ref(), items.iter().map(|p| p.t), &rule, None)?;
                let newest = newest_position(items.iter().map(|p| (p.t, [p.x, p.y, p.z])));
                let mark = until.map(|u| Batch::Until { nodes: vec![node.clone()], uavs: Vec::new(), t: u.t });
                let a = self.commit(Batch::NodePositions(items), mark).await?;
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
            self.registry.upsert(NodeRecord::from_spec(&spec));
            Ok(())
        }
        .await;
        if let Err(e) = &r {
            self.count_rejection(e, 1);
        }
        r
    }

    /// Commit `batch`; its watermark (if any) follows it through the writer, in order, without
    /// waiting for a commit of its own.
    async fn commit(&self, batch: Batch, mark: Option<Batch>) -> Result<Accepted, Rejection> {
        let n = batch.rows();
        if n > 0 {
            self.writer.commit_then(batch, mark).await?;
            self.metrics.reports_accepted(n as u64);
        } else if let Some(m) = mark {
            self.writer.commit_then(m, None).await?;
        }
        Ok(Accepted { accepted: n })
    }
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

fn distinct<'a>(names: impl Iterator<Item = &'a String>) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for n in names {
        if !v.iter().any(|x| x == n) {
            v.push(n.clone());
        }
    }
    v
}
