//! `swarmloc load` against real servers on real ports: the bare parse-and-answer handler (every
//! report sent is accepted, latencies are measured, nothing is late at a modest rate) and a
//! server that refuses batches (errors are counted by status, nothing counts as accepted).

use std::time::Duration;

use axum::routing::{get, post, put};
use clap::Parser;
use swarmloc::cli::load::{self, LoadArgs, bare::BareServer, sim};

#[derive(Parser)]
struct Wrap {
    #[command(flatten)]
    args: LoadArgs,
}

fn args(extra: &[&str]) -> LoadArgs {
    let mut argv = vec!["load", "--uavs", "5", "--nodes", "4", "--rate", "10", "--duration", "2", "--no-live"];
    argv.extend_from_slice(extra);
    Wrap::parse_from(argv).args
}

fn trace(a: &LoadArgs) -> swarmloc::trace::Trace {
    let spec = sim::SwarmSpec { uavs: a.uavs, nodes: a.nodes, rate_hz: a.rate, duration_s: 5.0, seed: 3 };
    sim::simulated_trace(&spec).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bare_handler_accepts_everything_sent_over_http_and_ws() {
    let server = BareServer::start(1).unwrap();
    for transport in ["http", "ws"] {
        let a = args(&["--transport", transport, "--batch", "50"]);
        let r = load::measure(&server.url(), trace(&a), &a, None).await.unwrap();
        // 5 UAVs × 4 nodes × 10 Hz = 200 reports/s for 2 s.
        assert!(r.reports_sent >= 300, "{transport}: sent {}", r.reports_sent);
        assert_eq!(r.reports_accepted, r.reports_sent, "{transport}");
        assert!(r.errors.is_empty(), "{transport}: {:?}", r.errors);
        assert!(r.side_items_sent > 0, "{transport}: IMU and node positions are sent too");
        let ack = r.ack.unwrap();
        assert!(ack.count > 5 && ack.p50_ms <= ack.p99_ms && ack.p99_ms <= ack.max_ms);
        assert!((r.scheduled_reports_per_s - 200.0).abs() < 10.0, "{}", r.scheduled_reports_per_s);
        assert!(r.offered_reports_per_s > 150.0, "{transport}: open loop holds the rate: {}", r.offered_reports_per_s);
        assert!(r.report_to_fix.is_none(), "no live subscription was asked for");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_batches_are_counted_by_status() {
    let app = axum::Router::new()
        .route("/api/v1/nodes/{node}", put(|| async { "{}" }))
        .route("/api/v1/reports", post(|| async { (axum::http::StatusCode::UNPROCESSABLE_ENTITY, "{}") }))
        .route("/api/v1/imu", post(|| async { (axum::http::StatusCode::TOO_MANY_REQUESTS, "{}") }))
        .route("/api/v1/nodes/{node}/positions", post(|| async { r#"{"accepted": 1}"# }))
        .route("/metrics", get(|| async { "process_resident_memory_bytes 12345678\n" }));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    let a = args(&["--batch", "100"]);
    let r =
        tokio::time::timeout(Duration::from_secs(30), load::measure(&format!("http://{addr}"), trace(&a), &a, None))
            .await
            .unwrap()
            .unwrap();
    assert_eq!(r.reports_accepted, 0);
    let refused = r.errors.get("reports 422").copied().unwrap_or(0);
    assert!(
        refused > 0 && refused == r.batches_sent,
        "every report batch refused: {:?} of {}",
        r.errors,
        r.batches_sent
    );
    assert!(r.errors.get("imu 429").copied().unwrap_or(0) > 0, "{:?}", r.errors);
    assert!(r.ack.is_none(), "refused batches have no ack latency");
    let m = r.memory.unwrap();
    assert_eq!((m.rss_bytes, m.source.as_str()), (12_345_678, "metrics"));
}

#[tokio::test]
async fn node_registration_failure_names_the_request() {
    let app =
        axum::Router::new().route("/api/v1/nodes/{node}", put(|| async { (axum::http::StatusCode::FORBIDDEN, "no") }));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    let a = args(&[]);
    let e = load::measure(&format!("http://{addr}"), trace(&a), &a, None).await.unwrap_err().to_string();
    assert!(e.contains("PUT") && e.contains("/api/v1/nodes/gnd-01") && e.contains("403"), "{e}");
}
