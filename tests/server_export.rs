//! `export` of an ingested flight gives a loadable trace, and replaying it with `evaluate`'s
//! replay (same method, parameters and fix rate) reproduces the fixes the live server stored —
//! from SQLite, and from PostgreSQL (a real server started by the test, see
//! `server_support::postgres`).

mod server_support;

use server_support::*;
use swarmloc::cli::export::{ExportArgs, load};
use swarmloc::engine::schedule::FixTimes;
use swarmloc::storage::DbLocation;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_replays_to_the_live_fixes() {
    export_replays(None, FixTimes::Grid).await;
}

/// The same from PostgreSQL.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_from_postgres_replays_to_the_live_fixes() {
    let Some(pg) = server_support::postgres::Postgres::start("export_from_postgres_replays_to_the_live_fixes") else {
        return;
    };
    let url = pg.create_db("export").await;
    export_replays(Some(&url), FixTimes::Grid).await;
}

/// The same with a fix at each UAV's broadcasts (`--fix-times broadcast`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_replays_to_the_live_broadcast_fixes() {
    export_replays(None, FixTimes::Broadcast).await;
}

/// Ingest a flight into a server on `pg` (a PostgreSQL URL; `None`: a SQLite file), export it,
/// replay the export, and compare with the fixes the server stored.
async fn export_replays(pg: Option<&str>, fix_times: FixTimes) {
    let s = TestServer::start_on(pg, |c| c.schedule.fix_times = fix_times).await;
    let tr = flight(2, 30.0, 11);
    declare_nodes(&s, &tr).await;
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{b}");
    }
    let db: DbLocation = match pg {
        Some(url) => DbLocation::Postgres(url.to_owned()),
        None => s.db.clone().into(),
    };
    // Graceful stop: the window is flushed and the last fixes stored.
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64);
    let dir = s.stop().await;

    let out = dir.path().join("exported");
    let args = ExportArgs { db: db.clone(), out_dir: out.clone(), from: None, to: None };
    let exported = load(&args).await.unwrap();
    swarmloc::trace::write(&out, &exported).unwrap();
    let back = swarmloc::trace::load(&out).unwrap();
    assert_eq!(back.rssi.len(), tr.rssi.len());
    assert_eq!(back.imu.len(), tr.imu.len());
    assert_eq!(back.node_track.len(), tr.node_track.len());
    assert_eq!(back.nodes, tr.nodes, "nodes.csv keeps positions and calibration");

    // The replay of the exported trace, as `swarmloc evaluate --methods tight` runs it.
    let replayed = replayed_fixes(&back, fix_times);
    let live = stored_fixes(&db).await;
    assert!(live.len() > 2 * 20 * 10, "live fixes stored: {}", live.len());
    assert_eq!(live.len(), replayed.len(), "same number of fixes live and in the replay");
    // The flight's broadcasts are shifted off the 10 Hz grid: with broadcast fixes, most fix
    // times are not grid times.
    let on_grid = live.iter().filter(|l| ((l.1 * 10.0) - (l.1 * 10.0).round()).abs() < 1e-6).count();
    match fix_times {
        FixTimes::Grid => assert_eq!(on_grid, live.len()),
        FixTimes::Broadcast => assert!(on_grid * 4 < live.len(), "{on_grid} of {} on the grid", live.len()),
    }
    for (l, r) in live.iter().zip(&replayed) {
        assert_eq!(l.0, r.0);
        assert_eq!(l.1, r.1, "same fix times");
        assert_eq!([l.2, l.3, l.4], r.2, "same position at {} for {}", l.1, l.0);
    }
}

/// `export` of a database the user may only read (issue 9): the file read-only, in a folder
/// that may or may not be writable. As root (where modes do not bind) the export runs as user
/// nobody through `setpriv`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_reads_a_read_only_database() {
    use std::os::unix::fs::PermissionsExt;
    let s = TestServer::start(|_| {}).await;
    let (st, b) = s.put_node("gs-a", &serde_json::json!({"x": 0, "y": 0, "z": 0})).await;
    assert_eq!(st, 200, "{b}");
    let t = now() - 1.0;
    let reports: Vec<_> = (0..5)
        .map(|k| serde_json::json!({"t": t + 0.1 * f64::from(k), "uav": "u1", "node": "gs-a", "rssi_dbm": -60}))
        .collect();
    let (st, b) = s.post("/api/v1/reports", &serde_json::json!({"reports": reports})).await;
    assert_eq!(st, 200, "{b}");
    let dir = s.stop().await;
    let root = std::fs::read_to_string("/proc/self/status")
        .unwrap()
        .lines()
        .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"));
    for writable_folder in [true, false] {
        let folder = dir.path().join(format!("ro-{writable_folder}"));
        std::fs::create_dir(&folder).unwrap();
        let db = folder.join("copy.db");
        std::fs::copy(dir.path().join("test.db"), &db).unwrap();
        std::fs::set_permissions(&db, std::fs::Permissions::from_mode(0o444)).unwrap();
        let mode = if writable_folder { 0o777 } else { 0o555 };
        std::fs::set_permissions(&folder, std::fs::Permissions::from_mode(mode)).unwrap();
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
        let out = std::env::temp_dir().join(format!("swarmloc-ro-export-{}-{writable_folder}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir(&out).unwrap();
        std::fs::set_permissions(&out, std::fs::Permissions::from_mode(0o777)).unwrap();
        let mut cmd = if root {
            let mut c = std::process::Command::new("setpriv");
            c.args(["--reuid", "65534", "--regid", "65534", "--clear-groups", env!("CARGO_BIN_EXE_swarmloc")]);
            c
        } else {
            std::process::Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        };
        let o = cmd.arg("export").arg("--db").arg(&db).arg(&out).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "export of a read-only database (folder writable: {writable_folder}): {err}");
        let back = swarmloc::trace::load(&out).unwrap();
        assert_eq!(back.rssi.len(), 5);
        assert_eq!(std::fs::metadata(&db).unwrap().permissions().mode() & 0o777, 0o444);
        std::fs::set_permissions(&folder, std::fs::Permissions::from_mode(0o755)).unwrap();
        std::fs::remove_dir_all(&out).unwrap();
    }
}
