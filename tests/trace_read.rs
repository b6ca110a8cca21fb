//! Reading traces: a valid folder loads with interned ids; every kind of bad input gives one error
//! naming the file, the line and the column.

use std::fs;
use std::path::Path;

use swarmloc::trace::{self, TraceError};

const NODES: &str = "node,x,y,z,p0_dbm,gamma\nn1,0,0,1,-40,2.0\nn2,50,0,2,,\nrelay,,,,-41,2.1\n";
const TRACK: &str = "t,node,x,y,z\n0,relay,0,0,30\n10,relay,10,20,40\n";
const RSSI: &str =
    "t,uav,node,rssi_dbm\n0.0,u1,n1,-60\n0.0,u2,n2,-61\n0.1,u1,n2,-70\n0.1,u1,relay,-55\n0.2,u2,n1,-72\n";
const IMU: &str = "t,uav,vx,vy,vz,alt\n0.0,u1,1,2,0.5,20\n0.1,u1,1,2,0.5,\n0.0,u2,0,0,0,10\n";
const TRUTH: &str = "t,uav,x,y,z\n0,u1,1,2,20\n0.1,u2,3,4,10\n";

fn write_trace(dir: &Path, files: &[(&str, &str)]) {
    for (name, text) in files {
        fs::write(dir.join(name), text).unwrap();
    }
}

fn valid(dir: &Path) {
    write_trace(
        dir,
        &[("nodes.csv", NODES), ("node_track.csv", TRACK), ("rssi.csv", RSSI), ("imu.csv", IMU), ("truth.csv", TRUTH)],
    );
}

/// Load a valid trace with one file replaced; return the error text.
fn error_with(name: &str, text: &str) -> (String, TraceError) {
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    fs::write(dir.path().join(name), text).unwrap();
    let e = trace::load(dir.path()).expect_err("the trace must be rejected");
    (e.to_string(), e)
}

fn assert_at(msg: &str, file: &str, line: u64, col: usize, column: &str) {
    let want = format!("{file}:{line}:{col} ({column}): ");
    assert!(msg.contains(&want), "expected `{want}` in: {msg}");
}

#[test]
fn valid_trace_loads_with_interned_ids() {
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    let t = trace::load(dir.path()).unwrap();
    assert_eq!(t.nodes.len(), 3);
    assert_eq!(t.nodes[0].pos, Some([0.0, 0.0, 1.0]));
    assert_eq!(t.nodes[0].p0_dbm, Some(-40.0));
    assert_eq!(t.nodes[1].p0_dbm, None);
    assert_eq!(t.nodes[1].gamma, None);
    assert_eq!(t.nodes[2].pos, None);
    assert_eq!(t.uavs, vec!["u1".to_string(), "u2".to_string()]);
    assert_eq!(t.rssi.len(), 5);
    assert_eq!((t.rssi[1].uav, t.rssi[1].node, t.rssi[1].rssi_dbm), (1, 1, -61.0));
    assert_eq!((t.rssi[3].uav, t.rssi[3].node), (0, 2));
    assert_eq!(t.imu[0].alt, Some(20.0));
    assert_eq!(t.imu[1].alt, None);
    assert_eq!(t.imu[2].uav, 1);
    assert_eq!(t.truth[1].id, 1);
    assert_eq!(t.node_track.len(), 2);
    assert!(t.meta.is_null());
}

#[test]
fn node_track_is_interpolated_linearly() {
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    let t = trace::load(dir.path()).unwrap();
    let relay = t.node_index("relay").unwrap();
    assert_eq!(t.node_position_at(relay, 5.0), Some([5.0, 10.0, 35.0]));
    assert_eq!(t.node_position_at(relay, 2.5), Some([2.5, 5.0, 32.5]));
    assert_eq!(t.node_position_at(relay, -1.0), Some([0.0, 0.0, 30.0]));
    assert_eq!(t.node_position_at(relay, 99.0), Some([10.0, 20.0, 40.0]));
    assert_eq!(t.node_position_at(0, 5.0), Some([0.0, 0.0, 1.0]));
    assert_eq!(t.node_position_at(9, 5.0), None);
}

#[test]
fn crlf_bom_blank_lines_column_order_and_extras_are_accepted() {
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    let rssi = "\u{feff}extra,rssi_dbm,node,uav,t\r\nq,-60,n1,u1,0\r\n\r\nq, -61 ,n2,u2,0.5\r\n";
    fs::write(dir.path().join("rssi.csv"), rssi).unwrap();
    fs::write(dir.path().join("notes.txt"), "ignored").unwrap();
    fs::write(dir.path().join("trace.json"), r#"{"origin": {"lat": 1.5, "lon": 2, "alt": 3}}"#).unwrap();
    let t = trace::load(dir.path()).unwrap();
    assert_eq!(t.rssi.len(), 2);
    assert_eq!(t.rssi[1].rssi_dbm, -61.0);
    assert_eq!(t.rssi[1].t, 0.5);
    assert_eq!(t.meta["origin"]["lat"], 1.5);
}

#[test]
fn missing_required_file() {
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    fs::remove_file(dir.path().join("rssi.csv")).unwrap();
    let e = trace::load(dir.path()).unwrap_err();
    assert!(e.file().ends_with("rssi.csv"), "{e}");
    assert!(e.to_string().contains("rssi.csv: required file is missing"), "{e}");
}

#[test]
fn missing_required_column() {
    let (msg, e) = error_with("rssi.csv", "t,uav,node\n0,u1,n1\n");
    assert!(e.file().ends_with("rssi.csv"));
    assert!(msg.contains("rssi.csv:1: required column `rssi_dbm` is missing"), "{msg}");
}

#[test]
fn bad_number() {
    let (msg, _) = error_with("rssi.csv", "t,uav,node,rssi_dbm\n0,u1,n1,-60\n0.1,u1,n1,abc\n");
    assert_at(&msg, "rssi.csv", 3, 4, "rssi_dbm");
    assert!(msg.ends_with("\"abc\" is not a number"), "{msg}");
}

#[test]
fn nan_and_infinity_are_rejected() {
    let (msg, _) = error_with("rssi.csv", "t,uav,node,rssi_dbm\n0,u1,n1,NaN\n");
    assert_at(&msg, "rssi.csv", 2, 4, "rssi_dbm");
    assert!(msg.contains("not a finite number"), "{msg}");
    let (msg, _) = error_with("truth.csv", "t,uav,x,y,z\n0,u1,1,inf,3\n");
    assert_at(&msg, "truth.csv", 2, 4, "y");
    let (msg, _) = error_with("imu.csv", "t,uav,vx,vy,vz,alt\n-infinity,u1,1,2,3,4\n");
    assert_at(&msg, "imu.csv", 2, 1, "t");
}

#[test]
fn empty_required_number() {
    let (msg, _) = error_with("rssi.csv", "t,uav,node,rssi_dbm\n,u1,n1,-50\n");
    assert_at(&msg, "rssi.csv", 2, 1, "t");
}

#[test]
fn unknown_node_id() {
    let (msg, _) = error_with("rssi.csv", "t,uav,node,rssi_dbm\n0,u1,n1,-60\n0,u1,n9,-60\n");
    assert_at(&msg, "rssi.csv", 3, 3, "node");
    assert!(msg.contains("unknown node \"n9\""), "{msg}");
    let (msg, _) = error_with("node_track.csv", "t,node,x,y,z\n0,relay,0,0,1\n1,ghost,0,0,1\n");
    assert_at(&msg, "node_track.csv", 3, 2, "node");
}

#[test]
fn unknown_uav_id() {
    let (msg, _) = error_with("imu.csv", "t,uav,vx,vy,vz,alt\n0,u1,0,0,0,\n0,u7,0,0,0,\n");
    assert_at(&msg, "imu.csv", 3, 2, "uav");
    assert!(msg.contains("unknown UAV \"u7\""), "{msg}");
    let (msg, _) = error_with("truth.csv", "t,x,y,z,uav\n0,1,2,3,zz\n");
    assert_at(&msg, "truth.csv", 2, 5, "uav");
}

#[test]
fn decreasing_link_times() {
    // u1→n1 goes 0.5 then 0.2 (line 4); other links interleave freely.
    let (msg, _) = error_with("rssi.csv", "t,uav,node,rssi_dbm\n0.5,u1,n1,-60\n0.1,u1,n2,-60\n0.2,u1,n1,-60\n");
    assert_at(&msg, "rssi.csv", 4, 1, "t");
    assert!(msg.contains("line 2"), "{msg}");
    let (msg, _) = error_with("truth.csv", "t,uav,x,y,z\n1,u1,0,0,0\n0,u2,0,0,0\n0.5,u1,0,0,0\n");
    assert_at(&msg, "truth.csv", 4, 1, "t");
}

#[test]
fn empty_files() {
    let (msg, _) = error_with("rssi.csv", "");
    assert!(msg.contains("rssi.csv: empty file: no header row"), "{msg}");
    let (msg, _) = error_with("imu.csv", "t,uav,vx,vy,vz,alt\n\n");
    assert!(msg.contains("imu.csv: empty file: no data rows"), "{msg}");
}

#[test]
fn duplicate_node_and_partial_position() {
    let (msg, _) = error_with("nodes.csv", "node,x,y,z,p0_dbm,gamma\nn1,0,0,1,,\nn2,1,1,1,,\nrelay,,,,,\nn1,5,5,5,,\n");
    assert_at(&msg, "nodes.csv", 5, 1, "node");
    assert!(msg.contains("duplicate node \"n1\""), "{msg}");
    let (msg, _) = error_with("nodes.csv", "node,x,y,z\nn1,0,,1\nn2,1,1,1\nrelay,,,\n");
    assert_at(&msg, "nodes.csv", 2, 3, "y");
}

#[test]
fn moving_node_without_track() {
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    fs::remove_file(dir.path().join("node_track.csv")).unwrap();
    let msg = trace::load(dir.path()).unwrap_err().to_string();
    assert_at(&msg, "nodes.csv", 4, 2, "x");
    assert!(msg.contains("\"relay\""), "{msg}");
}

#[test]
fn wrong_number_of_values_and_bad_json() {
    let (msg, _) = error_with("rssi.csv", "t,uav,node,rssi_dbm\n0,u1,n1,-60\n0.1,u1,n1\n");
    assert!(msg.contains("rssi.csv:3: 3 values, but the header has 4 columns"), "{msg}");
    let (msg, e) = error_with("trace.json", "{\"origin\": \n [1,}");
    assert!(e.file().ends_with("trace.json"));
    assert!(msg.contains("trace.json:2: invalid JSON"), "{msg}");
}

#[test]
fn many_ids_with_a_shared_prefix_are_interned_correctly() {
    // 20 nodes (beyond the linear-scan size) whose ids share their first 8 bytes.
    let dir = tempfile::tempdir().unwrap();
    let mut nodes = String::from("node,x,y,z\n");
    let mut rssi = String::from("t,uav,node,rssi_dbm\n");
    for j in 0..20 {
        nodes.push_str(&format!("shared-prefix-{j:02},{j},0,1\n"));
    }
    for k in 0..60 {
        let (u, j) = (k % 7, (k * 13) % 20);
        rssi.push_str(&format!("{k},long-uav-name-{u},shared-prefix-{j:02},-{}\n", 40 + j));
    }
    write_trace(dir.path(), &[("nodes.csv", &nodes), ("rssi.csv", &rssi)]);
    let t = trace::load(dir.path()).unwrap();
    assert_eq!(t.uavs.len(), 7);
    for (k, r) in t.rssi.iter().enumerate() {
        let (u, j) = (k % 7, (k * 13) % 20);
        assert_eq!(t.nodes[r.node as usize].node, format!("shared-prefix-{j:02}"));
        assert_eq!(t.uavs[r.uav as usize], format!("long-uav-name-{u}"));
        assert_eq!(r.rssi_dbm, -(40.0 + j as f64));
    }
    let bad = rssi.replace("shared-prefix-07", "shared-prefix-7x");
    write_trace(dir.path(), &[("rssi.csv", &bad)]);
    let msg = trace::load(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("unknown node \"shared-prefix-7x\""), "{msg}");
}

/// `nodes.csv` may give a fixed node by `lat,lon,alt` (WGS84) when `trace.json` has an origin:
/// the reader converts it with the crate's geodesy; without an origin, or with both kinds on one
/// row, the error names the file, line and column.
#[test]
fn nodes_by_latitude_and_longitude_with_an_origin() {
    use swarmloc::estimation::geodesy::enu_to_wgs84;
    use swarmloc::model::Origin;
    let o = Origin { lat: 52.0, lon: 21.0, alt: 100.0 };
    let (lat, lon, alt) = enu_to_wgs84(&o, [1000.0, -250.0, 12.0]);
    let nodes = format!(
        "node,x,y,z,lat,lon,alt,p0_dbm,gamma\nn1,0,0,1,,,,-40,2.0\nn2,,,,{lat},{lon},{alt},,\nrelay,,,,,,,-41,2.1\n"
    );
    let meta = r#"{"origin": {"lat": 52.0, "lon": 21.0, "alt": 100.0}}"#;
    let dir = tempfile::tempdir().unwrap();
    valid(dir.path());
    write_trace(dir.path(), &[("nodes.csv", &nodes), ("trace.json", meta)]);
    let t = trace::load(dir.path()).unwrap();
    let p = t.nodes[1].pos.unwrap();
    for (got, want) in p.iter().zip([1000.0, -250.0, 12.0]) {
        assert!((got - want).abs() < 1e-6, "{p:?}");
    }
    assert_eq!(t.nodes[0].pos, Some([0.0, 0.0, 1.0]));
    assert_eq!(t.nodes[2].pos, None);

    // Only lat,lon,alt columns: fine too.
    let only = format!("node,lat,lon,alt\nn1,{lat},{lon},{alt}\nn2,{lat},{lon},{alt}\nrelay,,,\n");
    write_trace(dir.path(), &[("nodes.csv", &only)]);
    assert!(trace::load(dir.path()).is_ok());

    // Both on one row; a missing altitude; an impossible latitude.
    let both = format!("node,x,y,z,lat,lon,alt\nn1,0,0,1,{lat},{lon},{alt}\nn2,1,1,1,,,\nrelay,,,,,,\n");
    write_trace(dir.path(), &[("nodes.csv", &both)]);
    assert_at(&trace::load(dir.path()).unwrap_err().to_string(), "nodes.csv", 2, 5, "lat");
    let partial = format!("node,lat,lon,alt\nn1,{lat},{lon},\nn2,{lat},{lon},{alt}\nrelay,,,\n");
    write_trace(dir.path(), &[("nodes.csv", &partial)]);
    assert_at(&trace::load(dir.path()).unwrap_err().to_string(), "nodes.csv", 2, 4, "alt");
    write_trace(dir.path(), &[("nodes.csv", "node,lat,lon,alt\nn1,91,21,0\nn2,52,21,0\nrelay,,,\n")]);
    assert_at(&trace::load(dir.path()).unwrap_err().to_string(), "nodes.csv", 2, 2, "lat");

    // Without an origin a latitude cannot be placed.
    fs::remove_file(dir.path().join("trace.json")).unwrap();
    write_trace(dir.path(), &[("nodes.csv", &only)]);
    let e = trace::load(dir.path()).unwrap_err().to_string();
    assert_at(&e, "nodes.csv", 2, 2, "lat");
    assert!(e.contains("origin"), "{e}");
    // A malformed origin is an error on trace.json.
    write_trace(dir.path(), &[("trace.json", r#"{"origin": {"lat": 52}}"#)]);
    let e = trace::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("trace.json") && e.contains("origin"), "{e}");
}
