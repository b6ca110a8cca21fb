//! The fuzz targets' seeds and every input that once crashed one (`fuzz/seeds/TARGET/`,
//! `fuzz/regressions/TARGET/`), run through the targets' code (`swarmloc::fuzzing`) on stable
//! Rust in `cargo test`: a crash found by fuzzing stays fixed.

use std::path::Path;

fn inputs(target: &str) -> Vec<(String, Vec<u8>)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut out = Vec::new();
    for kind in ["seeds", "regressions"] {
        let Ok(dir) = std::fs::read_dir(root.join(kind).join(target)) else { continue };
        for e in dir {
            let p = e.unwrap().path();
            out.push((p.display().to_string(), std::fs::read(&p).unwrap()));
        }
    }
    out
}

fn run(target: &str, f: fn(&[u8])) {
    let inputs = inputs(target);
    assert!(!inputs.is_empty(), "no seeds for {target}");
    for (name, data) in inputs {
        if std::panic::catch_unwind(|| f(&data)).is_err() {
            panic!("fuzz input {name} panics");
        }
    }
}

#[test]
fn ingest_json_inputs() {
    run("ingest_json", swarmloc::fuzzing::ingest_json);
}

#[test]
fn ws_frame_inputs() {
    run("ws_frame", swarmloc::fuzzing::ws_frame);
}

#[test]
fn trace_csv_inputs() {
    run("trace_csv", swarmloc::fuzzing::trace_csv);
}

/// The trace seed is a valid trace, so the target's write-and-read-back check runs on it.
#[test]
fn the_full_trace_seed_is_a_valid_trace() {
    let data = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/trace_csv/full")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, part) in swarmloc::fuzzing::TRACE_FILES.iter().zip(data.split(|&b| b == 0)) {
        std::fs::write(dir.path().join(name), part).unwrap();
    }
    let t = swarmloc::trace::load(dir.path()).unwrap();
    assert_eq!((t.nodes.len(), t.rssi.len(), t.imu.len(), t.node_track.len(), t.truth.len()), (2, 2, 1, 1, 1));
}
