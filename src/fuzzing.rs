//! Entry points of the fuzz targets (`fuzz/fuzz_targets/*.rs`, `cargo +nightly fuzz run NAME`;
//! README "Fuzzing"). Each runs the server's own code on arbitrary bytes — a panic, or a broken
//! property asserted here, is a bug. `tests/fuzz_regressions.rs` runs every input of
//! `fuzz/regressions/` and `fuzz/seeds/` through them in `cargo test`, so a crash once found
//! stays fixed. Not part of the API.

use std::path::PathBuf;
use std::sync::OnceLock;

use crate::ingest::rejection::parse_json_object;
use crate::ingest::validate::Site;
use crate::ingest::{Registry, Rejection, Submission, TimeRule, check};
use crate::model::NodeSpec;
use crate::server::ingest::{GpsBody, ImuBody, PositionsBody, ReportsBody};
use crate::storage::NodeRecord;

/// The server's time in the targets (Unix s): inputs near it are in the accepted window.
pub const NOW: f64 = 1_765_620_000.0;

fn registry() -> Registry {
    let fixed = |node: &str, pos| NodeSpec { node: node.into(), pos: Some(pos), p0_dbm: Some(-45.0), gamma: Some(2.0) };
    let specs = [
        fixed("gs-a", [0.0, 0.0, 0.0]),
        fixed("gs-b", [30.0, 0.0, 2.0]),
        NodeSpec { node: "relay".into(), pos: None, p0_dbm: None, gamma: None },
    ];
    Registry::new(specs.iter().map(NodeRecord::from_spec).collect())
}

fn rule() -> TimeRule {
    TimeRule { now: NOW, future_margin_s: 5.0, max_age_s: 3600.0 }
}

fn site() -> Site {
    Site::new(crate::ingest::validate::DEFAULT_SITE_RADIUS_M, false, [[0.0, 0.0, 0.0], [30.0, 0.0, 2.0]].into_iter())
}

/// A refusal is built into its answer as the edges build it (sentence, details, echo caps).
fn answer(e: &Rejection) {
    let body = e.body();
    assert!(body["error"].is_string(), "every refusal has a sentence: {body}");
    let _ = (e.reason(), e.retry_after_s());
}

/// The REST ingest path: `data` parsed as each ingest body (as `AppJson` parses it), its
/// submission validated whole (`ingest::check`, what `Ingest::submit` checks before committing).
pub fn ingest_json(data: &[u8]) {
    let (registry, rule, site) = (registry(), rule(), site());
    let submissions: [Result<Submission, Rejection>; 4] = [
        parse_json_object::<ReportsBody>(data).and_then(ReportsBody::submission),
        parse_json_object::<ImuBody>(data).and_then(ImuBody::submission),
        parse_json_object::<GpsBody>(data).and_then(GpsBody::submission),
        parse_json_object::<PositionsBody>(data).and_then(|b| b.submission("relay".into())),
    ];
    for s in submissions {
        match s.and_then(|s| check(&s, &rule, &registry, &site)) {
            Ok(()) => {}
            Err(e) => answer(&e),
        }
    }
}

/// The ingest WebSocket's frame handler: a text frame (the socket closes on invalid UTF-8
/// before the handler sees it) read into its submission, with and without a client id, then
/// validated; a refusal is built into its error ack.
pub fn ws_frame(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let (registry, rule, site) = (registry(), rule(), site());
    for client in [None, Some("client-1")] {
        let (seq, e) = match crate::server::ingest_ws::frame_submission(text, client) {
            Ok((seq, s, _id)) => match check(&s, &rule, &registry, &site) {
                Ok(()) => continue,
                Err(e) => (seq, e),
            },
            Err(f) => f,
        };
        let ack: serde_json::Value = serde_json::from_str(&crate::server::ingest_ws::error_ack(seq, &e)).unwrap();
        assert!(ack["error"]["status"].is_u64(), "{ack}");
    }
}

/// A folder of this process for the trace target's files.
fn scratch() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("swarmloc-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(d.join("in")).unwrap();
        std::fs::create_dir_all(d.join("out")).unwrap();
        d
    })
}

/// The files of a trace, in the order the trace target cuts its input at NUL bytes.
pub const TRACE_FILES: [&str; 5] = ["nodes.csv", "rssi.csv", "imu.csv", "node_track.csv", "truth.csv"];

/// The trace reader: `data` cut at NUL bytes into the files of [`TRACE_FILES`] (missing ones
/// absent), read with `trace::load`. A trace it accepts must be written back (`trace::write`:
/// the same id and node rules) and read again to the same trace.
pub fn trace_csv(data: &[u8]) {
    let dir = scratch();
    let (input, output) = (dir.join("in"), dir.join("out"));
    let mut parts = data.split(|&b| b == 0);
    for name in TRACE_FILES {
        let path = input.join(name);
        match parts.next() {
            Some(p) => std::fs::write(&path, p).unwrap(),
            None => {
                let _ = std::fs::remove_file(&path);
            }
        }
    }
    let _ = std::fs::remove_file(input.join("trace.json"));
    let Ok(trace) = crate::trace::load(&input) else { return };
    crate::trace::write(&output, &trace).unwrap_or_else(|e| panic!("a trace the reader took cannot be written: {e}"));
    for name in TRACE_FILES {
        // The writer leaves out empty optional files: remove those of an earlier input.
        let written = output.join(name);
        if written.exists() && !trace_has(&trace, name) {
            std::fs::remove_file(written).unwrap();
        }
    }
    let back = crate::trace::load(&output).unwrap_or_else(|e| panic!("a written trace does not read back: {e}"));
    assert_eq!(back.nodes, trace.nodes);
    assert_eq!(back.uavs, trace.uavs);
    assert_eq!(back.rssi, trace.rssi);
    assert_eq!(back.imu, trace.imu);
    assert_eq!(back.node_track, trace.node_track);
    assert_eq!(back.truth, trace.truth);
}

fn trace_has(trace: &crate::trace::Trace, name: &str) -> bool {
    match name {
        "imu.csv" => !trace.imu.is_empty(),
        "node_track.csv" => !trace.node_track.is_empty(),
        "truth.csv" => !trace.truth.is_empty(),
        _ => true,
    }
}
