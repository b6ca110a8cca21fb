//! `swarmloc demo` as a user runs it (the real binary on a free port): it prints the URL, UAVs
//! get fixes that move within seconds, the page is served, and Ctrl-C (SIGINT) stops it cleanly.
//! And `swarmloc load` against the real server: live fixes are matched to the reports that
//! produced them, so the report-to-fix latency is measured.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::Parser;
use swarmloc::cli::load::{self, LoadArgs, sim};
use swarmloc::server::{self, ServerConfig};

/// Poll `f` every 100 ms until it gives `Some`, at most `secs` seconds.
async fn wait_for<T, F: std::future::Future<Output = Option<T>>>(secs: u64, what: &str, mut f: impl FnMut() -> F) -> T {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f().await {
            return v;
        }
        assert!(Instant::now() < end, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn positions(client: &reqwest::Client, base: &str) -> Option<Vec<(String, f64, f64, f64)>> {
    let v: serde_json::Value = client.get(format!("{base}api/v1/uavs")).send().await.ok()?.json().await.ok()?;
    let list = v.as_array()?;
    let out: Vec<_> = list
        .iter()
        .filter_map(|f| Some((f["uav"].as_str()?.to_string(), f["t"].as_f64()?, f["x"].as_f64()?, f["y"].as_f64()?)))
        .collect();
    (out.len() == 3).then_some(out)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_serves_a_moving_swarm_and_stops_on_ctrl_c() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("demo.sqlite");
    let mut child = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["demo", "--bind", "127.0.0.1:0", "--uavs", "3", "--db"])
        .arg(&db)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let url = tokio::task::spawn_blocking(move || {
        BufReader::new(stdout).lines().map_while(Result::ok).find_map(|l| l.strip_prefix("open ").map(str::to_string))
    })
    .await
    .unwrap()
    .expect("the demo prints `open URL`");
    assert!(url.starts_with("http://127.0.0.1:") && url.ends_with('/'), "{url}");

    let client = reqwest::Client::new();
    let page = client.get(&url).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(page.text().await.unwrap().contains("id=\"map\""));

    let first = wait_for(30, "fixes of all 3 UAVs", || positions(&client, &url)).await;
    let moved = wait_for(30, "the UAVs to move", || {
        let (client, url, first) = (&client, &url, &first);
        async move {
            let now = positions(client, url).await?;
            let moved = now
                .iter()
                .filter(|a| first.iter().any(|b| a.0 == b.0 && a.1 > b.1 + 1.0 && (a.2 - b.2).hypot(a.3 - b.3) > 0.1));
            (moved.count() == 3).then_some(now)
        }
    })
    .await;
    assert_eq!(moved.len(), 3);
    let nodes: serde_json::Value = client.get(format!("{url}api/v1/nodes")).send().await.unwrap().json().await.unwrap();
    let nodes = nodes.as_array().unwrap();
    assert_eq!(nodes.len(), 6);
    assert!(nodes.iter().any(|n| n["moving"] == true), "one node moves: {nodes:?}");

    let status = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let exit = tokio::task::spawn_blocking(move || child.wait()).await.unwrap().unwrap();
    assert!(exit.success(), "the demo exits 0 on Ctrl-C: {exit:?}");
    assert!(db.exists(), "--db keeps the database");
}

/// The demo passes its server's own error up (here the bind policy), and with --tokens-file the
/// server requires a token while the demo's swarm still gets its fixes in.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_says_why_its_server_failed_and_runs_with_tokens() {
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc")).args(["demo", "--bind", "0.0.0.0:0"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("refusing to listen on 0.0.0.0") && err.contains("--insecure"), "{err}");

    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, "read:demo-read-token-0123456789\n").unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(&tokens, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    let mut child = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["demo", "--bind", "127.0.0.1:0", "--uavs", "3", "--tokens-file"])
        .arg(&tokens)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let line = tokio::task::spawn_blocking(move || {
        BufReader::new(stdout).lines().map_while(Result::ok).find_map(|l| l.strip_prefix("open ").map(str::to_string))
    })
    .await
    .unwrap()
    .expect("the demo prints `open URL`");
    let url = line.split('?').next().unwrap().to_string();
    assert!(line.contains("?token=READ_TOKEN"), "{line}");
    let client = reqwest::Client::new();
    let refused = client.get(format!("{url}api/v1/uavs")).send().await.unwrap();
    assert_eq!(refused.status(), 401, "tokens are required");
    let read = |client: reqwest::Client, url: String| async move {
        let r = client.get(format!("{url}api/v1/uavs")).bearer_auth("demo-read-token-0123456789").send().await.ok()?;
        let v: serde_json::Value = r.json().await.ok()?;
        (v.as_array()?.len() == 3).then_some(v)
    };
    wait_for(30, "fixes of all 3 UAVs with a read token", || read(client.clone(), url.clone())).await;
    Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    let exit = tokio::task::spawn_blocking(move || child.wait()).await.unwrap().unwrap();
    assert!(exit.success(), "{exit:?}");
}

#[derive(Parser)]
struct Wrap {
    #[command(flatten)]
    args: LoadArgs,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_measures_report_to_fix_latency_on_the_real_server() {
    let dir = tempfile::tempdir().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let config = ServerConfig { bind: addr, db: dir.path().join("s.db").into(), ..ServerConfig::default() };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(server::run(config, listener, async move {
        let _ = stopped.await;
    }));
    let base = format!("http://{addr}");
    let client = reqwest::Client::new();
    wait_for(30, "/healthz", || {
        let (client, base) = (&client, &base);
        async move { client.get(format!("{base}/healthz")).send().await.ok()?.status().is_success().then_some(()) }
    })
    .await;

    let argv = ["load", "--uavs", "3", "--nodes", "5", "--rate", "10", "--duration", "4", "--transport", "ws"];
    let a = Wrap::parse_from(argv).args;
    let spec = sim::SwarmSpec { uavs: 3, nodes: 5, rate_hz: 10.0, duration_s: 10.0, seed: 5 };
    let r = load::measure(&base, sim::simulated_trace(&spec).unwrap(), &a, None).await.unwrap();
    assert!(r.errors.is_empty(), "{:?}", r.errors);
    assert_eq!(r.reports_accepted, r.reports_sent);
    assert!(r.fixes_received > 10, "live fixes arrive: {}", r.fixes_received);
    let fix = r.report_to_fix.expect("fixes are matched to reports");
    assert!(fix.count > 10 && fix.p50_ms > 0.0 && fix.p50_ms <= fix.max_ms);
    let m = r.memory.expect("the server exposes process_resident_memory_bytes");
    assert!(m.rss_bytes > 1 << 20 && m.source == "metrics", "{m:?}");

    let _ = stop.send(());
    server.await.unwrap().unwrap();
}
