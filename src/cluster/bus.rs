//! The front end's side of the ingest stream: an accepted batch, split by partition, published
//! to JetStream and acknowledged once JetStream has every part.
//!
//! Publication is grouped per partition as the writer groups commits: each partition has one
//! publisher task with one message in flight; the parts that arrive while it waits for
//! JetStream's acknowledgement go together in the next message (at most [`MAX_MESSAGE_BYTES`]).
//! At a few batches per second each part is a message of its own; under load a message carries
//! the parts of many batches, so JetStream's cost per report falls as the load grows instead of
//! growing with partitions × batches.

use std::collections::BTreeMap;
use std::sync::Arc;

use async_nats::HeaderMap;
use async_nats::jetstream::context::PublishAckFuture;
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, oneshot};

use super::{Cluster, partition_of, subject_in, subject_node_decl, subject_node_pos};
use crate::ingest::Accepted;
use crate::model::{NodePosition, NodeSpec};
use crate::storage::Batch;
use crate::storage::writer::{BatchKey, StoredAnswer};

/// One message of the ingest stream: a batch (or part of one) for one partition, and the
/// watermarks that follow it (a batch's `until`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InMsg {
    pub batch: Batch,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub then: Vec<Batch>,
}

/// A moving node's newest position, as `SWARMLOC_NODES` keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodePos {
    pub node: String,
    pub t: f64,
    pub pos: [f64; 3],
}

/// Why a publication failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum BusError {
    /// JetStream did not take it (no server, no quorum, a timeout).
    #[error("{0}")]
    Unavailable(String),
    /// It could not be encoded (a bug: every batch that passed validation encodes).
    #[error("{0}")]
    Encode(String),
}

fn err(what: &str, e: impl std::fmt::Display) -> BusError {
    BusError::Unavailable(format!("{what}: {e}"))
}

fn encode<T: Serialize>(what: &str, v: &T) -> Result<Vec<u8>, BusError> {
    serde_json::to_vec(v).map_err(|e| BusError::Encode(format!("encoding {what}: {e}")))
}

/// Largest message of the ingest stream (NATS refuses payloads above its `max_payload`, 1 MiB by
/// default; the client's is used when smaller).
const MAX_MESSAGE_BYTES: usize = 512 * 1024;

/// One part waiting for its partition's publisher, and who waits for its acknowledgement.
struct Part {
    body: Vec<u8>,
    done: oneshot::Sender<Result<(), BusError>>,
}

/// The publishing side of the cluster (cheap to clone).
#[derive(Clone)]
pub struct Bus {
    cluster: Cluster,
    parts: Arc<Vec<mpsc::Sender<Part>>>,
    max_bytes: usize,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus").field("cluster", &self.cluster).finish_non_exhaustive()
    }
}

impl Bus {
    /// The bus, with one publisher task per partition (they end when the last clone is dropped).
    pub fn new(cluster: Cluster) -> Self {
        let max_bytes = MAX_MESSAGE_BYTES.min(cluster.client.server_info().max_payload.max(64 * 1024) - 1024);
        let parts = (0..cluster.config.partitions)
            .map(|k| {
                let (tx, rx) = mpsc::channel(4096);
                tokio::spawn(publisher(cluster.js.clone(), k, rx, max_bytes));
                tx
            })
            .collect();
        Self { cluster, parts: Arc::new(parts), max_bytes }
    }

    fn partitions(&self) -> u32 {
        self.cluster.config.partitions
    }

    /// The first answer of batch id `key`, if it was published within 24 h.
    pub async fn lookup(&self, key: &str) -> Result<Option<StoredAnswer>, BusError> {
        let Some(v) = self.cluster.batch_ids.get(kv_key(key)).await.map_err(|e| err("reading a batch id", e))? else {
            return Ok(None);
        };
        serde_json::from_slice(&v).map(Some).map_err(|e| BusError::Encode(format!("a stored batch id's answer: {e}")))
    }

    /// Publish `batch` (and its watermark `then`) to the partitions it concerns and wait for
    /// JetStream's acknowledgement of every part; remember the answer under `key`.
    pub async fn commit_then(
        &self,
        batch: Batch,
        key: Option<&BatchKey>,
        then: Option<Batch>,
    ) -> Result<Accepted, BusError> {
        let rows = batch.rows();
        let newest = match &batch {
            Batch::NodePositions(v) => newest_positions(v),
            _ => Vec::new(),
        };
        let parts = split(batch, then, self.partitions());
        self.publish_parts(parts).await?;
        // The newest position of a moving node, for every front end's node table.
        for p in newest {
            let body = encode("a position", &p)?;
            self.publish_ack(subject_node_pos(&p.node), HeaderMap::new(), body)
                .await?
                .await
                .map_err(|e| err("publishing a node position", e))?;
        }
        let accepted = Accepted { accepted: rows, duplicates: 0 };
        if let Some(k) = key {
            let answer = StoredAnswer { fingerprint: k.fingerprint.clone(), accepted: rows, duplicates: 0 };
            let body = encode("a batch id's answer", &answer)?;
            self.cluster.batch_ids.put(kv_key(&k.key), body.into()).await.map_err(|e| err("storing a batch id", e))?;
        }
        Ok(accepted)
    }

    /// Declare a node: to every partition (each engine applies it in order with its inputs) and
    /// to `SWARMLOC_NODES` (every front end's node table).
    pub async fn declare_node(&self, spec: &NodeSpec) -> Result<(), BusError> {
        self.publish_parts(split(Batch::Node(spec.clone()), None, self.partitions())).await?;
        let body = encode("a node", spec)?;
        self.publish_ack(subject_node_decl(&spec.node), HeaderMap::new(), body)
            .await?
            .await
            .map_err(|e| err("publishing a node declaration", e))?;
        Ok(())
    }

    /// Hand every part to its partition's publisher and wait for all their acknowledgements.
    /// (A part published twice — a retry whose first try did reach the stream — is stored once:
    /// every raw table has a unique key, and node declarations and watermarks are idempotent.)
    async fn publish_parts(&self, parts: Vec<(u32, InMsg)>) -> Result<(), BusError> {
        let mut waits = Vec::with_capacity(parts.len());
        for (k, msg) in parts {
            for body in encoded(msg, self.max_bytes)? {
                let (done, wait) = oneshot::channel();
                self.parts[k as usize]
                    .send(Part { body, done })
                    .await
                    .map_err(|_| err("publishing", "the partition's publisher stopped"))?;
                waits.push(wait);
            }
        }
        for w in waits {
            w.await.map_err(|_| err("publishing", "the partition's publisher stopped"))??;
        }
        Ok(())
    }

    async fn publish_ack(
        &self,
        subject: String,
        headers: HeaderMap,
        body: Vec<u8>,
    ) -> Result<PublishAckFuture, BusError> {
        self.cluster
            .js
            .publish_with_headers(subject, headers, body.into())
            .await
            .map_err(|e| err("publishing to JetStream", e))
    }
}

/// Publish the parts of partition `k` as they come: one message in flight, the parts that
/// arrive meanwhile together in the next (a JSON array of [`InMsg`]).
async fn publisher(js: async_nats::jetstream::Context, k: u32, mut rx: mpsc::Receiver<Part>, max_bytes: usize) {
    let subject = subject_in(k);
    while let Some(first) = rx.recv().await {
        let mut size = first.body.len();
        let mut group = vec![first];
        while size < max_bytes {
            match rx.try_recv() {
                Ok(p) if size + p.body.len() < max_bytes => {
                    size += p.body.len();
                    group.push(p);
                }
                Ok(p) => {
                    // Too large to join: it leads the next message.
                    let r = publish_group(&js, &subject, &group).await;
                    for g in group.drain(..) {
                        let _ = g.done.send(r.clone());
                    }
                    size = p.body.len();
                    group.push(p);
                }
                Err(_) => break,
            }
        }
        let r = publish_group(&js, &subject, &group).await;
        for g in group {
            // A caller that gave up (its request timed out) needs no answer.
            let _ = g.done.send(r.clone());
        }
    }
}

async fn publish_group(js: &async_nats::jetstream::Context, subject: &str, group: &[Part]) -> Result<(), BusError> {
    let mut body = Vec::with_capacity(group.iter().map(|p| p.body.len() + 1).sum::<usize>() + 1);
    body.push(b'[');
    for (i, p) in group.iter().enumerate() {
        if i > 0 {
            body.push(b',');
        }
        body.extend_from_slice(&p.body);
    }
    body.push(b']');
    js.publish(subject.to_owned(), body.into())
        .await
        .map_err(|e| err("publishing to JetStream", e))?
        .await
        .map_err(|e| err("JetStream did not acknowledge a part of the batch", e))?;
    Ok(())
}

/// `msg` encoded, in as many messages as it takes to keep each under `max_bytes` (a batch's
/// items split in halves; its watermarks go with the last).
fn encoded(msg: InMsg, max_bytes: usize) -> Result<Vec<Vec<u8>>, BusError> {
    let body = encode("a batch", &msg)?;
    if body.len() <= max_bytes {
        return Ok(vec![body]);
    }
    let Some((a, b)) = halves(msg.batch) else {
        return Err(BusError::Encode(format!("one item encodes to {} bytes, over {max_bytes}", body.len())));
    };
    let mut out = encoded(InMsg { batch: a, then: Vec::new() }, max_bytes)?;
    out.extend(encoded(InMsg { batch: b, then: msg.then }, max_bytes)?);
    Ok(out)
}

/// The two halves of a batch of two items or more (`None` otherwise).
fn halves(b: Batch) -> Option<(Batch, Batch)> {
    macro_rules! cut {
        ($v:expr, $variant:ident) => {{
            let mut a = $v;
            if a.len() < 2 {
                return None;
            }
            let b = a.split_off(a.len() / 2);
            Some((Batch::$variant(a), Batch::$variant(b)))
        }};
    }
    match b {
        Batch::Reports(v) => cut!(v, Reports),
        Batch::Imu(v) => cut!(v, Imu),
        Batch::Gps(v) => cut!(v, Gps),
        Batch::NodePositions(v) => cut!(v, NodePositions),
        Batch::Node(_) | Batch::UavMavlink { .. } | Batch::Until { .. } | Batch::EngineOnly(_) => None,
    }
}

/// A batch id as a key of the bucket (keys are letters, digits and `-_=./`): hex.
fn kv_key(key: &str) -> String {
    let mut s = String::with_capacity(2 * key.len());
    for b in key.bytes() {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// The newest position of each node of `v`.
fn newest_positions(v: &[NodePosition]) -> Vec<NodePos> {
    let mut newest: BTreeMap<&str, &NodePosition> = BTreeMap::new();
    for p in v {
        if newest.get(p.node.as_str()).is_none_or(|q| p.t >= q.t) {
            newest.insert(&p.node, p);
        }
    }
    newest.into_values().map(|p| NodePos { node: p.node.clone(), t: p.t, pos: [p.x, p.y, p.z] }).collect()
}

/// The parts of `batch` and its watermark `then` per partition: a UAV's items to its own
/// partition; node declarations, node positions and node watermarks to every partition.
pub(crate) fn split(batch: Batch, then: Option<Batch>, partitions: u32) -> Vec<(u32, InMsg)> {
    let n = partitions.max(1);
    let mut data: Vec<Option<Batch>> = (0..n).map(|_| None).collect();
    macro_rules! by_uav {
        ($v:expr, $variant:ident) => {{
            let mut per: Vec<Vec<_>> = (0..n).map(|_| Vec::new()).collect();
            for it in $v {
                per[partition_of(&it.uav, n) as usize].push(it);
            }
            for (k, v) in per.into_iter().enumerate() {
                if !v.is_empty() {
                    data[k] = Some(Batch::$variant(v));
                }
            }
        }};
    }
    let mut marks: Vec<Vec<Batch>> = (0..n).map(|_| Vec::new()).collect();
    let until = |b: Batch, marks: &mut Vec<Vec<Batch>>| {
        if let Batch::Until { nodes, uavs, t } = b {
            let mut per: Vec<Vec<String>> = (0..n).map(|_| Vec::new()).collect();
            for u in uavs {
                per[partition_of(&u, n) as usize].push(u);
            }
            for (k, uavs) in per.into_iter().enumerate() {
                if !nodes.is_empty() || !uavs.is_empty() {
                    marks[k].push(Batch::Until { nodes: nodes.clone(), uavs, t });
                }
            }
        }
    };
    match batch {
        Batch::Reports(v) => by_uav!(v, Reports),
        Batch::Imu(v) => by_uav!(v, Imu),
        Batch::Gps(v) => by_uav!(v, Gps),
        // The front end stores a declaration itself (`Ingest::declare_node`): every engine
        // gets it. A node's positions are stored by partition 0's copy.
        b @ Batch::Node(_) => {
            for d in data.iter_mut() {
                *d = Some(Batch::EngineOnly(Box::new(b.clone())));
            }
        }
        Batch::NodePositions(v) if !v.is_empty() => {
            let b = Batch::NodePositions(v);
            for d in data.iter_mut().skip(1) {
                *d = Some(Batch::EngineOnly(Box::new(b.clone())));
            }
            data[0] = Some(b);
        }
        Batch::NodePositions(_) | Batch::EngineOnly(_) => {}
        b @ Batch::Until { .. } => until(b, &mut marks),
        // Written by the front end itself (`PUT /api/v1/uavs/{uav}`), never published.
        Batch::UavMavlink { .. } => {}
    }
    if let Some(t) = then {
        until(t, &mut marks);
    }
    let mut out = Vec::new();
    for (k, (d, mut m)) in data.into_iter().zip(marks).enumerate() {
        let msg = match d {
            Some(batch) => InMsg { batch, then: m },
            None if !m.is_empty() => {
                let batch = m.remove(0);
                InMsg { batch, then: m }
            }
            None => continue,
        };
        out.push((k as u32, msg));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::RssiReport;

    fn report(uav: &str, t: f64) -> RssiReport {
        RssiReport { t, uav: uav.into(), node: "gs-a".into(), rssi_dbm: -60.0 }
    }

    #[test]
    fn a_batch_is_split_by_the_partition_of_each_uav_in_order() {
        let uavs = ["u1", "u2", "u3", "u4", "u5", "u6"];
        let v: Vec<_> = (0..24).map(|i| report(uavs[i % 6], i as f64)).collect();
        let parts = split(Batch::Reports(v.clone()), None, 4);
        let mut seen = 0;
        for (k, m) in &parts {
            let Batch::Reports(items) = &m.batch else { panic!("{m:?}") };
            assert!(items.iter().all(|r| partition_of(&r.uav, 4) == *k));
            assert!(items.windows(2).all(|w| w[0].t < w[1].t), "order kept within a part");
            assert!(m.then.is_empty());
            seen += items.len();
        }
        assert_eq!(seen, v.len(), "every report in exactly one part");
    }

    #[test]
    fn node_items_and_node_watermarks_reach_every_partition() {
        let spec = NodeSpec { node: "gs-a".into(), pos: Some([0.0; 3]), p0_dbm: None, gamma: None };
        let parts = split(Batch::Node(spec.clone()), None, 3);
        assert_eq!(parts.len(), 3);
        let engine_only = Batch::EngineOnly(Box::new(Batch::Node(spec.clone())));
        assert!(parts.iter().all(|(_, m)| m.batch == engine_only), "stored by the front end, applied by all");
        let pos = NodePosition { t: 3.0, node: "gs-a".into(), x: 1.0, y: 2.0, z: 3.0 };
        let parts = split(Batch::NodePositions(vec![pos.clone()]), None, 3);
        let stored: Vec<_> = parts.iter().filter(|(_, m)| matches!(m.batch, Batch::NodePositions(_))).collect();
        assert_eq!((stored.len(), stored[0].0), (1, 0), "positions stored by partition 0's copy only");
        assert_eq!(parts.len(), 3);
        let mark = Batch::Until { nodes: vec!["gs-a".into()], uavs: vec!["u1".into()], t: 5.0 };
        let parts = split(Batch::Reports(vec![report("u1", 4.0)]), Some(mark), 3);
        assert_eq!(parts.len(), 3, "the node's watermark goes to every partition");
        let home = partition_of("u1", 3);
        for (k, m) in &parts {
            let until = if *k == home { &m.then[0] } else { &m.batch };
            let Batch::Until { nodes, uavs, t } = until else { panic!("{m:?}") };
            assert_eq!((nodes.as_slice(), *t), (&["gs-a".to_string()][..], 5.0));
            assert_eq!(uavs.is_empty(), *k != home, "a UAV's watermark only to its own partition");
        }
    }

    #[test]
    fn a_part_too_large_for_one_message_is_cut_in_order_with_its_watermark_last() {
        let items: Vec<_> = (0..5000).map(|i| report("u1", i as f64)).collect();
        let then = vec![Batch::Until { nodes: vec!["gs-a".into()], uavs: vec![], t: 9e9 }];
        let bodies = encoded(InMsg { batch: Batch::Reports(items.clone()), then: then.clone() }, 64 * 1024).unwrap();
        assert!(bodies.len() > 1, "{} bytes in one", bodies[0].len());
        let msgs: Vec<InMsg> = bodies.iter().map(|b| serde_json::from_slice(b).unwrap()).collect();
        assert!(bodies.iter().all(|b| b.len() <= 64 * 1024));
        let back: Vec<_> = msgs
            .iter()
            .flat_map(|m| match &m.batch {
                Batch::Reports(v) => v.clone(),
                b => panic!("{b:?}"),
            })
            .collect();
        assert_eq!(back, items, "every report once, in order");
        assert!(msgs[..msgs.len() - 1].iter().all(|m| m.then.is_empty()));
        assert_eq!(msgs.last().unwrap().then, then);
        // A group of parts is one JSON array of them (what a worker reads).
        let group: Vec<InMsg> =
            serde_json::from_slice(&[b"[", &bodies[0][..], b",", &bodies[1][..], b"]"].concat()).unwrap();
        assert_eq!(group, msgs[..2]);
    }

    #[test]
    fn messages_survive_the_wire() {
        let m = InMsg {
            batch: Batch::Reports(vec![report("u.1", 1.25)]),
            then: vec![Batch::Until { nodes: vec!["gs-a".into()], uavs: vec![], t: 2.0 }],
        };
        let back: InMsg = serde_json::from_slice(&serde_json::to_vec(&m).unwrap()).unwrap();
        assert_eq!(back, m);
        let spec = NodeSpec { node: "relay".into(), pos: None, p0_dbm: Some(-45.0), gamma: None };
        let pos = NodePosition { t: 3.0, node: "relay".into(), x: 1.0, y: 2.0, z: 3.0 };
        let engine_only = Batch::EngineOnly(Box::new(Batch::Node(spec.clone())));
        for batch in [Batch::Node(spec), Batch::NodePositions(vec![pos]), engine_only] {
            let m = InMsg { batch, then: Vec::new() };
            let back: InMsg = serde_json::from_slice(&serde_json::to_vec(&m).unwrap()).unwrap();
            assert_eq!(back, m);
        }
    }
}
