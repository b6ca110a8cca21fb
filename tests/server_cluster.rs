//! Cluster mode against real servers: NATS JetStream (`nats-server`, one or a cluster of three)
//! and PostgreSQL, both started here in temporary folders on ephemeral ports, and swarmloc
//! instances as real processes (`serve --nats … --role frontend|worker`), so that one can be
//! SIGKILLed mid-flight. Each test posts a simulated flight through two front ends and checks,
//! from the database, that every acknowledged report is stored exactly once and that fixes come.
//!
//! Without `nats-server` or PostgreSQL the tests say they are skipped (`.ci/run` installs both and
//! sets SWARMLOC_REQUIRE_NATS / SWARMLOC_REQUIRE_POSTGRES, which turns a skip into a failure).

mod server_support;

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::{Value, json};
use server_support::nats::Nats;
use server_support::postgres::{Postgres, pg_scalar};
use server_support::{bodies, flight, free_port, wait_for};

const PARTITIONS: &str = "4";
/// One cluster at a time: each is a PostgreSQL, up to three NATS servers and four swarmloc
/// processes, which a two-core machine runs one set of at a time.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
const LEASE_S: &str = "2";

/// One swarmloc process of the cluster.
struct Instance {
    name: String,
    port: u16,
    child: Option<Child>,
}

impl Instance {
    fn spawn(name: &str, role: &str, db: &str, nats: &str, replicas: usize) -> Self {
        let port = free_port();
        let child = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
            .args(["serve", "--bind", &format!("127.0.0.1:{port}"), "--db", db, "--nats", nats, "--role", role])
            .args(["--nats-partitions", PARTITIONS, "--nats-lease-s", LEASE_S, "--nats-instance", name])
            .args(["--nats-replicas", &replicas.to_string()])
            // As `server_support::test_config`: flights are posted faster than flown.
            .args(["--min-hold-s", "1", "--max-hold-s", "5", "--rate-limit-per-s", "inf"])
            .env_remove("SWARMLOC_CONFIG")
            .env("RUST_LOG", std::env::var("SWARMLOC_TEST_LOG").unwrap_or_else(|_| "warn".into()))
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        Instance { name: name.into(), port, child: Some(child) }
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    /// SIGTERM, and wait until the process has stopped (a graceful stop: a worker flushes its
    /// partitions' engines and stores their last fixes).
    fn terminate(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill").args(["-TERM", &c.id().to_string()]).status();
            let status = c.wait().unwrap();
            assert!(status.success(), "{} stopped with {status}", self.name);
        }
    }

    fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    async fn wait_healthy(&self, client: &reqwest::Client) {
        let url = self.url("/healthz");
        wait_for(&format!("{} healthy", self.name), Duration::from_secs(60), || {
            let (c, url) = (client.clone(), url.clone());
            async move { c.get(&url).send().await.ok().filter(|r| r.status() == 200).map(|_| ()) }
        })
        .await;
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        self.kill();
    }
}

struct Cluster {
    pg: Postgres,
    db: String,
    nats: Nats,
    front: Vec<Instance>,
    workers: Vec<Instance>,
    client: reqwest::Client,
}

impl Cluster {
    /// PostgreSQL, `nats_servers` NATS servers, two front ends and two workers; `None` (skipped)
    /// without the servers' binaries.
    async fn start(test: &str, nats_servers: usize) -> Option<Self> {
        let pg = Postgres::start(test)?;
        let nats = Nats::start(test, nats_servers)?;
        let db = pg.create_db("cluster").await;
        let urls = nats.urls();
        let replicas = nats_servers.min(3);
        let client = reqwest::Client::builder().timeout(Duration::from_secs(10)).build().unwrap();
        // The first instance creates the streams; the others find them.
        let first = Instance::spawn("fe1", "frontend", &db, &urls, replicas);
        first.wait_healthy(&client).await;
        let front = vec![first, Instance::spawn("fe2", "frontend", &db, &urls, replicas)];
        let workers = vec![
            Instance::spawn("w1", "worker", &db, &urls, replicas),
            Instance::spawn("w2", "worker", &db, &urls, replicas),
        ];
        for i in front.iter().chain(&workers) {
            i.wait_healthy(&client).await;
        }
        Some(Cluster { pg, db, nats, front, workers, client })
    }

    async fn scalar(&self, sql: &str) -> i64 {
        pg_scalar(&self.db, sql).await
    }

    /// Declare the nodes of `tr` through the first front end, and wait until the second knows them.
    async fn declare_nodes(&self, tr: &swarmloc::trace::Trace) {
        for n in &tr.nodes {
            let body = match n.pos {
                Some([x, y, z]) => json!({"x": x, "y": y, "z": z, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
                None => json!({"x": null, "y": null, "z": null, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
            };
            let r = self
                .client
                .put(self.front[0].url(&format!("/api/v1/nodes/{}", n.node)))
                .json(&body)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
        }
        let url = self.front[1].url("/api/v1/nodes");
        let want = tr.nodes.len();
        wait_for("the second front end knows every node", Duration::from_secs(10), || {
            let (c, url) = (self.client.clone(), url.clone());
            async move {
                let v: Value = c.get(&url).send().await.ok()?.json().await.ok()?;
                (v.as_array().map_or(0, Vec::len) == want).then_some(())
            }
        })
        .await;
    }
}

/// A client of `/api/v1/live`: counts the fixes it receives per UAV and the newest fix time.
#[derive(Default)]
struct LiveCount {
    fixes: AtomicU64,
    uavs: std::sync::Mutex<std::collections::BTreeMap<String, f64>>,
    /// (arrival, UAV, fix time) of every fix.
    arrivals: std::sync::Mutex<Vec<(Instant, String, f64)>>,
}

fn follow_live(port: u16) -> Arc<LiveCount> {
    let count = Arc::new(LiveCount::default());
    let c = count.clone();
    tokio::spawn(async move {
        let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{port}/api/v1/live")).await.unwrap();
        while let Some(Ok(m)) = ws.next().await {
            let Ok(text) = m.into_text() else { continue };
            let Ok(v) = serde_json::from_str::<Value>(&text) else { continue };
            if v["type"] == "fix" {
                c.fixes.fetch_add(1, Ordering::Relaxed);
                let (uav, t) = (v["uav"].as_str().unwrap_or_default().to_owned(), v["t"].as_f64().unwrap_or(0.0));
                c.arrivals.lock().unwrap().push((Instant::now(), uav.clone(), t));
                let mut m = c.uavs.lock().unwrap();
                let e = m.entry(uav).or_insert(t);
                *e = e.max(t);
            }
        }
    });
    count
}

async fn metric(client: &reqwest::Client, i: &Instance, name: &str) -> f64 {
    let text = client.get(i.url("/metrics")).send().await.unwrap().text().await.unwrap();
    text.lines().find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok()).unwrap_or(f64::NAN)
}

fn reports_in(body: &Value) -> u64 {
    body["reports"].as_array().map_or(0, |a| a.len() as u64)
}

/// The rows a flight's bodies write besides reports: IMU samples and node positions.
fn side_rows(bodies: &[(String, Value)]) -> (u64, u64) {
    let n = |k: &str| bodies.iter().map(|(_, b)| b[k].as_array().map_or(0, |a| a.len() as u64)).sum();
    (n("imu"), n("positions"))
}

/// Post `body` under `id` to the front ends, starting with `first`, until one acknowledges it
/// (a front end that is down, or answers 503, is retried with the same batch id).
async fn post_until_acked(c: &Cluster, alive: &[usize], first: usize, path: &str, id: &str, body: &Value) -> Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut k = first;
    let mut last;
    loop {
        let fe = &c.front[alive[k % alive.len()]];
        match c.client.post(fe.url(path)).header("Idempotency-Key", id).json(body).send().await {
            Ok(r) if r.status() == 200 => return r.json().await.unwrap(),
            Ok(r) => {
                let (s, t) = (r.status(), r.text().await.unwrap_or_default());
                assert!(s == 503 || s == 408, "batch {id} to {}: {s} {t}", fe.name);
                last = format!("{s} {t}");
            }
            Err(e) => last = e.to_string(),
        }
        assert!(Instant::now() < deadline, "batch {id} not acknowledged within 60 s; last answer: {last}");
        k += 1;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Every report stored once: as many rows as reports acknowledged, and no two alike; the IMU
/// samples and node positions of `bodies` once each.
async fn assert_stored_once(c: &Cluster, acked: u64, bodies: &[(String, Value)]) {
    wait_for("every acknowledged report stored", Duration::from_secs(120), || async {
        (c.scalar("SELECT COUNT(*) FROM rssi").await as u64 >= acked).then_some(())
    })
    .await;
    // A little longer: nothing more may come (a redelivery stored twice would show here).
    tokio::time::sleep(Duration::from_secs(2 * LEASE_S.parse::<u64>().unwrap())).await;
    let rows = c.scalar("SELECT COUNT(*) FROM rssi").await as u64;
    let distinct = c.scalar("SELECT COUNT(*) FROM (SELECT DISTINCT uav_id, node_id, t FROM rssi) d").await as u64;
    assert_eq!(rows, acked, "every acknowledged report stored, once");
    assert_eq!(distinct, rows, "no report stored twice");
    let (imu, positions) = side_rows(bodies);
    assert_eq!(c.scalar("SELECT COUNT(*) FROM imu").await as u64, imu, "every IMU sample stored once");
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM node_positions").await as u64,
        positions,
        "every node position stored once"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_front_ends_two_workers_every_report_once_and_fixes_on_both_live_endpoints() {
    let _one = ONE_AT_A_TIME.lock().await;
    let Some(c) = Cluster::start("two_front_ends_two_workers", 1).await else { return };
    let tr = flight(6, 30.0, 11);
    c.declare_nodes(&tr).await;
    let live = [follow_live(c.front[0].port), follow_live(c.front[1].port)];
    let mut acked = 0;
    let mut last_reports = None;
    let all = bodies(&tr, 0.5);
    for (i, (path, body)) in all.clone().into_iter().enumerate() {
        let a = post_until_acked(&c, &[0, 1], i, &path, &format!("b{i}"), &body).await;
        assert!(a["accepted"].as_u64().is_some(), "{a}");
        acked += reports_in(&body);
        if path == "/api/v1/reports" {
            last_reports = Some((i, path, body));
        }
    }
    // A retry of an acknowledged batch through the other front end: the first answer, not stored again.
    let (i, path, body) = last_reports.unwrap();
    let other = &c.front[(i + 1) % 2];
    let r =
        c.client.post(other.url(&path)).header("Idempotency-Key", format!("b{i}")).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await.unwrap()["accepted"].as_u64(), Some(reports_in(&body)));
    assert_stored_once(&c, acked, &all).await;

    // Both workers took partitions; every UAV has stored fixes, and both front ends stream them.
    let uavs = tr.uavs.len();
    wait_for("fixes of every UAV stored", Duration::from_secs(30), || async {
        (c.scalar("SELECT COUNT(DISTINCT uav_id) FROM fixes").await as usize == uavs).then_some(())
    })
    .await;
    for (i, l) in live.iter().enumerate() {
        wait_for(&format!("front end {i} streams every UAV's fixes"), Duration::from_secs(30), || async {
            (l.uavs.lock().unwrap().len() == uavs).then_some(())
        })
        .await;
    }
    // The partitions are spread: each worker owns two of the four.
    for w in &c.workers {
        let m = metric(&c.client, w, "swarmloc_cluster_partitions_owned").await;
        assert_eq!(m, 2.0, "{} owns two partitions", w.name);
    }
    let stored = c.scalar("SELECT COUNT(*) FROM fixes").await;
    let (imu, positions) = side_rows(&all);
    assert!(imu > 0 && positions > 0, "the flight has IMU samples and a moving node");
    eprintln!(
        "cluster: {acked} reports, {imu} IMU samples, {positions} node positions stored once, {stored} fixes, live fixes seen {} / {}",
        live[0].fixes.load(Ordering::Relaxed),
        live[1].fixes.load(Ordering::Relaxed)
    );
    // The workers' own answer: they serve health and metrics only.
    let r = c.client.get(c.workers[0].url("/api/v1/uavs")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert!(r.text().await.unwrap().contains("cluster worker"));
}

/// SIGKILL of one worker, then one front end, then one of three NATS servers, while a flight is
/// posted at its own pace through the front ends that are up: every acknowledged report is
/// stored exactly once, and every UAV's fixes resume after the worker's death.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_of_a_worker_a_front_end_and_a_nats_server_loses_no_acknowledged_report() {
    let _one = ONE_AT_A_TIME.lock().await;
    let Some(mut c) = Cluster::start("sigkill_worker_front_end_nats", 3).await else { return };
    let tr = flight(6, 36.0, 12);
    c.declare_nodes(&tr).await;
    let live = follow_live(c.front[1].port);
    let all = bodies(&tr, 0.5);
    let slices = all.len();
    let mut alive = vec![0, 1];
    let mut acked = 0;
    let mut killed_worker_at: Option<(Instant, f64)> = None;
    let t_of = |b: &Value| -> f64 {
        ["reports", "imu", "positions"]
            .iter()
            .filter_map(|k| b[k].as_array())
            .flatten()
            .filter_map(|v| v["t"].as_f64())
            .fold(f64::MIN, f64::max)
    };
    for (i, (path, body)) in all.iter().enumerate() {
        if i == slices / 4 {
            c.workers[0].kill();
            killed_worker_at = Some((Instant::now(), t_of(body)));
            eprintln!("SIGKILL worker w1 at batch {i}");
        }
        if i == slices / 2 {
            c.front[0].kill();
            alive = vec![1];
            eprintln!("SIGKILL front end fe1 at batch {i}");
        }
        if i == 3 * slices / 4 {
            c.nats.kill(2);
            eprintln!("SIGKILL nats-server n2 at batch {i}");
        }
        post_until_acked(&c, &alive, i, path, &format!("k{i}"), body).await;
        acked += reports_in(body);
        // About real time: the flight's 0.5 s slices at one per 0.15 s.
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_stored_once(&c, acked, &all).await;

    // After w1's death, w2 owns every partition: every UAV gets fixes of data after it.
    let (killed, t_kill) = killed_worker_at.unwrap();
    let uavs = tr.uavs.len();
    wait_for("every UAV's fixes resume after the worker's death", Duration::from_secs(60), || async {
        let m = live.uavs.lock().unwrap();
        (m.len() == uavs && m.values().all(|&t| t > t_kill)).then_some(())
    })
    .await;
    // The takeover: the latest, over the UAVs, first arrival of a fix of data after the kill.
    let arrivals = live.arrivals.lock().unwrap();
    let takeover = tr
        .uavs
        .iter()
        .map(|u| {
            let first = arrivals.iter().find(|(_, v, t)| v == u && *t > t_kill).expect("a fix after the kill");
            first.0.duration_since(killed)
        })
        .max()
        .unwrap();
    eprintln!("fixes of every UAV of data after the SIGKILL of a worker within {:.1} s of it", takeover.as_secs_f64());
}

/// PostgreSQL stopped for 3 s during ingestion: the front ends keep acknowledging (JetStream
/// holds the batches), the workers' commits fail and their partitions start again from stored
/// data once it is back, and every acknowledged report is stored once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_restart_loses_nothing_acknowledged_through_the_stream() {
    let _one = ONE_AT_A_TIME.lock().await;
    let Some(c) = Cluster::start("postgres_restart_cluster", 1).await else { return };
    let tr = flight(4, 20.0, 13);
    c.declare_nodes(&tr).await;
    let all = bodies(&tr, 0.5);
    let mut acked = 0;
    for (i, (path, body)) in all.iter().enumerate() {
        if i == all.len() / 3 {
            c.pg.stop("fast");
            eprintln!("PostgreSQL stopped at batch {i}");
        }
        if i == all.len() / 3 + 10 {
            c.pg.start_again();
            eprintln!("PostgreSQL started again at batch {i}");
        }
        post_until_acked(&c, &[0, 1], i, path, &format!("p{i}"), body).await;
        acked += reports_in(body);
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    assert_stored_once(&c, acked, &all).await;
}

/// `export` from the cluster's PostgreSQL, replayed as `evaluate` replays it, gives the fixes the
/// workers stored live — as it does from a single server (`server_export.rs`): each partition's
/// engine sees its UAVs' inputs in the same order as the replay.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_from_the_cluster_replays_to_the_live_fixes() {
    use swarmloc::cli::export::{ExportArgs, load};
    let _one = ONE_AT_A_TIME.lock().await;
    let Some(mut c) = Cluster::start("export_from_the_cluster", 1).await else { return };
    let tr = flight(3, 30.0, 21);
    c.declare_nodes(&tr).await;
    let all = bodies(&tr, 0.5);
    let mut acked = 0;
    for (i, (path, body)) in all.iter().enumerate() {
        post_until_acked(&c, &[0, 1], i, path, &format!("e{i}"), body).await;
        acked += reports_in(body);
    }
    assert_stored_once(&c, acked, &all).await;
    for w in &mut c.workers {
        w.terminate();
    }

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exported");
    let args = ExportArgs {
        db: swarmloc::storage::DbLocation::Postgres(c.db.clone()),
        out_dir: out.clone(),
        from: None,
        to: None,
    };
    let exported = load(&args).await.unwrap();
    swarmloc::trace::write(&out, &exported).unwrap();
    let back = swarmloc::trace::load(&out).unwrap();
    assert_eq!(back.rssi.len(), tr.rssi.len());
    assert_eq!(back.node_track.len(), tr.node_track.len());
    let replayed = server_support::replayed_fixes(&back, swarmloc::engine::schedule::FixTimes::Grid);
    let live = server_support::stored_fixes(&args.db).await;
    assert!(live.len() > 3 * 20 * 10, "live fixes stored: {}", live.len());
    assert_eq!(live.len(), replayed.len(), "same number of fixes live and in the replay");
    for (l, r) in live.iter().zip(&replayed) {
        assert_eq!((&l.0, l.1), (&r.0, r.1), "same fix times");
        assert_eq!([l.2, l.3, l.4], r.2, "same position at {} for {}", l.1, l.0);
    }
}
