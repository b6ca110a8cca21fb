//! Shared helpers of the `server_*` integration tests: a real server on `127.0.0.1:0` with a
//! temporary database, stopped through its shutdown future; a simulated flight rebased to now;
//! polling with a timeout instead of sleeps.
#![allow(dead_code)]

pub mod nats;
pub mod postgres;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use swarmloc::engine::schedule::ScheduleConfig;
use swarmloc::server::{ServerConfig, run};
use swarmloc::trace::Trace;
use swarmloc::trace::simulate::{SimConfig, simulate};
use tokio::sync::oneshot;

pub struct TestServer {
    pub addr: SocketAddr,
    pub base: String,
    pub db: PathBuf,
    /// The PostgreSQL database's URL when the server runs on one ([`TestServer::start_on`]).
    pub pg: Option<String>,
    pub dir: tempfile::TempDir,
    pub client: reqwest::Client,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

/// Say that `test` is skipped because `missing` (with what to do about it) — or, when the
/// environment variable `require` is set (as `.ci/run` sets it), fail instead.
pub fn skip(test: &str, require: &str, missing: &str) {
    assert!(std::env::var_os(require).is_none(), "{require} is set but {test} cannot run: {missing}");
    eprintln!("SKIPPED {test}: {missing}");
}

/// A port that was free a moment ago (for servers the tests start themselves).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

/// The tests post recorded flights many times faster than they were flown, one request after
/// another: a slow commit then stalls every source of the flight at once for many seconds of its
/// data. So a source holds the others for at least 1 s of wall clock here (0.1 s by default),
/// which no healthy deployment's commit takes, and no report is late.
pub fn test_config(db: PathBuf) -> ServerConfig {
    let schedule = ScheduleConfig { min_hold_s: 1.0, max_hold_s: 5.0, ..ScheduleConfig::default() };
    ServerConfig { db: db.into(), shards: 2, schedule, ..ServerConfig::default() }
}

impl TestServer {
    /// Start a server on a fresh temporary database, with `tweak` applied to the configuration.
    pub async fn start(tweak: impl FnOnce(&mut ServerConfig)) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("test.db");
        Self::start_in(dir, db, tweak).await
    }

    /// Start a server on `db`: a fresh temporary SQLite file (`None`) or the PostgreSQL database
    /// of this URL.
    pub async fn start_on(db: Option<&str>, tweak: impl FnOnce(&mut ServerConfig)) -> Self {
        match db {
            None => Self::start(tweak).await,
            Some(url) => {
                let dir = tempfile::tempdir().unwrap();
                let path = dir.path().join("unused.db");
                let url = url.to_owned();
                let u = url.clone();
                let mut s = Self::start_in(dir, path, move |c| {
                    c.db = swarmloc::storage::DbLocation::Postgres(u);
                    tweak(c);
                })
                .await;
                s.pg = Some(url);
                s
            }
        }
    }

    pub async fn start_in(dir: tempfile::TempDir, db: PathBuf, tweak: impl FnOnce(&mut ServerConfig)) -> Self {
        let s = Self::spawn_in(dir, db, tweak).await;
        s.wait_healthy().await;
        s
    }

    /// [`TestServer::start_in`] without waiting for `/healthz` to answer 200.
    pub async fn spawn_in(dir: tempfile::TempDir, db: PathBuf, tweak: impl FnOnce(&mut ServerConfig)) -> Self {
        let mut config = test_config(db.clone());
        tweak(&mut config);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(run(config, listener, async move {
            let _ = rx.await;
        }));
        TestServer {
            addr,
            base: format!("http://{addr}"),
            db,
            pg: None,
            dir,
            client: reqwest::Client::new(),
            stop: Some(tx),
            task: Some(task),
        }
    }

    /// Wait until `/healthz` answers 200 (20 s at most).
    pub async fn wait_healthy(&self) {
        let c = self.client.clone();
        let url = self.url("/healthz");
        wait_for("server health", Duration::from_secs(20), || {
            let c = c.clone();
            let url = url.clone();
            async move { c.get(&url).send().await.ok().filter(|r| r.status() == 200).map(|_| ()) }
        })
        .await;
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{}", self.addr, path)
    }

    /// Graceful stop; returns the temp dir (keeping the database) for a restart.
    pub async fn stop(mut self) -> tempfile::TempDir {
        self.stop.take().unwrap().send(()).unwrap();
        let r = tokio::time::timeout(Duration::from_secs(30), self.task.take().unwrap()).await;
        r.expect("server stops within 30 s").unwrap().unwrap();
        let dir = tempfile::tempdir().unwrap();
        std::mem::replace(&mut self.dir, dir)
    }

    pub async fn post(&self, path: &str, body: &Value) -> (u16, Value) {
        let r = self.client.post(self.url(path)).json(body).send().await.unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }

    pub async fn post_raw(&self, path: &str, body: impl Into<reqwest::Body>) -> (u16, Value) {
        let r = self
            .client
            .post(self.url(path))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }

    pub async fn put_node(&self, node: &str, body: &Value) -> (u16, Value) {
        let r = self.client.put(self.url(&format!("/api/v1/nodes/{node}"))).json(body).send().await.unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    pub async fn get(&self, path: &str) -> Value {
        let r = self.client.get(self.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "GET {path}");
        r.json().await.unwrap()
    }

    /// A scalar query on the server's database (read-only connection).
    pub async fn db_scalar(&self, sql: &str) -> i64 {
        match &self.pg {
            Some(url) => postgres::pg_scalar(url, sql).await,
            None => db_scalar(&self.db, sql).await,
        }
    }

    /// The value of one sample of `/metrics` (`name` with its labels as printed), 0 when absent.
    pub async fn metric(&self, sample: &str) -> f64 {
        let text = self.client.get(self.url("/metrics")).send().await.unwrap().text().await.unwrap();
        text.lines()
            .filter_map(|l| l.strip_prefix(sample))
            .filter_map(|rest| rest.strip_prefix(' '))
            .find_map(|v| v.trim().parse().ok())
            .unwrap_or(0.0)
    }

    /// Wait until every fix emitted so far is in the database. Fixes reach SQLite through the
    /// writer's queue behind ingestion, so a fix seen live (or counted) may not be stored yet;
    /// after this, every fix emitted before the call is (the count is read first, and the
    /// writer stores fixes in the order they were emitted).
    pub async fn wait_fixes_stored(&self) {
        let emitted = self.metric("swarmloc_fixes_emitted_total").await;
        wait_for("the fixes emitted so far stored", Duration::from_secs(30), || async {
            (self.db_scalar("SELECT COUNT(*) FROM fixes").await as f64 >= emitted).then_some(())
        })
        .await;
    }
}

pub async fn db_scalar(db: &std::path::Path, sql: &str) -> i64 {
    use sqlx::ConnectOptions;
    let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(db).read_only(true).connect().await.unwrap();
    sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(sql.to_owned())).fetch_one(&mut c).await.unwrap()
}

/// Poll `f` until it gives `Some`, at most `timeout`; panics naming `what` otherwise.
pub async fn wait_for<T, F, Fut>(what: &str, timeout: Duration, mut f: F) -> T
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Option<T>>,
{
    let start = Instant::now();
    loop {
        if let Some(v) = f().await {
            return v;
        }
        assert!(start.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A simulated flight (`SimConfig::default()` shortened), every time shifted so that it ends
/// one second before now.
pub fn flight(uavs: usize, duration_s: f64, seed: u64) -> Trace {
    let cfg = SimConfig { uavs, duration_s, seed, ..SimConfig::default() };
    let mut tr = simulate(&cfg).unwrap();
    let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::MIN, f64::max);
    let off = now() - 1.0 - t_end;
    for r in &mut tr.rssi {
        r.t += off;
    }
    for r in &mut tr.imu {
        r.t += off;
    }
    for r in tr.node_track.iter_mut().chain(tr.truth.iter_mut()) {
        r.t += off;
    }
    tr
}

/// Declare every node of `tr` (moving nodes with x, y, z null).
pub async fn declare_nodes(s: &TestServer, tr: &Trace) {
    for n in &tr.nodes {
        let body = match n.pos {
            Some([x, y, z]) => json!({"x": x, "y": y, "z": z, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
            None => json!({"x": null, "y": null, "z": null, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
        };
        let (st, b) = s.put_node(&n.node, &body).await;
        assert_eq!(st, 200, "{b}");
    }
}

/// The JSON ingestion bodies of `tr` in time slices of `slice_s`: per slice, the node positions,
/// the IMU samples and the reports of that slice, as (path, body) pairs in sending order.
pub fn bodies(tr: &Trace, slice_s: f64) -> Vec<(String, Value)> {
    let t0 =
        tr.rssi.iter().map(|r| r.t).fold(f64::MAX, f64::min).min(tr.imu.iter().map(|r| r.t).fold(f64::MAX, f64::min));
    let slice = |t: f64| ((t - t0) / slice_s).floor() as i64;
    let last = tr
        .rssi
        .iter()
        .map(|r| r.t)
        .chain(tr.imu.iter().map(|r| r.t))
        .chain(tr.node_track.iter().map(|r| r.t))
        .map(slice)
        .max()
        .unwrap_or(0);
    let mut out = Vec::new();
    for k in 0..=last {
        let mut by_node: std::collections::BTreeMap<u32, Vec<Value>> = Default::default();
        for p in tr.node_track.iter().filter(|p| slice(p.t) == k || (k == 0 && slice(p.t) < 0)) {
            by_node.entry(p.id).or_default().push(json!({"t": p.t, "x": p.pos[0], "y": p.pos[1], "z": p.pos[2]}));
        }
        for (node, positions) in by_node {
            let name = &tr.nodes[node as usize].node;
            out.push((format!("/api/v1/nodes/{name}/positions"), json!({"positions": positions})));
        }
        let imu: Vec<Value> = tr
            .imu
            .iter()
            .filter(|s| slice(s.t) == k)
            .map(|s| json!({"t": s.t, "uav": tr.uavs[s.uav as usize], "vx": s.vel[0], "vy": s.vel[1], "vz": s.vel[2], "alt": s.alt}))
            .collect();
        if !imu.is_empty() {
            out.push(("/api/v1/imu".into(), json!({"imu": imu})));
        }
        let reports: Vec<Value> = tr
            .rssi
            .iter()
            .filter(|r| slice(r.t) == k)
            .map(|r| json!({"t": r.t, "uav": tr.uavs[r.uav as usize], "node": tr.nodes[r.node as usize].node, "rssi_dbm": r.rssi_dbm}))
            .collect();
        if !reports.is_empty() {
            out.push(("/api/v1/reports".into(), json!({"reports": reports})));
        }
    }
    out
}

/// The fixes of `trace` replayed as `swarmloc evaluate --methods tight` replays it (default
/// engine, `fix_times`): (UAV, t, position), by UAV then time.
pub fn replayed_fixes(trace: &Trace, fix_times: swarmloc::engine::schedule::FixTimes) -> Vec<(String, f64, [f64; 3])> {
    use swarmloc::eval::{Recorder, input_stream, replay};
    let stream = input_stream(trace, 0.0).unwrap();
    let mut rec = Recorder::default();
    let schedule = ScheduleConfig { fix_times, ..ScheduleConfig::default() };
    replay(trace, &stream, &swarmloc::engine::EngineConfig::default(), &schedule, &mut rec, &|_| {}).unwrap();
    let mut out: Vec<(String, f64, [f64; 3])> = rec
        .fixes
        .iter()
        .filter_map(|(t, u, r)| {
            r.as_ref().ok().map(|f| (trace.uavs[*u as usize].clone(), *t, [f.pos.x, f.pos.y, f.pos.z]))
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    out
}

/// The fixes stored in `db` (UAV, t, x, y, z), by UAV then time.
pub async fn stored_fixes(db: &swarmloc::storage::DbLocation) -> Vec<(String, f64, f64, f64, f64)> {
    use sqlx::ConnectOptions;
    const LIVE: &str =
        "SELECT u.name, f.t, f.x, f.y, f.z FROM fixes f JOIN uavs u ON u.id = f.uav_id ORDER BY u.name, f.t";
    match db {
        swarmloc::storage::DbLocation::Sqlite(path) => {
            let mut c =
                sqlx::sqlite::SqliteConnectOptions::new().filename(path).read_only(true).connect().await.unwrap();
            sqlx::query_as(LIVE).fetch_all(&mut c).await.unwrap()
        }
        swarmloc::storage::DbLocation::Postgres(url) => {
            let mut c = url.parse::<sqlx::postgres::PgConnectOptions>().unwrap().connect().await.unwrap();
            sqlx::query_as(LIVE).fetch_all(&mut c).await.unwrap()
        }
    }
}
