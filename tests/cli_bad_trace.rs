//! The real binary on broken traces: one clear error naming file, line and column, and a
//! non-zero exit, for every kind of bad input the trace format names.

use std::path::Path;
use std::process::Command;

const NODES: &str = "node,x,y,z,p0_dbm,gamma\na,0,0,0,-40,2\nb,10,0,0,-40,2\nc,0,10,0,-40,2\n";
const RSSI: &str = "t,uav,node,rssi_dbm\n0.0,u1,a,-60\n0.1,u1,b,-61\n0.2,u1,c,-62\n0.3,u1,a,-60\n";
const TRUTH: &str = "t,uav,x,y,z\n0.0,u1,1,1,1\n0.5,u1,1,1,1\n";

fn trace_dir(nodes: &str, rssi: Option<&str>, truth: &str) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(d.path().join("nodes.csv"), nodes).unwrap();
    if let Some(r) = rssi {
        std::fs::write(d.path().join("rssi.csv"), r).unwrap();
    }
    std::fs::write(d.path().join("truth.csv"), truth).unwrap();
    d
}

/// Run `swarmloc <sub> DIR`, expect failure with exactly one error line containing `want`.
fn fails_with(sub: &str, dir: &Path, want: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc")).arg(sub).arg(dir).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{sub} succeeded on a bad trace; stderr: {stderr}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(errors.len(), 1, "expected one error line, got: {stderr}");
    for w in want {
        assert!(errors[0].contains(w), "error {:?} does not contain {w:?}", errors[0]);
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
}

fn replace_line(text: &str, line: usize, new: &str) -> String {
    let mut l: Vec<&str> = text.lines().collect();
    l[line - 1] = new;
    l.join("\n") + "\n"
}

#[test]
fn the_good_base_trace_is_accepted() {
    // The broken variants below differ from this one in a single place.
    let d = trace_dir(NODES, Some(RSSI), TRUTH);
    let out =
        Command::new(env!("CARGO_BIN_EXE_swarmloc")).arg("evaluate").arg(d.path()).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn missing_file() {
    let d = trace_dir(NODES, None, TRUTH);
    for sub in ["evaluate", "calibrate", "allan"] {
        fails_with(sub, d.path(), &["rssi.csv"]);
    }
}

#[test]
fn a_folder_that_does_not_exist_or_is_a_file() {
    let d = tempfile::tempdir().unwrap();
    fails_with("evaluate", &d.path().join("nope"), &["nope: trace folder does not exist"]);
    let file = d.path().join("f.csv");
    std::fs::write(&file, "x\n").unwrap();
    fails_with("calibrate", &file, &["f.csv: is not a folder"]);
}

#[test]
fn missing_or_empty_truth_says_which_and_why_it_is_needed() {
    let d = trace_dir(NODES, Some(RSSI), TRUTH);
    std::fs::remove_file(d.path().join("truth.csv")).unwrap();
    fails_with(
        "evaluate",
        d.path(),
        &["truth.csv: is missing: evaluate scores every method against the true positions"],
    );
    fails_with("calibrate", d.path(), &["truth.csv: is missing: calibration needs the true distances"]);
    std::fs::write(d.path().join("truth.csv"), "t,uav,x,y,z\n").unwrap();
    fails_with("evaluate", d.path(), &["truth.csv: empty file: no data rows"]);
}

#[test]
fn missing_column() {
    let d = trace_dir(NODES, Some(&replace_line(RSSI, 1, "t,uav,node,rss")), TRUTH);
    fails_with("evaluate", d.path(), &["rssi.csv:1", "rssi_dbm"]);
}

#[test]
fn bad_number() {
    let d = trace_dir(NODES, Some(&replace_line(RSSI, 3, "0.1,u1,b,-6x1")), TRUTH);
    fails_with("evaluate", d.path(), &["rssi.csv:3:4"]);
    fails_with("calibrate", d.path(), &["rssi.csv:3:4"]);
}

#[test]
fn nan() {
    let d = trace_dir(NODES, Some(&replace_line(RSSI, 3, "0.1,u1,b,NaN")), TRUTH);
    fails_with("evaluate", d.path(), &["rssi.csv:3:4"]);
    let d = trace_dir(NODES, Some(RSSI), &replace_line(TRUTH, 2, "0.0,u1,1,NaN,1"));
    fails_with("evaluate", d.path(), &["truth.csv:2:4"]);
}

#[test]
fn unknown_node() {
    let d = trace_dir(NODES, Some(&replace_line(RSSI, 3, "0.1,u1,zz,-61")), TRUTH);
    fails_with("evaluate", d.path(), &["rssi.csv:3:3"]);
}

#[test]
fn unknown_uav() {
    let d = trace_dir(NODES, Some(RSSI), &replace_line(TRUTH, 3, "0.5,ghost,1,1,1"));
    fails_with("evaluate", d.path(), &["truth.csv:3:2"]);
}

#[test]
fn unsorted_link_times() {
    let d = trace_dir(NODES, Some(&replace_line(RSSI, 5, "-0.1,u1,a,-60")), TRUTH);
    fails_with("evaluate", d.path(), &["rssi.csv:5:1"]);
}

#[test]
fn empty_file() {
    let d = trace_dir(NODES, Some(""), TRUTH);
    fails_with("evaluate", d.path(), &["rssi.csv"]);
    let d = trace_dir("", Some(RSSI), TRUTH);
    fails_with("evaluate", d.path(), &["nodes.csv"]);
}

#[test]
fn bad_nodes_file_for_evaluate() {
    let d = trace_dir(NODES, Some(RSSI), TRUTH);
    let bad = d.path().join("cal.csv");
    std::fs::write(&bad, "node,x,y,z,p0_dbm,gamma\na,0,0,0,-40,2\nb,10,0,0,oops,2\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args(["evaluate".as_ref(), d.path().as_os_str(), "--nodes".as_ref(), bad.as_os_str()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("cal.csv:3:5 (p0_dbm)"), "{stderr}");
}
