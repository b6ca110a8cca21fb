//! Writing then reading a trace gives back exactly the same trace (floats round-trip bit for bit).

use swarmloc::model::NodeSpec;
use swarmloc::trace::{self, ImuRow, PosRow, RssiRow, Trace};

fn awkward_trace() -> Trace {
    let nodes = vec![
        NodeSpec { node: "n-1".into(), pos: Some([0.1, -2.0e-7, 1.0 / 3.0]), p0_dbm: Some(-40.17), gamma: Some(2.05) },
        NodeSpec { node: "n 2".into(), pos: Some([1e6, 12345.678901234567, 0.0]), p0_dbm: None, gamma: None },
        NodeSpec { node: "relay".into(), pos: None, p0_dbm: Some(-39.0), gamma: None },
    ];
    let uavs = vec!["uav-b".to_string(), "uav-a".to_string()];
    let rssi = vec![
        RssiRow { t: 0.1 + 0.2, uav: 0, node: 0, rssi_dbm: -61.0 },
        RssiRow { t: 0.0, uav: 1, node: 2, rssi_dbm: -70.5 },
        RssiRow { t: 1e-9, uav: 1, node: 1, rssi_dbm: -95.25 },
        RssiRow { t: 2.0 / 3.0, uav: 0, node: 2, rssi_dbm: -3.0e-3 },
    ];
    let imu = vec![
        ImuRow { t: 0.05, uav: 0, vel: [1.0 / 7.0, -0.0, 2.5e-12], alt: Some(20.123456789012345) },
        ImuRow { t: 0.07, uav: 1, vel: [0.0, 0.0, 0.0], alt: None },
    ];
    let truth = vec![
        PosRow { t: 0.0, id: 0, pos: [f64::MIN_POSITIVE, 1.0, 2.0] },
        PosRow { t: 0.1, id: 1, pos: [3.0, 4.0, 5.0] },
    ];
    let node_track = vec![
        PosRow { t: 0.0, id: 2, pos: [0.0, 0.0, 30.0] },
        PosRow { t: 0.1, id: 2, pos: [0.3, 0.1, 30.000000000000004] },
    ];
    let meta = serde_json::json!({"origin": {"lat": 52.1, "lon": 21.0, "alt": 100.0}, "note": "x"});
    Trace { dir: Default::default(), nodes, uavs, node_track, rssi, imu, truth, gps: Vec::new(), meta }
}

fn assert_same(a: &Trace, b: &Trace) {
    assert_eq!(a.nodes, b.nodes);
    assert_eq!(a.uavs, b.uavs);
    assert_eq!(a.rssi, b.rssi);
    assert_eq!(a.imu, b.imu);
    assert_eq!(a.truth, b.truth);
    assert_eq!(a.node_track, b.node_track);
    assert_eq!(a.meta, b.meta);
    // PartialEq treats -0.0 == 0.0: compare bits too.
    let bits = |t: &Trace| t.imu.iter().flat_map(|r| r.vel.map(f64::to_bits)).collect::<Vec<_>>();
    assert_eq!(bits(a), bits(b));
}

#[test]
fn write_then_load_is_identity() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nested").join("trace");
    let t = awkward_trace();
    trace::write(&out, &t).unwrap();
    let back = trace::load(&out).unwrap();
    assert_eq!(back.dir, out);
    assert_same(&t, &back);
    // And a second round trip writes byte-identical files.
    let out2 = dir.path().join("again");
    trace::write(&out2, &back).unwrap();
    for f in ["nodes.csv", "rssi.csv", "imu.csv", "truth.csv", "node_track.csv", "trace.json"] {
        assert_eq!(std::fs::read(out.join(f)).unwrap(), std::fs::read(out2.join(f)).unwrap(), "{f}");
    }
}

#[test]
fn optional_files_are_written_only_when_they_have_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = awkward_trace();
    t.imu.clear();
    t.truth.clear();
    t.meta = serde_json::Value::Null;
    t.nodes[2].pos = Some([1.0, 1.0, 1.0]);
    t.node_track.clear();
    trace::write(dir.path(), &t).unwrap();
    for f in ["imu.csv", "truth.csv", "node_track.csv", "trace.json"] {
        assert!(!dir.path().join(f).exists(), "{f} should not be written");
    }
    assert_same(&t, &trace::load(dir.path()).unwrap());
}

#[test]
fn ids_that_cannot_be_written_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = awkward_trace();
    t.uavs[1] = "a,b".into();
    let msg = trace::write(dir.path(), &t).unwrap_err().to_string();
    assert!(msg.contains("rssi.csv") && msg.contains("\"a,b\""), "{msg}");
}

#[test]
fn simulated_trace_round_trips_and_its_config_is_recorded() {
    use swarmloc::trace::simulate::{SimConfig, simulate};
    let cfg = SimConfig { duration_s: 20.0, seed: 5, ..SimConfig::default() };
    let t = simulate(&cfg).unwrap();
    let dir = tempfile::tempdir().unwrap();
    trace::write(dir.path(), &t).unwrap();
    let back = trace::load(dir.path()).unwrap();
    assert_same(&t, &back);
    let recorded: SimConfig = serde_json::from_value(back.meta["config"].clone()).unwrap();
    assert_eq!(recorded, cfg);
}
