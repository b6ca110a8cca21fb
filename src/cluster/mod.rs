//! Cluster mode (`serve --nats URL --role frontend|worker|all`): several swarmloc instances over
//! NATS JetStream and one PostgreSQL database, so that ingestion and the engine scale past one
//! process and survive the loss of any one of them.
//!
//! - **Front ends** validate a batch as a single server does, split it by partition
//!   ([`partition_of`]: FNV-1a of the UAV id, stable across builds and machines) and publish each
//!   part on `swarmloc.in.<k>` of the stream `SWARMLOC_IN` ([`Bus`]). The client's answer waits
//!   for JetStream's publish acknowledgement of every part: with `--nats-replicas 3`, a quorum of
//!   the NATS servers has stored it. Batch ids are kept in the bucket `swarmloc_batch_ids` for
//!   24 h, as the single server keeps them. A part published twice (a retry whose first try
//!   did reach the stream) is stored once: every raw table has a unique key.
//! - Node declarations and moving-node positions go to every partition (each partition's engine
//!   needs them, in order with its reports; the front end stores a declaration itself and
//!   partition 0's copy stores the positions, the other copies are for the engines only) and to
//!   `SWARMLOC_NODES` (the last of each node), which every front end follows to validate against
//!   the same node table.
//! - **Workers** own partitions through leases in the bucket `swarmloc_leases`
//!   (`server::cluster`): one owner at a time, renewed every second, lost after
//!   `--nats-lease-s` without renewal, taken over by another worker then. A worker runs each
//!   owned partition as a single server runs its engine — a group-commit writer to PostgreSQL
//!   and a scheduler over the engine, resumed from the stored inputs of the partition's UAVs —
//!   fed in stream order by the partition's durable consumer, and acknowledges a message once
//!   its rows are committed. A message redelivered after a crash is stored once (the database's
//!   unique keys) and not applied again. Fixes are stored and published on
//!   `swarmloc.fix.<uav>`, which every front end relays to its `/api/v1/live`.

pub mod bus;

use std::time::Duration;

use anyhow::{Context as _, bail};
use async_nats::jetstream::{self, kv, stream};

pub use self::bus::Bus;

/// What an instance does in a cluster (`--role`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    /// The HTTP, WebSocket, MQTT and MAVLink API: validates and publishes to the stream,
    /// serves reads from PostgreSQL and live fixes from NATS. Runs no engine.
    Frontend,
    /// The engine over the partitions it owns; serves `/healthz` and `/metrics` only.
    Worker,
    /// Both in one process.
    All,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Frontend => "frontend",
            Role::Worker => "worker",
            Role::All => "all",
        }
    }

    /// Whether this role serves the API (ingestion, reads, live).
    pub fn serves_api(self) -> bool {
        self != Role::Worker
    }

    /// Whether this role owns partitions and runs the engine.
    pub fn runs_engine(self) -> bool {
        self != Role::Frontend
    }
}

/// `--nats*` options.
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterConfig {
    /// NATS servers, `nats://host:port` (the client learns the rest of the cluster from them).
    pub servers: Vec<String>,
    pub role: Role,
    /// Partitions of the ingest stream; every instance of a cluster must agree (checked).
    pub partitions: u32,
    /// Replicas of the streams and buckets (1, or 3 with a three-node NATS cluster).
    pub replicas: usize,
    /// A worker that has not renewed a lease for this long (s) loses it.
    pub lease_s: f64,
    /// This instance's name (leases, logs).
    pub instance: String,
}

impl ClusterConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.servers.is_empty() {
            bail!("--nats needs at least one server URL (nats://host:port)");
        }
        if !(1..=1024).contains(&self.partitions) {
            bail!("--nats-partitions must be 1…1024 (got {})", self.partitions);
        }
        if !(1..=5).contains(&self.replicas) {
            bail!("--nats-replicas must be 1…5 (got {})", self.replicas);
        }
        if !(self.lease_s.is_finite() && self.lease_s >= 1.0) {
            bail!("--nats-lease-s must be at least 1 s (got {})", self.lease_s);
        }
        if self.instance.is_empty()
            || !self.instance.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        {
            bail!("--nats-instance must be letters, digits, - and _ (got {:?})", self.instance);
        }
        Ok(())
    }

    /// How long a message delivered to a worker may stay unacknowledged before JetStream gives
    /// it to the next owner: the lease, so that a new owner that waits this long after taking a
    /// partition gets the old owner's unfinished messages first, in order.
    pub fn ack_wait(&self) -> Duration {
        Duration::from_secs_f64(self.lease_s)
    }
}

/// A default instance name: host name and process id.
pub fn default_instance() -> String {
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    let host: String =
        host.trim().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).take(40).collect();
    format!("{}-{}", if host.is_empty() { "swarmloc" } else { &host }, std::process::id())
}

pub(crate) const STREAM_IN: &str = "SWARMLOC_IN";
pub(crate) const STREAM_NODES: &str = "SWARMLOC_NODES";
const BUCKET_LEASES: &str = "swarmloc_leases";
const BUCKET_WORKERS: &str = "swarmloc_workers";
const BUCKET_BATCH_IDS: &str = "swarmloc_batch_ids";
const BUCKET_CLUSTER: &str = "swarmloc_cluster";
/// How long a batch id is remembered (as `storage::writer::BATCH_ID_RETENTION_S`).
const BATCH_ID_TTL: Duration = Duration::from_secs(24 * 3600);
/// JetStream's window for dropping a part published twice under one message id.
const DUPLICATE_WINDOW: Duration = Duration::from_secs(120);

/// The ingest subject of partition `k`.
pub(crate) fn subject_in(k: u32) -> String {
    format!("swarmloc.in.{k}")
}

/// The subject a UAV's fixes are published on.
pub(crate) fn subject_fix(uav: &str) -> String {
    format!("swarmloc.fix.{}", token(uav))
}

pub(crate) const SUBJECT_FIXES: &str = "swarmloc.fix.>";
pub(crate) const SUBJECT_NODES: &str = "swarmloc.nodes.>";

/// The subject of a node's declaration in `SWARMLOC_NODES`.
pub(crate) fn subject_node_decl(node: &str) -> String {
    format!("swarmloc.nodes.decl.{}", token(node))
}

/// The subject of a moving node's newest position in `SWARMLOC_NODES`.
pub(crate) fn subject_node_pos(node: &str) -> String {
    format!("swarmloc.nodes.pos.{}", token(node))
}

/// An id as one subject token: itself when it is letters, digits, `-` and `_` only, else `~`
/// and the hex of its UTF-8 bytes (ids may hold dots, spaces, `*` or `>`, which subjects may not).
pub(crate) fn token(id: &str) -> String {
    if !id.is_empty() && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
        return id.to_owned();
    }
    let mut s = String::with_capacity(1 + 2 * id.len());
    s.push('~');
    for b in id.bytes() {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// The partition of a UAV: [`shard_of`] over the partition count.
pub fn partition_of(uav: &str, partitions: u32) -> u32 {
    shard_of(uav, partitions as usize) as u32
}

/// Shard of a UAV name: its FNV-1a hash modulo the shard count. The hash is fixed by its
/// definition (not by a library's version, as std's `DefaultHasher` is), so a UAV stays on the
/// same engine shard of a server and the same partition of a cluster across builds and machines.
pub fn shard_of(uav: &str, shards: usize) -> usize {
    (fnv1a64(uav.as_bytes()) % shards.max(1) as u64) as usize
}

/// The 64-bit FNV-1a hash of `bytes`.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// A connection to the cluster's NATS servers, with the streams and buckets set up.
#[derive(Clone)]
pub struct Cluster {
    pub config: ClusterConfig,
    pub client: async_nats::Client,
    pub js: jetstream::Context,
    pub(crate) stream_in: stream::Stream,
    pub(crate) stream_nodes: stream::Stream,
    pub(crate) leases: kv::Store,
    pub(crate) workers: kv::Store,
    pub(crate) batch_ids: kv::Store,
}

impl std::fmt::Debug for Cluster {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cluster").field("config", &self.config).finish_non_exhaustive()
    }
}

impl Cluster {
    /// Connect, and create the streams and buckets that do not exist yet (idempotent: every
    /// instance does it at start-up).
    pub async fn connect(config: ClusterConfig) -> anyhow::Result<Self> {
        config.validate()?;
        let addrs: Vec<async_nats::ServerAddr> = config
            .servers
            .iter()
            .map(|s| s.parse().with_context(|| format!("--nats {s:?} is not a NATS server URL (nats://host:port)")))
            .collect::<anyhow::Result<_>>()?;
        let client = async_nats::ConnectOptions::new()
            .name(format!("swarmloc {} {}", config.role.name(), config.instance))
            .connection_timeout(Duration::from_secs(5))
            .request_timeout(Some(Duration::from_secs(5)))
            .retry_on_initial_connect()
            .connect(addrs)
            .await
            .with_context(|| format!("connecting to NATS at {}", config.servers.join(",")))?;
        let js = jetstream::new(client.clone());
        let wait = async {
            // With `retry_on_initial_connect` the first request waits for the connection;
            // JetStream may also need a moment to elect a leader after the servers start.
            let mut last = None;
            for _ in 0..30 {
                match Self::setup(&config, &js).await {
                    Ok(s) => return Ok(s),
                    Err(e) => {
                        tracing::debug!(error = %format!("{e:#}"), "JetStream not ready; retrying");
                        last = Some(e);
                        tokio::time::sleep(Duration::from_millis(500)).await;
                    }
                }
            }
            Err(last.unwrap_or_else(|| anyhow::anyhow!("JetStream not ready")))
        };
        let (stream_in, stream_nodes, leases, workers, batch_ids) =
            wait.await.with_context(|| format!("setting up JetStream at {}", config.servers.join(",")))?;
        Ok(Self { config, client, js, stream_in, stream_nodes, leases, workers, batch_ids })
    }

    async fn setup(
        config: &ClusterConfig,
        js: &jetstream::Context,
    ) -> anyhow::Result<(stream::Stream, stream::Stream, kv::Store, kv::Store, kv::Store)> {
        let replicas = config.replicas;
        let stream_in = js
            .get_or_create_stream(stream::Config {
                name: STREAM_IN.into(),
                description: Some("swarmloc: accepted ingest batches, one subject per partition".into()),
                subjects: vec!["swarmloc.in.*".into()],
                // Each partition has one durable consumer: a message is deleted once acknowledged.
                retention: stream::RetentionPolicy::WorkQueue,
                storage: stream::StorageType::File,
                num_replicas: replicas,
                duplicate_window: DUPLICATE_WINDOW,
                ..Default::default()
            })
            .await
            .context("creating stream SWARMLOC_IN")?;
        let stream_nodes = js
            .get_or_create_stream(stream::Config {
                name: STREAM_NODES.into(),
                description: Some("swarmloc: the last declaration and position of every node".into()),
                subjects: vec![SUBJECT_NODES.into()],
                max_messages_per_subject: 1,
                storage: stream::StorageType::File,
                num_replicas: replicas,
                ..Default::default()
            })
            .await
            .context("creating stream SWARMLOC_NODES")?;
        let lease = Duration::from_secs_f64(config.lease_s);
        let leases = bucket(js, BUCKET_LEASES, lease, replicas).await?;
        let workers = bucket(js, BUCKET_WORKERS, lease, replicas).await?;
        let batch_ids = bucket(js, BUCKET_BATCH_IDS, BATCH_ID_TTL, replicas).await?;
        let cluster = bucket(js, BUCKET_CLUSTER, Duration::ZERO, replicas).await?;
        // Every instance must split by the same partition count, or a UAV's inputs would reach
        // two partitions.
        let mine = config.partitions.to_string();
        match cluster.create("partitions", mine.clone().into()).await {
            Ok(_) => {}
            Err(e) if e.kind() == kv::CreateErrorKind::AlreadyExists => {
                let theirs = cluster.get("partitions").await.context("reading the cluster's partition count")?;
                let theirs = theirs.map(|b| String::from_utf8_lossy(&b).into_owned()).unwrap_or_default();
                if theirs != mine {
                    bail!(
                        "this cluster has {theirs} partitions and this instance was started with --nats-partitions {mine}: every instance must use the same"
                    );
                }
            }
            Err(e) => return Err(e).context("recording the cluster's partition count"),
        }
        Ok((stream_in, stream_nodes, leases, workers, batch_ids))
    }
}

/// A key-value bucket (one value per key, entries dropped after `max_age`; zero: kept), created
/// if missing. Its stream is made here, as a key-value bucket's stream is laid out, rather than
/// by the client's `create_key_value`: that one first reads the account's limits in a form
/// NATS 2.9 (Debian 12's) does not answer in.
async fn bucket(js: &jetstream::Context, name: &str, max_age: Duration, replicas: usize) -> anyhow::Result<kv::Store> {
    js.get_or_create_stream(stream::Config {
        name: format!("KV_{name}"),
        subjects: vec![format!("$KV.{name}.>")],
        max_messages_per_subject: 1,
        max_age,
        // JetStream wants the window for duplicates within the age limit.
        duplicate_window: if max_age.is_zero() { DUPLICATE_WINDOW } else { max_age.min(DUPLICATE_WINDOW) },
        storage: stream::StorageType::File,
        num_replicas: replicas,
        allow_rollup: true,
        deny_delete: true,
        allow_direct: true,
        discard: stream::DiscardPolicy::New,
        ..Default::default()
    })
    .await
    .with_context(|| format!("creating bucket {name}"))?;
    js.get_key_value(name).await.with_context(|| format!("opening bucket {name}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_become_subject_tokens_without_collisions() {
        assert_eq!(token("uav-7_a"), "uav-7_a");
        assert_eq!(token("a.b"), "~612e62");
        assert_eq!(token("x y>"), "~7820793e");
        assert_eq!(token("~61"), "~7e3631", "a token-like id is encoded too");
        assert_ne!(token("a.b"), token("a_b"));
        assert_eq!(subject_fix("u 1"), "swarmloc.fix.~752031");
    }

    #[test]
    fn shards_and_partitions_come_from_a_fixed_hash() {
        // FNV-1a's published test values: the shard of a name cannot change with a build.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
        assert_eq!(shard_of("foobar", 4), (0x8594_4171_f739_67e8_u64 % 4) as usize);
        assert_eq!(shard_of("anything", 1), 0);
        assert_eq!(shard_of("anything", 0), 0, "no shards counts as one");
        for uav in ["u1", "uav-2", "ü"] {
            assert_eq!(partition_of(uav, 16) as usize, shard_of(uav, 16));
        }
    }

    #[test]
    fn bad_options_are_refused_by_name() {
        let ok = ClusterConfig {
            servers: vec!["nats://127.0.0.1:4222".into()],
            role: Role::All,
            partitions: 16,
            replicas: 1,
            lease_s: 3.0,
            instance: "a-1".into(),
        };
        assert!(ok.validate().is_ok());
        let e = ClusterConfig { partitions: 0, ..ok.clone() }.validate().unwrap_err().to_string();
        assert!(e.contains("--nats-partitions"), "{e}");
        let e = ClusterConfig { lease_s: 0.5, ..ok.clone() }.validate().unwrap_err().to_string();
        assert!(e.contains("--nats-lease-s"), "{e}");
        let e = ClusterConfig { instance: "a b".into(), ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("--nats-instance"), "{e}");
    }
}
