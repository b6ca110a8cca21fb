//! The front end's side of the ingest stream: an accepted batch, split by partition, published
//! to JetStream and acknowledged once JetStream has every part.

use std::collections::BTreeMap;

use async_nats::HeaderMap;
use async_nats::jetstream::context::PublishAckFuture;
use serde::{Deserialize, Serialize};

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

/// The publishing side of the cluster (cheap to clone).
#[derive(Clone, Debug)]
pub struct Bus {
    cluster: Cluster,
}

impl Bus {
    pub fn new(cluster: Cluster) -> Self {
        Self { cluster }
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
        self.publish_parts(parts, key.map(|k| k.key.as_str())).await?;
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
        let parts = (0..self.partitions()).map(|k| (k, InMsg { batch: Batch::Node(spec.clone()), then: Vec::new() }));
        self.publish_parts(parts.collect(), None).await?;
        let body = encode("a node", spec)?;
        self.publish_ack(subject_node_decl(&spec.node), HeaderMap::new(), body)
            .await?
            .await
            .map_err(|e| err("publishing a node declaration", e))?;
        Ok(())
    }

    async fn publish_parts(&self, parts: Vec<(u32, InMsg)>, key: Option<&str>) -> Result<(), BusError> {
        let mut acks = Vec::with_capacity(parts.len());
        for (i, (k, msg)) in parts.into_iter().enumerate() {
            let body = encode("a batch", &msg)?;
            let mut headers = HeaderMap::new();
            if let Some(key) = key {
                // A retry racing its first try publishes the same ids: JetStream keeps one.
                headers.insert(async_nats::header::NATS_MESSAGE_ID, format!("{}#{i}", kv_key(key)).as_str());
            }
            acks.push(self.publish_ack(subject_in(k), headers, body).await?);
        }
        for a in acks {
            a.await.map_err(|e| err("JetStream did not acknowledge a part of the batch", e))?;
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
        b @ (Batch::NodePositions(_) | Batch::Node(_)) => {
            if b.rows() > 0 {
                for d in data.iter_mut() {
                    *d = Some(b.clone());
                }
            }
        }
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
        assert!(parts.iter().all(|(_, m)| m.batch == Batch::Node(spec.clone())));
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
    fn messages_survive_the_wire() {
        let m = InMsg {
            batch: Batch::Reports(vec![report("u.1", 1.25)]),
            then: vec![Batch::Until { nodes: vec!["gs-a".into()], uavs: vec![], t: 2.0 }],
        };
        let back: InMsg = serde_json::from_slice(&serde_json::to_vec(&m).unwrap()).unwrap();
        assert_eq!(back, m);
        let spec = NodeSpec { node: "relay".into(), pos: None, p0_dbm: Some(-45.0), gamma: None };
        let pos = NodePosition { t: 3.0, node: "relay".into(), x: 1.0, y: 2.0, z: 3.0 };
        for batch in [Batch::Node(spec), Batch::NodePositions(vec![pos])] {
            let m = InMsg { batch, then: Vec::new() };
            let back: InMsg = serde_json::from_slice(&serde_json::to_vec(&m).unwrap()).unwrap();
            assert_eq!(back, m);
        }
    }
}
