//! Durability: the real binary (`swarmloc serve`) is killed with SIGKILL in the middle of
//! sustained ingestion, restarted on the same database, and every acknowledged report is there
//! (count and content); the UAV's track resumes after the restart. Finally SIGTERM stops it
//! gracefully.

mod server_support;

use std::collections::HashSet;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::Value;
use server_support::*;

fn spawn(db: &std::path::Path, port: u16) -> Child {
    Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["serve", "--bind", &format!("127.0.0.1:{port}"), "--db"])
        .arg(db)
        // Two senders interleave the batches (out of order by up to a batch): the extra hold.
        .args(["--reorder-window-s", "2", "--min-hold-s", "1", "--max-hold-s", "5", "--shards", "2"])
        .env_remove("SWARMLOC_CONFIG")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

async fn wait_healthy(client: &reqwest::Client, base: &str) {
    let url = format!("{base}/healthz");
    wait_for("server up", Duration::from_secs(30), || {
        let (c, u) = (client.clone(), url.clone());
        async move { c.get(&u).send().await.ok().filter(|r| r.status() == 200).map(|_| ()) }
    })
    .await;
}

/// (t bits, uav, node, rssi bits) of a report, for exact comparison.
type Key = (u64, String, String, u64);

fn keys(body: &Value) -> Vec<Key> {
    body["reports"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|r| {
                    let s = |k: &str| r[k].as_str().unwrap().to_owned();
                    (r["t"].as_f64().unwrap().to_bits(), s("uav"), s("node"), r["rssi_dbm"].as_f64().unwrap().to_bits())
                })
                .collect()
        })
        .unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_loses_no_acknowledged_report_and_tracks_resume() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("durable.db");
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let client = reqwest::Client::new();
    let mut child = spawn(&db, port);
    wait_healthy(&client, &base).await;

    let tr = flight(1, 40.0, 5);
    for n in &tr.nodes {
        let body = match n.pos {
            Some([x, y, z]) => serde_json::json!({"x": x, "y": y, "z": z, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
            None => serde_json::json!({"x": null, "y": null, "z": null, "p0_dbm": n.p0_dbm, "gamma": n.gamma}),
        };
        let r = client.put(format!("{base}/api/v1/nodes/{}", n.node)).json(&body).send().await.unwrap();
        assert_eq!(r.status(), 200);
    }
    let all = bodies(&tr, 0.25);
    let acked: Arc<Mutex<Vec<usize>>> = Arc::default();

    // Sustained ingestion: two senders, interleaved over the flight's batches.
    let mut senders = Vec::new();
    for lane in 0..2 {
        let (client, base, all, acked) = (client.clone(), base.clone(), all.clone(), acked.clone());
        senders.push(tokio::spawn(async move {
            for (i, (path, body)) in all.iter().enumerate().filter(|(i, _)| i % 2 == lane) {
                // Paced like a gateway (every 10 ms), so the engine runs while batches arrive.
                tokio::time::sleep(Duration::from_millis(10)).await;
                match client.post(format!("{base}{path}")).json(body).send().await {
                    Ok(r) if r.status() == 200 => acked.lock().unwrap().push(i),
                    Ok(r) => panic!("batch {i}: status {}", r.status()),
                    Err(_) => return, // the server is gone
                }
            }
        }));
    }
    // Kill it hard half-way through.
    let half = all.len() / 2;
    let a2 = acked.clone();
    // ... and a fix stored (fixes reach the database behind ingestion, so the first may lag).
    wait_for("half the batches acknowledged and a fix stored", Duration::from_secs(60), || {
        let n = a2.lock().unwrap().len();
        let db = db.clone();
        async move { (n >= half && db_scalar(&db, "SELECT COUNT(*) FROM fixes").await > 0).then_some(()) }
    })
    .await;
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    for s in senders {
        s.await.unwrap();
    }
    let acked: Vec<usize> = acked.lock().unwrap().clone();
    assert!(acked.len() >= half && acked.len() < all.len(), "killed mid-ingestion: {} of {}", acked.len(), all.len());
    let fixes_before = db_scalar(&db, "SELECT COUNT(*) FROM fixes").await;
    let last_fix_before: f64 = {
        use sqlx::ConnectOptions;
        let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(&db).read_only(true).connect().await.unwrap();
        sqlx::query_scalar::<_, Option<f64>>("SELECT MAX(t) FROM fixes").fetch_one(&mut c).await.unwrap().unwrap_or(0.0)
    };
    assert!(fixes_before > 0, "fixes were being produced before the kill");

    // Restart on the same file.
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let mut child = spawn(&db, port);
    wait_healthy(&client, &base).await;

    // Every acknowledged report is stored, with its exact content.
    let stored: HashSet<Key> = {
        use sqlx::ConnectOptions;
        let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(&db).read_only(true).connect().await.unwrap();
        let rows: Vec<(f64, String, String, f64)> = sqlx::query_as(
            "SELECT r.t, u.name, n.name, r.rssi_dbm FROM rssi r JOIN uavs u ON u.id = r.uav_id JOIN nodes n ON n.id = r.node_id",
        )
        .fetch_all(&mut c)
        .await
        .unwrap();
        rows.into_iter().map(|(t, u, n, r)| (t.to_bits(), u, n, r.to_bits())).collect()
    };
    let acked_keys: Vec<Key> = acked.iter().flat_map(|&i| keys(&all[i].1)).collect();
    assert!(!acked_keys.is_empty());
    let missing = acked_keys.iter().filter(|k| !stored.contains(*k)).count();
    assert_eq!(missing, 0, "acknowledged reports missing after SIGKILL");
    let total = db_scalar(&db, "SELECT COUNT(*) FROM rssi").await as usize;
    let in_flight: usize = (0..all.len()).filter(|i| !acked.contains(i)).map(|i| keys(&all[i].1).len()).sum();
    assert!(total >= acked_keys.len() && total <= acked_keys.len() + in_flight, "{total} rows");
    eprintln!("acknowledged {} reports in {} batches before SIGKILL; {total} stored", acked_keys.len(), acked.len());

    // Send the rest of the flight; the track continues past the kill.
    for (path, body) in all.iter().enumerate().filter(|(i, _)| !acked.contains(i)).map(|(_, pb)| pb) {
        let r = client.post(format!("{base}{path}")).json(body).send().await.unwrap();
        assert_eq!(r.status(), 200);
    }
    let uav = tr.uavs[0].clone();
    let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::MIN, f64::max);
    let (c2, b2) = (client.clone(), base.clone());
    let track: Vec<Value> = wait_for("fixes after the restart", Duration::from_secs(60), || {
        let (c, b, u) = (c2.clone(), b2.clone(), uav.clone());
        async move {
            let v: Value = c
                .get(format!("{b}/api/v1/uavs/{u}/track?from={last_fix_before}"))
                .send()
                .await
                .ok()?
                .json()
                .await
                .ok()?;
            let a = v.as_array()?.clone();
            a.last().is_some_and(|f| f["t"].as_f64().unwrap() >= t_end - 1.5).then_some(a)
        }
    })
    .await;
    // Resumed, not reset: the fixes after the restart are dense (10 Hz) from the kill onward.
    assert!(track.len() as f64 >= 0.8 * 10.0 * (t_end - 1.5 - last_fix_before), "{} fixes", track.len());

    // SIGTERM: a graceful stop, exit status 0.
    let st = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(st.success());
    let code = tokio::task::spawn_blocking(move || child.wait().unwrap()).await.unwrap();
    assert!(code.success(), "graceful exit: {code:?}");
}
