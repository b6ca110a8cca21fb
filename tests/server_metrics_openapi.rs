//! `/metrics` and `/api/v1/openapi.json` on the real server (issue 5, evidence 3): the counters
//! move as reports arrive and are rejected; the OpenAPI document parses and lists exactly the
//! routes the router has — checked both against the router's source and by probing each route.

mod server_support;

use std::collections::BTreeSet;
use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;
use swarmloc::server::openapi::ROUTES;

/// The value of an unlabelled (or exactly labelled) sample in Prometheus text, 0 when absent.
fn sample(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.rsplit_once(' '))
        .filter(|(k, _)| *k == name)
        .map(|(_, v)| v.parse::<f64>().unwrap())
        .sum()
}

/// The sum over every label set of a metric family.
fn family_sum(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.rsplit_once(' '))
        .filter(|(k, _)| *k == name || k.starts_with(&format!("{name}{{")))
        .map(|(_, v)| v.parse::<f64>().unwrap())
        .sum()
}

async fn metrics(s: &TestServer) -> String {
    let r = s.client.get(s.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let ct = r.headers()["content-type"].to_str().unwrap().to_owned();
    assert!(ct.starts_with("text/plain"), "content type {ct}");
    r.text().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_counters_move_as_reports_arrive() {
    let s = TestServer::start(|_| {}).await;
    let (st, _) = s.put_node("gs-a", &json!({"x": 0.0, "y": 0.0, "z": 2.0, "p0_dbm": -40.0, "gamma": 2.0})).await;
    assert_eq!(st, 200);
    let before = metrics(&s).await;
    let accepted0 = sample(&before, "swarmloc_reports_accepted_total");
    let rejected0 = family_sum(&before, "swarmloc_reports_rejected_total");
    let commits0 = sample(&before, "swarmloc_batch_commit_seconds_count");

    let t = now();
    let reports: Vec<Value> = (0..7)
        .map(|k| json!({"t": t - 1.0 + 0.1 * k as f64, "uav": "uav-1", "node": "gs-a", "rssi_dbm": -60}))
        .collect();
    let (st, body) = s.post("/api/v1/reports", &json!({ "reports": reports })).await;
    assert_eq!((st, body["accepted"].as_u64()), (200, Some(7)), "{body}");
    // A rejected batch: one bad item makes the whole batch count as rejected.
    let bad = json!({"reports": [{"t": t, "uav": "uav-1", "node": "gs-a", "rssi_dbm": 99}]});
    let (st, _) = s.post("/api/v1/reports", &bad).await;
    assert_eq!(st, 422);

    // The per-node counts and the commit histogram are updated by the dispatcher that forwards a
    // committed batch to the engine, after the writer has answered: wait for them.
    let after = wait_for("the committed batch counted per node", Duration::from_secs(10), || async {
        let m = metrics(&s).await;
        (sample(&m, "swarmloc_node_reports_total{node=\"gs-a\"}") >= 7.0
            && sample(&m, "swarmloc_batch_commit_seconds_count") > commits0)
            .then_some(m)
    })
    .await;
    assert_eq!(sample(&after, "swarmloc_reports_accepted_total") - accepted0, 7.0);
    assert!(family_sum(&after, "swarmloc_reports_rejected_total") - rejected0 >= 1.0, "{after}");
    assert!(sample(&after, "swarmloc_batch_commit_seconds_count") > commits0);
    assert_eq!(sample(&after, "swarmloc_node_reports_total{node=\"gs-a\"}"), 7.0, "{after}");
    assert!(sample(&after, "process_resident_memory_bytes") > 1e6);
    assert!(after.lines().any(|l| l.starts_with("swarmloc_database_bytes ")), "{after}");
    s.stop().await;
}

/// `(METHOD, path)` of every `.route("path", method(...))` in the server's source files.
fn routes_in_source() -> BTreeSet<(String, String)> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/src/server");
    let mut out = BTreeSet::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "rs") {
            continue;
        }
        let src = std::fs::read_to_string(&path).unwrap();
        for piece in src.split(".route(\"").skip(1) {
            let (route, rest) = piece.split_once('"').unwrap();
            let rest = rest.trim_start_matches(',').trim_start();
            let method = rest.split('(').next().unwrap().trim().to_ascii_uppercase();
            out.insert((method, route.to_owned()));
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_lists_every_route_the_router_has() {
    // Source side: every route registered in src/server is documented, and nothing else is.
    let listed: BTreeSet<(String, String)> = ROUTES.iter().map(|(m, p)| (m.to_string(), p.to_string())).collect();
    let mut in_source = routes_in_source();
    // The web map's asset routes serve the page's own files; they are not API routes.
    in_source.retain(|(_, p)| p != "/index.html" && p != "/static/{name}");
    assert_eq!(in_source, listed, "routes in src/server vs openapi::ROUTES");

    let s = TestServer::start(|_| {}).await;
    let doc: Value = s.client.get(s.url("/api/v1/openapi.json")).send().await.unwrap().json().await.unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."), "{}", doc["openapi"]);
    let paths = doc["paths"].as_object().unwrap();
    let mut documented = BTreeSet::new();
    for (p, ops) in paths {
        for m in ops.as_object().unwrap().keys() {
            if ["get", "put", "post", "delete", "patch"].contains(&m.as_str()) {
                documented.insert((m.to_ascii_uppercase(), p.clone()));
            }
        }
    }
    assert_eq!(documented, listed, "the served document vs openapi::ROUTES");

    // Router side: every documented route exists on the running server (not 404 / 405).
    let (st, _) = s.put_node("gs-a", &json!({"x": 0.0, "y": 0.0, "z": 2.0, "p0_dbm": null, "gamma": null})).await;
    assert_eq!(st, 200);
    for (method, path) in ROUTES {
        let concrete = path.replace("{node}", "gs-a").replace("{uav}", "uav-1");
        let req = match *method {
            "GET" => s.client.get(s.url(&concrete)),
            "POST" => s.client.post(s.url(&concrete)).json(&json!({})),
            "PUT" => s.client.put(s.url(&concrete)).json(&json!({})),
            other => panic!("unexpected method {other}"),
        };
        let st = req.timeout(Duration::from_secs(10)).send().await.unwrap().status().as_u16();
        // Unknown UAV track is a documented 404 with an error body; everything else must route.
        let not_routed = st == 405 || (st == 404 && !concrete.contains("/uavs/uav-1/"));
        assert!(!not_routed, "{method} {concrete} answered {st}: the router lacks a documented route");
    }
    s.stop().await;
}
