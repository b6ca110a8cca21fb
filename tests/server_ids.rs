//! One id rule (issue 9 item 6): the server refuses on every route the ids that a trace cannot
//! hold (`" u1"` would read back as `u1`, a `"` is quoting to other CSV readers), and whatever it
//! accepts — odd but valid ids included — `swarmloc export` writes and the trace reader reads back
//! as the same text.

mod server_support;

use std::collections::BTreeSet;
use std::process::Command;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use server_support::*;
use tokio_tungstenite::tungstenite::Message;

/// Valid under the rule, and each awkward for a CSV file or a shell in its own way.
const ODD_UAVS: [&str; 8] = [
    "u 1",                                                              // a space inside
    "ü-drone",                                                          // non-ASCII
    "d;#=1'x'",      // CSV-comment, formula and quote characters other than `"`
    "-leading-dash", // looks like an option
    "🛩\u{fe0f}",     // emoji with a variation selector
    "=SUM(A1)",      // spreadsheet formula
    "a\u{2028}b",    // Unicode line separator inside (not a line break of the trace format)
    "xxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxx", // exactly 64 bytes
];

/// Ids that the server accepted before the rule and `export` then refused (or read back
/// changed): each must be refused with the field named.
const BAD_IDS: [&str; 6] = [" u1", "u1 ", "u\"1", "\"u1\"", "u1\u{a0}", "\u{3000}u1"];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_ingest_accepts_export_writes_and_the_reader_reads_back() {
    let s = TestServer::start(|_| {}).await;
    let t0 = now() - 5.0;
    let nodes = ["gs a", "gs-ö", "n'1", "gs-d"];
    for (k, n) in nodes.iter().enumerate() {
        let url = s.url(&format!("/api/v1/nodes/{}", urlencode(n)));
        let body = json!({"x": 10.0 * k as f64, "y": 5.0 * (k % 2) as f64, "z": 1.0, "p0_dbm": -40.0, "gamma": 2.0});
        let r = s.client.put(url).json(&body).send().await.unwrap();
        assert_eq!(r.status(), 200, "{n:?}: {}", r.text().await.unwrap());
    }

    // Refused on every route, with the item and the field named; nothing stored.
    for (i, bad) in BAD_IDS.iter().enumerate() {
        let t = t0 + i as f64 * 0.01;
        let ok = json!({"t": t, "uav": "fine", "node": nodes[0], "rssi_dbm": -60});
        let (st, b) = s
            .post("/api/v1/reports", &json!({"reports": [ok, {"t": t, "uav": bad, "node": nodes[0], "rssi_dbm": -60}]}))
            .await;
        assert_eq!(st, 422, "report of UAV {bad:?}: {b}");
        assert_eq!(b["details"][0]["index"], 1, "{b}");
        assert_eq!(b["details"][0]["field"], "uav", "{b}");
        let (st, b) = s.post("/api/v1/imu", &json!({"imu": [{"t": t, "uav": bad, "vx": 0, "vy": 0, "vz": 0}]})).await;
        assert_eq!((st, &b["details"][0]["field"]), (422, &json!("uav")), "IMU of UAV {bad:?}: {b}");
        let (st, b) = s.post("/api/v1/gps", &json!({"gps": [{"t": t, "uav": bad, "x": 0, "y": 0, "z": 0}]})).await;
        assert_eq!((st, &b["details"][0]["field"]), (422, &json!("uav")), "GPS of UAV {bad:?}: {b}");
        let r = s
            .client
            .put(s.url(&format!("/api/v1/nodes/{}", urlencode(bad))))
            .json(&json!({"x": 0, "y": 0, "z": 0}))
            .send()
            .await
            .unwrap();
        let st = r.status().as_u16();
        let b: Value = r.json().await.unwrap();
        assert_eq!((st, &b["details"][0]["field"]), (422, &json!("node")), "node {bad:?}: {b}");
        match tokio_tungstenite::connect_async(s.ws_url(&format!("/api/v1/live?uav={}", urlencode(bad)))).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(r)) => {
                assert_eq!(r.status(), 422, "live subscription to {bad:?}")
            }
            other => panic!("live subscription to {bad:?}: {:?}", other.map(|_| ())),
        }
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(s.ws_url("/api/v1/ingest")).await.unwrap();
    for (seq, bad) in BAD_IDS.iter().enumerate() {
        let frame = json!({"seq": seq, "reports": [{"t": t0, "uav": bad, "node": nodes[1], "rssi_dbm": -60}]});
        ws.send(Message::Text(frame.to_string().into())).await.unwrap();
        let Message::Text(t) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
        let v: Value = serde_json::from_str(&t).unwrap();
        assert_eq!(v["error"]["status"], 422, "WebSocket frame of UAV {bad:?}: {v}");
        assert_eq!(v["error"]["details"][0]["field"], "uav", "{v}");
    }
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 0, "nothing of a refused batch is stored");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM uavs").await, 0);

    // The odd but valid ids, over REST and WebSocket: accepted.
    let mut n_reports = 0;
    for (i, u) in ODD_UAVS.iter().enumerate() {
        let reports: Vec<Value> = (0..20)
            .map(|k| {
                json!({"t": t0 + 0.1 * k as f64, "uav": u, "node": nodes[k % nodes.len()], "rssi_dbm": -60.0 - (k % 7) as f64})
            })
            .collect();
        n_reports += reports.len();
        let imu = json!([{"t": t0, "uav": u, "vx": 0.5, "vy": 0, "vz": 0, "alt": 3.0}]);
        if i % 2 == 0 {
            let (st, b) = s.post("/api/v1/reports", &json!({"reports": reports})).await;
            assert_eq!(st, 200, "{u:?}: {b}");
            let (st, b) = s.post("/api/v1/imu", &json!({"imu": imu})).await;
            assert_eq!(st, 200, "{u:?}: {b}");
        } else {
            for (k, frame) in [json!({"seq": 100 + i, "reports": reports}), json!({"seq": 200 + i, "imu": imu})]
                .into_iter()
                .enumerate()
            {
                ws.send(Message::Text(frame.to_string().into())).await.unwrap();
                let Message::Text(t) = ws.next().await.unwrap().unwrap() else { panic!("text ack") };
                let v: Value = serde_json::from_str(&t).unwrap();
                assert!(v["accepted"].as_u64().is_some(), "frame {k} of {u:?}: {v}");
            }
        }
    }
    ws.close(None).await.unwrap();
    let db = s.db.clone();
    let dir = s.stop().await;

    // `swarmloc export` (the real command) writes it all, and the trace reader reads it back.
    let out = dir.path().join("exported");
    let o = Command::new(env!("CARGO_BIN_EXE_swarmloc")).arg("export").arg("--db").arg(&db).arg(&out).output().unwrap();
    assert!(o.status.success(), "export failed: {}", String::from_utf8_lossy(&o.stderr));
    let back = swarmloc::trace::load(&out).unwrap_or_else(|e| panic!("the exported trace does not read back: {e}"));
    let uavs: BTreeSet<&str> = back.uavs.iter().map(String::as_str).collect();
    assert_eq!(uavs, ODD_UAVS.iter().copied().collect::<BTreeSet<_>>(), "UAV ids read back unchanged");
    let node_ids: BTreeSet<&str> = back.nodes.iter().map(|n| n.node.as_str()).collect();
    assert_eq!(node_ids, nodes.iter().copied().collect::<BTreeSet<_>>(), "node ids read back unchanged");
    assert_eq!(back.rssi.len(), n_reports);
    assert_eq!(back.imu.len(), ODD_UAVS.len());
}

/// Percent-encoding of a path segment or query value (every byte outside `A-Za-z0-9-._~`).
fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}
