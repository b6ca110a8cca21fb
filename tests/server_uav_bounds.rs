//! Bounded per-UAV state (issue 9 item 11): a cap on live UAVs refuses the UAV one too many with
//! 429 and the reason (REST and WebSocket), and an idle UAV's filter is evicted, counted, and
//! started afresh when the UAV returns — which then gets fixes again.

mod server_support;

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use tokio_tungstenite::tungstenite::Message;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_uav_one_too_many_is_refused_with_the_reason() {
    let s = TestServer::start(|c| {
        c.max_uavs = 5;
        c.uav_idle_s = 600.0;
    })
    .await;
    let (st, b) = s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 0})).await;
    assert_eq!(st, 200, "{b}");
    let t = now() - 1.0;
    let report = |uav: &str, k: usize| json!({"t": t + 0.01 * k as f64, "uav": uav, "node": "gs-a", "rssi_dbm": -60});
    // Many distinct UAVs, one batch each: the first five are taken.
    for i in 0..5 {
        let (st, b) = s.post("/api/v1/reports", &json!({"reports": [report(&format!("u{i}"), i)]})).await;
        assert_eq!(st, 200, "u{i}: {b}");
    }
    // The sixth is refused whole, naming the item, with Retry-After; a known UAV in the same
    // batch does not make it pass.
    let body = json!({"reports": [report("u0", 10), report("u5", 11)]});
    let r = s.client.post(s.url("/api/v1/reports")).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 429);
    let retry: u64 = r.headers()["retry-after"].to_str().unwrap().parse().unwrap();
    assert!((1..=600).contains(&retry), "Retry-After {retry}");
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["details"][0]["index"], 1, "{b}");
    assert_eq!(b["details"][0]["field"], "uav", "{b}");
    let e = b["error"].as_str().unwrap();
    assert!(e.contains("\"u5\"") && e.contains("--max-uavs") && e.contains("5 UAVs are live"), "{e}");
    // IMU and GPS count too.
    let (st, b) = s.post("/api/v1/imu", &json!({"imu": [{"t": t, "uav": "u6", "vx": 0, "vy": 0, "vz": 0}]})).await;
    assert_eq!(st, 429, "{b}");
    // WebSocket: the error ack carries the status and retry_after_s.
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    ws.send(Message::Text(json!({"seq": 1, "reports": [report("u7", 12)]}).to_string().into())).await.unwrap();
    let Message::Text(a) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
    let a: Value = serde_json::from_str(&a).unwrap();
    assert_eq!(a["error"]["status"], 429, "{a}");
    assert!(a["error"]["retry_after_s"].as_u64().is_some(), "{a}");
    // Known UAVs are still served.
    ws.send(Message::Text(json!({"seq": 2, "reports": [report("u3", 13)]}).to_string().into())).await.unwrap();
    let Message::Text(a) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
    let a: Value = serde_json::from_str(&a).unwrap();
    assert_eq!(a["accepted"], 1, "{a}");
    ws.close(None).await.unwrap();
    // Nothing of a refused batch stored; the refusals counted under their reason.
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 6);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM uavs").await, 5);
    assert!(s.metric("swarmloc_reports_rejected_total{reason=\"too_many_uavs\"}").await >= 3.0);
    s.stop().await;
}

/// The flight's bodies with only the items that `keep(uav index, t)` keeps (`None`: a node
/// position).
fn bodies_where(tr: &swarmloc::trace::Trace, keep: impl Fn(Option<u32>, f64) -> bool) -> Vec<(String, Value)> {
    let mut out = Vec::new();
    for (path, mut body) in bodies(tr, 0.5) {
        let mut empty = false;
        for key in ["reports", "imu", "positions"] {
            if let Some(items) = body.get_mut(key).and_then(Value::as_array_mut) {
                items.retain(|it| {
                    let u = tr.uavs.iter().position(|n| it["uav"] == n.as_str()).map(|u| u as u32);
                    keep(u, it["t"].as_f64().unwrap())
                });
                empty |= items.is_empty();
            }
        }
        if !empty {
            out.push((path, body));
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_uav_is_evicted_and_gets_fixes_again_when_it_returns() {
    let s = TestServer::start(|c| {
        c.resume_s = 1.0;
        c.uav_idle_s = 2.0;
        // Fixes are asked for 1 s past a UAV's last input (60 s by default).
        c.schedule.uav_silence_s = 1.0;
    })
    .await;
    let tr = flight(2, 40.0, 5);
    declare_nodes(&s, &tr).await;
    let t0 = tr.rssi.iter().map(|r| r.t).fold(f64::INFINITY, f64::min);
    let (a, gap, back) = (tr.uavs[0].clone(), t0 + 12.0, t0 + 24.0);
    let post_all = |v: Vec<(String, Value)>| {
        let s = &s;
        async move {
            for (path, body) in v {
                let (st, b) = s.post(&path, &body).await;
                assert_eq!(st, 200, "{path}: {b}");
            }
        }
    };
    // Both UAVs fly until `gap`; then only the other one, for 12 s of data time.
    post_all(bodies_where(&tr, |_, t| t < gap)).await;
    post_all(bodies_where(&tr, |u, t| u != Some(0) && (gap..back).contains(&t))).await;
    wait_for("the idle UAV evicted", Duration::from_secs(30), || async {
        (s.metric("swarmloc_uavs_evicted_total").await >= 1.0).then_some(())
    })
    .await;
    let fixes_of_a_after = |t: f64| {
        let s = &s;
        let sql = format!(
            "SELECT COUNT(*) FROM fixes f JOIN uavs u ON u.id = f.uav_id WHERE u.name = '{}' AND f.t > {t}",
            a.replace('\'', "''")
        );
        async move { s.db_scalar(&sql).await }
    };
    // Every fix the evicting shard published before the eviction is stored after this.
    s.wait_fixes_stored().await;
    assert!(fixes_of_a_after(t0 + 5.0).await > 0, "fixes of {a} before it went idle");
    assert_eq!(fixes_of_a_after(gap + 1.5).await, 0, "no fixes of {a} while it was idle");
    // It returns, with the other one: fixes again, from a fresh filter.
    post_all(bodies_where(&tr, |_, t| t >= back)).await;
    wait_for("fixes of the returning UAV", Duration::from_secs(30), || async {
        (fixes_of_a_after(back).await > 10).then_some(())
    })
    .await;
    assert_eq!(s.metric("swarmloc_uavs_evicted_total").await, 1.0, "only the idle UAV was evicted");
    s.stop().await;
}
