//! `swarmloc serve`: the options of the ground-station server, mapped onto
//! [`crate::server::ServerConfig`]. Every option is also an environment variable
//! (`SWARMLOC_<FLAG>`) and a key of the TOML config file (`[serve]` table).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;

use crate::engine::schedule::{FixTimes, ScheduleConfig};
use crate::engine::{EngineConfig, GammaMode, MethodKind};
use crate::estimation::params::NoiseParams;
use crate::model::Origin;
use crate::server::ServerConfig;
use crate::server::auth::{Auth, RateLimit};
use crate::storage::SyncMode;

/// Options of `swarmloc serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Address to listen on. Without tokens only a loopback address is accepted (see --insecure).
    #[arg(long, env = "SWARMLOC_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,

    /// The database: a SQLite file (created if missing), or a PostgreSQL server as
    /// `postgres://user:password@host:port/dbname` (the database must exist); migrated at
    /// start-up either way.
    #[arg(long, env = "SWARMLOC_DB", default_value = "./swarmloc.db", value_name = "FILE|URL")]
    pub db: crate::storage::DbLocation,

    /// Durability of each commit: `full` fsyncs every group commit (survives power loss);
    /// `normal` (WAL) survives a crash of the process but not of the machine.
    #[arg(long, env = "SWARMLOC_SYNC", default_value = "full")]
    pub sync: SyncMode,

    /// Positioning method.
    #[arg(long, env = "SWARMLOC_METHOD", value_enum, default_value = "tight")]
    pub method: MethodKind,

    #[command(flatten)]
    pub engine: EngineArgs,

    /// Engine worker threads (UAVs are sharded over them); 0 = one per CPU core.
    #[arg(long, env = "SWARMLOC_SHARDS", default_value_t = 0)]
    pub shards: usize,

    /// Keep raw reports, IMU samples and node positions this long (s); 0 keeps them forever.
    #[arg(long, env = "SWARMLOC_RETENTION_S", default_value_t = 604_800.0)]
    pub retention_s: f64,

    /// Keep stored fixes (the tracks) this long (s); 0 keeps them forever. At least --resume-s.
    #[arg(long, env = "SWARMLOC_FIX_RETENTION_S", default_value_t = 0.0)]
    pub fix_retention_s: f64,

    /// Seconds of stored inputs replayed into the engine at start-up so tracks continue.
    #[arg(long, env = "SWARMLOC_RESUME_S", default_value_t = 30.0)]
    pub resume_s: f64,

    /// A UAV without data for this long (s) stops counting against --max-uavs and its filter is
    /// evicted (freeing its memory); when it sends again it starts afresh, as after a restart.
    /// At least --resume-s.
    #[arg(long, env = "SWARMLOC_UAV_IDLE_S", default_value_t = crate::server::DEFAULT_UAV_IDLE_S)]
    pub uav_idle_s: f64,

    /// UAVs live at once (data within --uav-idle-s); a batch naming one more is refused with 429
    /// `too_many_uavs` and Retry-After. 0 = no cap.
    #[arg(long, env = "SWARMLOC_MAX_UAVS", default_value_t = crate::server::DEFAULT_MAX_UAVS)]
    pub max_uavs: usize,

    /// Largest request body (bytes); larger ones get 413.
    #[arg(long, env = "SWARMLOC_MAX_BODY_BYTES", default_value_t = 4 << 20)]
    pub max_body_bytes: usize,

    /// Largest WebSocket frame or message (bytes); larger ones close the connection with 1009.
    #[arg(long, env = "SWARMLOC_MAX_WS_MESSAGE_BYTES", default_value_t = 4 << 20)]
    pub max_ws_message_bytes: usize,

    /// Reject data whose time is more than this (s) ahead of the server clock.
    #[arg(long, env = "SWARMLOC_FUTURE_MARGIN_S", default_value_t = 5.0)]
    pub future_margin_s: f64,

    /// Reject data older than this (s).
    #[arg(long, env = "SWARMLOC_MAX_AGE_S", default_value_t = 3600.0)]
    pub max_age_s: f64,

    /// Refuse positions (node declarations, moving-node positions, GPS) farther than this (m)
    /// from the site's centre (422 naming the field): (0, 0, 0) with --origin, otherwise the
    /// declared fixed nodes' median.
    #[arg(long, env = "SWARMLOC_SITE_RADIUS_M", default_value_t = crate::ingest::validate::DEFAULT_SITE_RADIUS_M)]
    pub site_radius_m: f64,

    /// Time limit of one HTTP request (s); 408 beyond.
    #[arg(long, env = "SWARMLOC_REQUEST_TIMEOUT_S", default_value_t = 30.0)]
    pub request_timeout_s: f64,

    /// A client must send a whole request head within this (s), counted from the connection's
    /// opening or the end of the previous answer; slower ones are disconnected.
    #[arg(long, env = "SWARMLOC_HEADER_READ_TIMEOUT_S", default_value_t = 10.0)]
    pub header_read_timeout_s: f64,

    /// Close a keep-alive connection idle (no request, no byte) for this long (s).
    #[arg(long, env = "SWARMLOC_IDLE_TIMEOUT_S", default_value_t = 60.0)]
    pub idle_timeout_s: f64,

    /// Without tokens: further names the server answers to in `Host` besides localhost and its
    /// IP addresses (against DNS rebinding; others get 421), comma-separated; `*` = any.
    #[arg(long, env = "SWARMLOC_ALLOWED_HOSTS", value_delimiter = ',')]
    pub allowed_hosts: Vec<String>,

    /// Without tokens: web origins (`https://dash.example.com`) besides the server's own whose
    /// pages may post and open WebSockets (others get 403), comma-separated; `*` = any.
    #[arg(long, env = "SWARMLOC_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origins: Vec<String>,

    /// HTTP connections open at once; one more is answered 503 (Retry-After: 1) and closed.
    #[arg(long, env = "SWARMLOC_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,

    /// Time a WebSocket client (live or ingest) has to take one frame before it is dropped with
    /// close 1008 (s).
    #[arg(long, env = "SWARMLOC_WS_WRITE_TIMEOUT_S", default_value_t = 10.0)]
    pub ws_write_timeout_s: f64,

    /// `/healthz` answers 503 when a commit has been in progress for longer than this (s): the
    /// disk is stalled.
    #[arg(long, env = "SWARMLOC_COMMIT_OVERDUE_S", default_value_t = 10.0)]
    pub commit_overdue_s: f64,

    /// Cap on the database size in bytes (0 = none): writes beyond it are refused with 503 and
    /// `Retry-After`, as on a full disk.
    #[arg(long, env = "SWARMLOC_MAX_DB_BYTES", default_value_t = 0)]
    pub max_db_bytes: u64,

    /// Live fixes buffered per WebSocket client before it is told it lagged and resynchronised.
    #[arg(long, env = "SWARMLOC_LIVE_BUFFER", default_value_t = 1024)]
    pub live_buffer: usize,

    /// WGS84 origin `lat,lon,alt` of the local ENU frame: fixes then also carry lat/lon/alt.
    #[arg(long, env = "SWARMLOC_ORIGIN", value_parser = parse_origin)]
    pub origin: Option<Origin>,

    /// Also ingest over MQTT from this broker: `mqtt://host[:port][?client_id=ID]` (README
    /// "MQTT"). Topics `swarmloc/v1/...` and ESPresense's `espresense/devices/{device}/{room}`.
    #[arg(long, env = "SWARMLOC_MQTT", value_name = "URL")]
    pub mqtt: Option<String>,

    /// With --mqtt: publish every live fix on `swarmloc/v1/fixes/{uav}`.
    #[arg(long, env = "SWARMLOC_MQTT_PUBLISH_FIXES")]
    pub mqtt_publish_fixes: bool,

    #[command(flatten)]
    pub mavlink: MavlinkArgs,

    /// Listen for the vehicles' MAVLink telemetry at `udpin:ADDR:PORT` and ingest each mapped
    /// vehicle's LOCAL_POSITION_NED velocity and ALTITUDE as IMU samples (README "MAVLink in").
    /// Needs --origin.
    #[arg(long, env = "SWARMLOC_MAVLINK_IN", value_name = "udpin:ADDR:PORT", value_parser = parse_mavlink_in)]
    pub mavlink_in: Option<SocketAddr>,

    /// Serve on a non-loopback address without tokens (anyone on the network may write).
    #[arg(long, env = "SWARMLOC_INSECURE")]
    pub insecure: bool,

    /// File of access tokens, one `role:token` per line (roles: read, ingest, admin).
    #[arg(long, env = "SWARMLOC_TOKENS_FILE", value_name = "FILE")]
    pub tokens_file: Option<PathBuf>,

    /// Access tokens inline, comma-separated `role:token` (never logged).
    #[arg(long, env = "SWARMLOC_TOKENS", hide_env_values = true)]
    pub tokens: Option<String>,

    /// Requests per second allowed per token (per client IP without tokens); `inf` = no limit.
    #[arg(long, env = "SWARMLOC_RATE_LIMIT_PER_S", default_value_t = RateLimit::default().requests_per_s)]
    pub rate_limit_per_s: f64,

    /// Burst of requests allowed above the rate limit.
    #[arg(long, env = "SWARMLOC_RATE_BURST", default_value_t = RateLimit::default().burst)]
    pub rate_burst: u32,

    /// Cluster mode: NATS servers of the JetStream ingest bus, comma-separated
    /// (`nats://host:4222,nats://host2:4222`); needs --db postgres://… (README "Cluster").
    #[arg(long, env = "SWARMLOC_NATS", value_name = "URL[,URL…]", value_delimiter = ',')]
    pub nats: Vec<String>,

    /// With --nats: what this instance does: `frontend` (the API; publishes to the stream),
    /// `worker` (the engine over the partitions it owns) or `all` (both; the default).
    #[arg(long, env = "SWARMLOC_ROLE", value_enum)]
    pub role: Option<crate::cluster::Role>,

    /// With --nats: partitions of the ingest stream (UAVs are split by a stable hash of their id);
    /// every instance of a cluster must give the same.
    #[arg(long, env = "SWARMLOC_NATS_PARTITIONS", default_value_t = 16)]
    pub nats_partitions: u32,

    /// With --nats: replicas of the streams and buckets (3 on a three-node NATS cluster: an
    /// acknowledged batch is then on a quorum).
    #[arg(long, env = "SWARMLOC_NATS_REPLICAS", default_value_t = 1)]
    pub nats_replicas: usize,

    /// With --nats: a worker that has not renewed its lease on a partition for this long (s)
    /// loses it to another worker.
    #[arg(long, env = "SWARMLOC_NATS_LEASE_S", default_value_t = 3.0)]
    pub nats_lease_s: f64,

    /// With --nats: this instance's name in the cluster (default: host name and process id).
    #[arg(long, env = "SWARMLOC_NATS_INSTANCE")]
    pub nats_instance: Option<String>,

    /// Failed authentications (401) from one client address within a minute after which its
    /// requests are refused (429) until the minute ends: a bound on guessing tokens.
    #[arg(long, env = "SWARMLOC_AUTH_FAILURES_PER_MIN", default_value_t = RateLimit::default().auth_failures_per_min)]
    pub auth_failures_per_min: u32,
}

/// The engine and scheduler options, shared by `serve` and `evaluate` (everything but the
/// method), so a server run can be replayed with the very same settings. They carry no `env`
/// attribute: `cli::command` names their variables per subcommand (`SWARMLOC_SIGMA_V_DB` for
/// `serve`, `SWARMLOC_EVALUATE_SIGMA_V_DB` for `evaluate`).
#[derive(Debug, Clone, Args)]
pub struct EngineArgs {
    /// Path-loss exponent γ: `fixed` (from the node registry) or `adaptive` (estimated online).
    #[arg(long, default_value = "fixed", value_name = "fixed|adaptive")]
    pub gamma: GammaMode,
    /// White RSS noise σv (dB).
    #[arg(long, default_value_t = NoiseParams::default().sigma_v_db, value_name = "DB")]
    pub sigma_v_db: f64,
    /// Stationary σφ (dB) of the Gauss–Markov shadowing.
    #[arg(long, default_value_t = NoiseParams::default().sigma_phi_db, value_name = "DB")]
    pub sigma_phi_db: f64,
    /// Correlation time T (s) of the shadowing.
    #[arg(long, default_value_t = NoiseParams::default().tau_s, value_name = "S")]
    pub tau_s: f64,
    /// Range random-walk intensity q_d (m²/s).
    #[arg(long, default_value_t = NoiseParams::default().q_d, value_name = "M2_PER_S")]
    pub q_d: f64,
    /// Window M (s) of least-squares ranging and adaptive γ.
    #[arg(long, default_value_t = EngineConfig::default().window_s, value_name = "S")]
    pub window_s: f64,
    /// A link is fresh for a fix when its last report is at most this old (s).
    #[arg(long, default_value_t = EngineConfig::default().link_timeout_s, value_name = "S")]
    pub link_timeout_s: f64,
    /// Fewest fresh links for a fix.
    #[arg(long, default_value_t = EngineConfig::default().min_links, value_name = "N")]
    pub min_links: usize,
    /// P0 (dBm at 1 m) assumed for a node without calibration.
    #[arg(long, default_value_t = EngineConfig::default().default_p0_dbm, value_name = "DBM")]
    pub default_p0_dbm: f64,
    /// γ assumed for a node without calibration.
    #[arg(long, default_value_t = EngineConfig::default().default_gamma, value_name = "GAMMA")]
    pub default_gamma: f64,
    /// Tuning of the `tight` filter as a JSON object of `TightParams` fields, the others at their
    /// defaults, e.g. `{"self_calibrate": false}` (README "Self-calibration").
    #[arg(long, value_name = "JSON")]
    pub tight: Option<String>,
    /// Priors and drift of the node channel estimates as a JSON object of `ChannelPrior` fields,
    /// e.g. `{"unknown_p0_sigma_db": 6}`.
    #[arg(long, value_name = "JSON")]
    pub channel_prior: Option<String>,
    /// Fixes per second per UAV, on the clock-aligned grid t = k / rate.
    #[arg(long, default_value_t = ScheduleConfig::default().fix_rate_hz, value_name = "HZ")]
    pub fix_rate_hz: f64,
    /// When fixes are made: `grid` (every UAV at every grid time) or `broadcast` (each UAV as
    /// soon as its broadcast's reports are in, and at a grid time when it had none in the period
    /// before; at most 2 × the fix rate). README "Scheduling".
    #[arg(long, default_value_t = ScheduleConfig::default().fix_times, value_name = "grid|broadcast")]
    pub fix_times: FixTimes,
    /// Extra hold (s) behind the slowest source before inputs are applied. Each node's and UAV's
    /// inputs are applied as soon as every active source has passed them (README "Scheduling");
    /// raise this only when one node's reports reach the server out of time order (several
    /// gateways relaying it).
    #[arg(long, default_value_t = ScheduleConfig::default().reorder_window_s, value_name = "S")]
    pub reorder_window_s: f64,
    /// Shortest time a silent node or UAV link holds back the others' inputs (s); its mean gap
    /// between deliveries sets the hold above it (README "Scheduling").
    #[arg(long, default_value_t = ScheduleConfig::default().min_hold_s, value_name = "S")]
    pub min_hold_s: f64,
    /// Longest a silent node or UAV link holds back the others' inputs (s).
    #[arg(long, default_value_t = ScheduleConfig::default().max_hold_s, value_name = "S")]
    pub max_hold_s: f64,
    /// A node more than this (s) behind the median node, or a UAV link behind the median UAV
    /// link, holds back no one; its inputs behind the others are stored and counted late.
    #[arg(long, default_value_t = ScheduleConfig::default().max_lag_s, value_name = "S")]
    pub max_lag_s: f64,
}

/// Apply `--tight` and `--channel-prior` (JSON objects; unknown fields are errors that name them)
/// to `config`: shared by `serve` and `evaluate`.
pub(crate) fn apply_filter_json(
    config: &mut EngineConfig,
    tight: Option<&str>,
    channel_prior: Option<&str>,
) -> anyhow::Result<()> {
    if let Some(json) = tight {
        config.tight = serde_json::from_str(json).with_context(|| format!("--tight {json}"))?;
    }
    if let Some(json) = channel_prior {
        config.channel = serde_json::from_str(json).with_context(|| format!("--channel-prior {json}"))?;
        config.channel.validate().map_err(anyhow::Error::msg)?;
    }
    Ok(())
}

impl EngineArgs {
    /// The engine configuration for `method`, checked.
    pub fn config(&self, method: MethodKind) -> anyhow::Result<EngineConfig> {
        let mut c = self.base_config(method);
        apply_filter_json(&mut c, self.tight.as_deref(), self.channel_prior.as_deref())?;
        Ok(c)
    }

    /// The scheduler configuration, checked.
    pub fn schedule(&self) -> anyhow::Result<ScheduleConfig> {
        let s = ScheduleConfig {
            fix_rate_hz: self.fix_rate_hz,
            fix_times: self.fix_times,
            reorder_window_s: self.reorder_window_s,
            min_hold_s: self.min_hold_s,
            max_hold_s: self.max_hold_s,
            max_lag_s: self.max_lag_s,
            ..ScheduleConfig::default()
        };
        s.validate().map_err(|e| anyhow::anyhow!("--{e}"))?;
        Ok(s)
    }

    fn base_config(&self, method: MethodKind) -> EngineConfig {
        EngineConfig {
            method,
            gamma: self.gamma,
            noise: NoiseParams {
                sigma_v_db: self.sigma_v_db,
                sigma_phi_db: self.sigma_phi_db,
                tau_s: self.tau_s,
                q_d: self.q_d,
            },
            window_s: self.window_s,
            link_timeout_s: self.link_timeout_s,
            min_links: self.min_links,
            default_p0_dbm: self.default_p0_dbm,
            default_gamma: self.default_gamma,
            ..EngineConfig::default()
        }
    }
}

/// MAVLink out (README "MAVLink"), shared by `serve` and `demo`.
#[derive(Debug, Clone, Args)]
pub struct MavlinkArgs {
    /// Send GPS_INPUT (and, with --mavlink-messages, ODOMETRY) for every fix of a UAV that has a
    /// MAVLink system id (`PUT /api/v1/uavs/{uav}` `{"mavlink_sysid": N}`), and a HEARTBEAT each
    /// second, to this peer: `udp:HOST:PORT` (= `udpout:`), `udpin:ADDR:PORT` (listen; send to
    /// every peer heard) or `tcp:HOST:PORT`; `?sysid=N` sends only that vehicle's fixes there.
    /// Repeatable. Needs --origin.
    #[arg(long = "mavlink-out", value_name = "ENDPOINT", value_parser = clap::value_parser!(crate::server::mavlink::Endpoint))]
    pub mavlink_out: Vec<crate::server::mavlink::Endpoint>,

    /// The ground station's MAVLink system id (its HEARTBEAT; GPS_INPUT is sent in each vehicle's name).
    #[arg(long, default_value_t = 255)]
    pub mavlink_sysid: u8,

    /// The ground station's MAVLink component id (190 = MAV_COMP_ID_MISSIONPLANNER).
    #[arg(long, default_value_t = 190)]
    pub mavlink_compid: u8,

    /// Fix messages per UAV and second at most (the fixes between are skipped); 0: every fix.
    #[arg(long, default_value_t = 5.0)]
    pub mavlink_rate_hz: f64,

    /// Messages per fix, comma-separated: gps_input, odometry.
    #[arg(long, default_value = "gps_input",
          value_parser = clap::value_parser!(crate::server::mavlink::Messages))]
    pub mavlink_messages: crate::server::mavlink::Messages,
}

impl MavlinkArgs {
    pub fn config(&self) -> anyhow::Result<Option<crate::server::mavlink::MavlinkConfig>> {
        if self.mavlink_out.is_empty() {
            return Ok(None);
        }
        if !(self.mavlink_rate_hz.is_finite() && self.mavlink_rate_hz >= 0.0) {
            anyhow::bail!("--mavlink-rate-hz must be a rate ≥ 0 (0: every fix), got {}", self.mavlink_rate_hz);
        }
        if !(1..=255).contains(&self.mavlink_sysid) {
            anyhow::bail!("--mavlink-sysid must be 1…255");
        }
        Ok(Some(crate::server::mavlink::MavlinkConfig {
            endpoints: self.mavlink_out.clone(),
            sysid: self.mavlink_sysid,
            compid: self.mavlink_compid,
            rate_hz: self.mavlink_rate_hz,
            messages: self.mavlink_messages,
        }))
    }
}

fn parse_mavlink_in(s: &str) -> Result<SocketAddr, String> {
    let e: crate::server::mavlink::Endpoint = s.parse()?;
    match (e.transport, e.only_sysid) {
        (crate::server::mavlink::Transport::UdpIn(a), None) => Ok(a),
        _ => Err(format!("{s:?}: MAVLink in listens on udpin:ADDR:PORT (e.g. udpin:0.0.0.0:14560)")),
    }
}

pub(crate) fn parse_origin(s: &str) -> Result<Origin, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let nums: Result<Vec<f64>, _> = parts.iter().map(|p| p.parse::<f64>()).collect();
    match nums.as_deref() {
        Ok([lat, lon, alt]) if lat.abs() <= 90.0 && lon.abs() <= 180.0 && alt.is_finite() => {
            Ok(Origin { lat: *lat, lon: *lon, alt: *alt })
        }
        _ => Err(format!("expected lat,lon,alt in degrees and metres (e.g. 52.2297,21.0122,110), got {s:?}")),
    }
}

impl ServeArgs {
    /// The server configuration these options describe.
    pub fn config(&self) -> anyhow::Result<ServerConfig> {
        let rate = RateLimit {
            requests_per_s: self.rate_limit_per_s,
            burst: self.rate_burst,
            auth_failures_per_min: self.auth_failures_per_min,
        };
        let auth = Auth::load(self.tokens_file.as_deref(), self.tokens.as_deref(), rate)?;
        let d = ServerConfig::default();
        Ok(ServerConfig {
            bind: self.bind,
            db: self.db.clone(),
            engine: self.engine.config(self.method)?,
            schedule: self.engine.schedule()?,
            auth,
            insecure: self.insecure,
            origin: self.origin,
            sync: self.sync,
            shards: if self.shards == 0 { d.shards } else { self.shards },
            retention_s: self.retention_s,
            fix_retention_s: self.fix_retention_s,
            resume_s: self.resume_s,
            uav_idle_s: self.uav_idle_s,
            max_uavs: self.max_uavs,
            max_body_bytes: self.max_body_bytes,
            max_ws_message_bytes: self.max_ws_message_bytes,
            future_margin_s: self.future_margin_s,
            max_age_s: self.max_age_s,
            site_radius_m: self.site_radius_m,
            request_timeout_s: self.request_timeout_s,
            ws_write_timeout_s: self.ws_write_timeout_s,
            header_read_timeout_s: self.header_read_timeout_s,
            idle_timeout_s: self.idle_timeout_s,
            max_connections: self.max_connections,
            commit_overdue_s: self.commit_overdue_s,
            max_db_bytes: self.max_db_bytes,
            live_buffer: self.live_buffer,
            allowed_hosts: self.allowed_hosts.clone(),
            allowed_origins: self.allowed_origins.clone(),
            mqtt: match &self.mqtt {
                Some(url) => Some(
                    crate::server::mqtt::MqttConfig::parse(url, self.mqtt_publish_fixes).map_err(anyhow::Error::msg)?,
                ),
                None if self.mqtt_publish_fixes => anyhow::bail!("--mqtt-publish-fixes needs --mqtt URL"),
                None => None,
            },
            mavlink: self.mavlink.config()?,
            mavlink_in: self.mavlink_in,
            cluster: self.cluster()?,
            resume_gate: None,
        })
    }
}

impl ServeArgs {
    fn cluster(&self) -> anyhow::Result<Option<crate::cluster::ClusterConfig>> {
        if self.nats.is_empty() {
            if let Some(r) = self.role {
                anyhow::bail!("--role {} needs --nats URL: roles are for a cluster", r.name());
            }
            return Ok(None);
        }
        let c = crate::cluster::ClusterConfig {
            servers: self.nats.clone(),
            role: self.role.unwrap_or(crate::cluster::Role::All),
            partitions: self.nats_partitions,
            replicas: self.nats_replicas,
            lease_s: self.nats_lease_s,
            instance: self.nats_instance.clone().unwrap_or_else(crate::cluster::default_instance),
        };
        c.validate()?;
        Ok(Some(c))
    }
}

pub(crate) fn run(args: ServeArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    log_effective(&config);
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(crate::server::serve(config))
}

/// What the server will run with, after flags, environment and config file were merged: the
/// first thing to check when it behaves unlike what was meant.
fn log_effective(c: &crate::server::ServerConfig) {
    let (e, n, s) = (&c.engine, &c.engine.noise, &c.schedule);
    tracing::info!(
        method = e.method.name(),
        gamma = ?e.gamma,
        sigma_v_db = n.sigma_v_db,
        sigma_phi_db = n.sigma_phi_db,
        tau_s = n.tau_s,
        q_d = n.q_d,
        min_links = e.min_links,
        fix_rate_hz = s.fix_rate_hz,
        fix_times = %s.fix_times,
        max_hold_s = s.max_hold_s,
        reorder_window_s = s.reorder_window_s,
        sync = ?c.sync,
        origin = ?c.origin,
        tokens = c.auth.enabled(),
        insecure = c.insecure,
        shards = c.shards,
        max_uavs = c.max_uavs,
        uav_idle_s = c.uav_idle_s,
        retention_s = c.retention_s,
        fix_retention_s = c.fix_retention_s,
        mqtt = c.mqtt.as_ref().map(|m| format!("{}:{}", m.host, m.port)),
        "effective configuration"
    );
}
