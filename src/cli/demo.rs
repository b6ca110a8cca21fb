//! `swarmloc demo`: the server in-process on a bound listener (SQLite in a temporary file unless
//! `--db`), its nodes registered and a simulated swarm — several UAVs, a moving reference node
//! with its positions posted, IMU — driven over real HTTP in real time until Ctrl-C, with the
//! trace looped and its times rebased to now. Prints the URL of the live map on stdout.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use clap::Args;

use super::load::drive::{self, SendStats, Shared, Target, Transport};
use super::load::live::Departures;
use super::load::sim::{self, SwarmSpec};
use super::load::swarm::{Swarm, unix_now};
use crate::server::auth::{Auth, RateLimit};
use crate::server::{self, ServerConfig};

/// Options of `swarmloc demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Address to serve on (the printed URL uses 127.0.0.1 for an unspecified address).
    #[arg(long, env = "SWARMLOC_DEMO_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// SQLite database file; a temporary file (deleted on exit) when not given.
    #[arg(long, env = "SWARMLOC_DEMO_DB")]
    pub db: Option<PathBuf>,
    /// Number of simulated UAVs.
    #[arg(long, env = "SWARMLOC_DEMO_UAVS", default_value_t = 4)]
    pub uavs: usize,
    /// Number of reference nodes (one of them moves).
    #[arg(long, env = "SWARMLOC_DEMO_NODES", default_value_t = 6)]
    pub nodes: usize,
    /// Reports per second of each UAV–node link.
    #[arg(long, env = "SWARMLOC_DEMO_RATE", default_value_t = 10.0)]
    pub rate: f64,
    /// Seed of the simulated swarm.
    #[arg(long, env = "SWARMLOC_DEMO_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Seconds of flight to simulate; the demo plays it forward, then backward, and loops (no jump).
    #[arg(long, env = "SWARMLOC_DEMO_SIM_SECONDS", default_value_t = 120.0)]
    pub sim_seconds: f64,
    /// File of access tokens, one `role:token` per line (as `serve --tokens-file`): the server
    /// then requires them, and the page wants `?token=READ_TOKEN` in its URL. The demo's own swarm
    /// uses an admin token it draws at random and never writes anywhere.
    #[arg(long, env = "SWARMLOC_DEMO_TOKENS_FILE", value_name = "FILE")]
    pub tokens_file: Option<PathBuf>,
    /// Serve on a non-loopback --bind without tokens (anyone on the network may write), as
    /// `serve --insecure`.
    #[arg(long, env = "SWARMLOC_DEMO_INSECURE")]
    pub insecure: bool,
    /// WGS84 origin `lat,lon,alt` of the simulated site (fixes then carry lat/lon/alt). With
    /// --mavlink-out and no origin, [`DEFAULT_ORIGIN`] is used (and printed).
    #[arg(long, env = "SWARMLOC_DEMO_ORIGIN", value_parser = super::serve::parse_origin)]
    pub origin: Option<crate::model::Origin>,
    /// MAVLink out as for `serve`; the demo's UAVs get system ids 1…N.
    #[command(flatten)]
    pub mavlink: super::serve::MavlinkArgs,
}

/// The demo's site when MAVLink needs one and none is given: 52.2297° N, 21.0122° E, 110 m.
pub(crate) const DEFAULT_ORIGIN: crate::model::Origin = crate::model::Origin { lat: 52.2297, lon: 21.0122, alt: 110.0 };

/// A database file that is removed (with its WAL and shared-memory files) when dropped.
struct TempDb(PathBuf);

impl TempDb {
    fn new() -> Self {
        let name = format!("swarmloc-demo-{}-{}.sqlite", std::process::id(), unix_now() as u64);
        Self(std::env::temp_dir().join(name))
    }
}

impl Drop for TempDb {
    fn drop(&mut self) {
        for suffix in ["", "-wal", "-shm", "-journal"] {
            let mut p = self.0.clone().into_os_string();
            p.push(suffix);
            let _ = std::fs::remove_file(PathBuf::from(p));
        }
    }
}

pub(crate) fn run(args: DemoArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(run_async(args))
}

/// The URL a browser on this machine opens for a server bound at `addr`.
pub(crate) fn page_url(addr: SocketAddr) -> String {
    let host = if addr.ip().is_unspecified() { "127.0.0.1".to_string() } else { addr.ip().to_string() };
    let host = if host.contains(':') { format!("[{host}]") } else { host };
    format!("http://{host}:{}/", addr.port())
}

async fn run_async(args: DemoArgs) -> anyhow::Result<()> {
    let spec = SwarmSpec {
        uavs: args.uavs,
        nodes: args.nodes,
        rate_hz: args.rate,
        duration_s: args.sim_seconds,
        seed: args.seed,
    };
    // Forward then backward: the demo loops over it without a jump back to the start.
    let trace = tokio::task::spawn_blocking(move || sim::simulated_trace(&spec).map(|t| sim::palindrome(&t))).await??;
    let listener =
        tokio::net::TcpListener::bind(&args.bind).await.with_context(|| format!("binding --bind {}", args.bind))?;
    let addr = listener.local_addr()?;
    let temp = args.db.is_none().then(TempDb::new);
    let db = args.db.clone().or_else(|| temp.as_ref().map(|t| t.0.clone())).context("no database path")?;
    let mavlink = args.mavlink.config()?;
    let origin = match (args.origin, &mavlink) {
        (Some(o), _) => Some(o),
        (None, Some(_)) => {
            let o = DEFAULT_ORIGIN;
            println!(
                "swarmloc demo: origin {},{},{} (the default; --origin lat,lon,alt to set it)",
                o.lat, o.lon, o.alt
            );
            Some(o)
        }
        (None, None) => None,
    };
    // With a tokens file, the demo's own swarm gets a random admin token of its own.
    let own_token = args.tokens_file.as_ref().map(|_| random_token());
    let auth = match &args.tokens_file {
        Some(path) => {
            let own = own_token.as_deref().map(|t| format!("admin:{t}"));
            Auth::load(Some(path), own.as_deref(), RateLimit::default())?
        }
        None => Auth::disabled(),
    };
    let (stop_server, server_stopped) = tokio::sync::oneshot::channel::<()>();
    let config = ServerConfig {
        bind: addr,
        db: db.clone().into(),
        origin,
        mavlink,
        auth,
        insecure: args.insecure,
        ..ServerConfig::default()
    };
    let mut server = tokio::spawn(server::run(config, listener, async move {
        let _ = server_stopped.await;
    }));
    let base = format!("http://127.0.0.1:{}", addr.port());
    let base = if addr.ip().is_loopback() || addr.ip().is_unspecified() { base } else { format!("http://{addr}") };
    let client = reqwest::Client::new();
    wait_healthy(&client, &base, &mut server).await?;
    let token = own_token.as_deref();
    super::load::register_nodes(&client, &base, token, &trace).await?;
    if !args.mavlink.mavlink_out.is_empty() {
        for (i, uav) in trace.uavs.iter().enumerate().take(254) {
            let sysid = i + 1;
            let mut req = client.put(format!("{base}/api/v1/uavs/{uav}"));
            if let Some(t) = token {
                req = req.bearer_auth(t);
            }
            let r = req.json(&serde_json::json!({ "mavlink_sysid": sysid })).send().await?;
            anyhow::ensure!(r.status().is_success(), "mapping {uav} to MAVLink system id {sysid}: {}", r.status());
            println!("swarmloc demo: {uav} is MAVLink system id {sysid}");
        }
    }
    println!("swarmloc demo: {} UAVs, {} nodes at {} Hz; database {}", args.uavs, args.nodes, args.rate, db.display());
    if args.tokens_file.is_some() {
        println!(
            "open {}?token=READ_TOKEN (a read token of {})",
            page_url(addr),
            args.tokens_file.as_ref().map_or(String::new(), |p| p.display().to_string())
        );
    } else {
        println!("open {}", page_url(addr));
    }

    let target =
        Target { base, others: Vec::new(), token: own_token, transport: Transport::Http, concurrency: 2, ws_window: 1 };
    let shared = Shared {
        stats: Arc::new(Mutex::new(SendStats::default())),
        departures: Arc::new(Mutex::new(Departures::new(trace.uavs.len()))),
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let swarm = Swarm::new(trace, unix_now(), 500, 0.1)?;
    let driver = {
        let shared = shared.clone();
        tokio::spawn(async move { drive::drive(swarm, &target, &shared, None, stop_rx, &|_| {}).await })
    };
    let errors = tokio::spawn(report_errors(shared.clone()));
    tokio::select! {
        r = tokio::signal::ctrl_c() => r.context("waiting for Ctrl-C")?,
        r = sigterm() => r?,
    }
    eprintln!("stopping: draining the swarm, then the server");
    let _ = stop_tx.send(true);
    errors.abort();
    driver.await.context("the swarm driver panicked")??;
    let _ = stop_server.send(());
    server.await.context("the server task panicked")??;
    drop(temp);
    Ok(())
}

async fn sigterm() -> anyhow::Result<()> {
    #[cfg(unix)]
    {
        let mut s = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        s.recv().await;
        Ok(())
    }
    #[cfg(not(unix))]
    std::future::pending().await
}

/// A random admin token for the demo's own swarm (32 characters of the token alphabet).
fn random_token() -> String {
    use rand::Rng as _;
    const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789";
    let mut rng = rand::rng();
    (0..32).map(|_| ALPHABET[rng.random_range(0..ALPHABET.len())] as char).collect()
}

/// Wait until `GET /healthz` answers 200 (at most 30 s), or the server task ends — then with
/// the server's own error (a refused bind policy, a database that cannot be opened).
async fn wait_healthy(
    client: &reqwest::Client,
    base: &str,
    server: &mut tokio::task::JoinHandle<anyhow::Result<()>>,
) -> anyhow::Result<()> {
    let url = format!("{base}/healthz");
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        if server.is_finished() {
            return Err(match server.await {
                Ok(Err(e)) => e.context("the demo's server stopped before it became healthy"),
                Ok(Ok(())) => anyhow::anyhow!("the demo's server stopped before it became healthy"),
                Err(e) => anyhow::anyhow!("the demo's server task failed: {e}"),
            });
        }
        if let Ok(r) = client.get(&url).send().await
            && r.status().is_success()
        {
            return Ok(());
        }
        if tokio::time::Instant::now() > deadline {
            anyhow::bail!("{url} did not answer 200 within 30 s");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Every 5 s, log the requests that failed since the last time (a demo should show none).
async fn report_errors(shared: Shared) {
    let mut seen = 0u64;
    loop {
        tokio::time::sleep(Duration::from_secs(5)).await;
        let Ok(s) = shared.stats.lock() else { return };
        let total: u64 = s.errors.values().sum();
        if total > seen {
            tracing::warn!(errors = ?s.errors, "some demo requests failed");
            seen = total;
        }
    }
}
