//! `swarmloc simulate` as a user runs it: the built binary writes a loadable trace, flags
//! override the preset, and invalid settings exit non-zero with a message.

use std::path::Path;
use std::process::{Command, Output};

use swarmloc::trace;

fn simulate(out: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .arg("simulate")
        .arg(out)
        .args(args)
        .env_remove("SWARMLOC_CONFIG")
        .output()
        .unwrap()
}

#[test]
fn paper_preset_writes_a_loadable_trace() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("paper");
    let o = simulate(&out, &["--preset", "paper", "--duration", "20", "--seed", "3"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "one summary line: {stderr}");
    assert!(stderr.starts_with("simulate: wrote"), "{stderr}");
    let t = trace::load(&out).unwrap();
    assert_eq!((t.uavs.len(), t.nodes.len()), (1, 4));
    assert!(t.node_track.is_empty());
    assert!(t.imu.iter().all(|r| r.alt.is_some()));
    assert!(t.rssi.len() > 700 && t.rssi.len() <= 800, "{} reports", t.rssi.len());
    assert_eq!(t.meta["config"]["seed"], 3);

    // Same seed, same files.
    let again = dir.path().join("again");
    assert!(simulate(&again, &["--preset", "paper", "--duration", "20", "--seed", "3"]).status.success());
    for f in ["nodes.csv", "rssi.csv", "imu.csv", "truth.csv", "trace.json"] {
        assert_eq!(std::fs::read(out.join(f)).unwrap(), std::fs::read(again.join(f)).unwrap(), "{f}");
    }
}

#[test]
fn flags_override_the_preset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("swarm");
    let args = [
        "--preset",
        "paper",
        "--uavs",
        "3",
        "--nodes",
        "5",
        "--moving-node",
        "--duration",
        "15",
        "--rate",
        "5",
        "--sigma-phi-db",
        "4",
        "--tau-s",
        "7",
        "--sigma-v-db",
        "1.5",
        "--no-baro",
        "--uncalibrated",
    ];
    let o = simulate(&out, &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = trace::load(&out).unwrap();
    assert_eq!((t.uavs.len(), t.nodes.len()), (3, 5));
    assert!(!t.node_track.is_empty() && t.nodes[4].pos.is_none());
    assert!(t.imu.iter().all(|r| r.alt.is_none()));
    assert!(t.nodes.iter().all(|n| n.p0_dbm.is_none() && n.gamma.is_none()));
    let c = &t.meta["config"];
    assert_eq!(
        (c["sigma_phi_db"].as_f64(), c["tau_s"].as_f64(), c["sigma_v_db"].as_f64()),
        (Some(4.0), Some(7.0), Some(1.5))
    );
    assert_eq!(c["rate_hz"].as_f64(), Some(5.0));

    let no_imu = dir.path().join("no-imu");
    assert!(simulate(&no_imu, &["--duration", "5", "--no-imu", "--no-moving-node"]).status.success());
    assert!(!no_imu.join("imu.csv").exists() && !no_imu.join("node_track.csv").exists());
    trace::load(&no_imu).unwrap();
}

#[test]
fn invalid_settings_exit_non_zero() {
    let dir = tempfile::tempdir().unwrap();
    let o = simulate(&dir.path().join("x"), &["--tau-s", "0"]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("`tau_s`"), "{stderr}");
    assert!(!dir.path().join("x").exists(), "nothing is written for an invalid setting");
}
