//! `export` of an ingested flight gives a loadable trace, and replaying it with `evaluate`'s
//! replay (same method, parameters and fix rate) reproduces the fixes the live server stored.

mod server_support;

use server_support::*;
use swarmloc::cli::export::{ExportArgs, load};
use swarmloc::engine::EngineConfig;
use swarmloc::eval::{Recorder, input_stream, replay};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_replays_to_the_live_fixes() {
    let s = TestServer::start(|_| {}).await;
    let tr = flight(2, 30.0, 11);
    declare_nodes(&s, &tr).await;
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{b}");
    }
    let db = s.db.clone();
    // Graceful stop: the window is flushed and the last fixes stored.
    let dir = s.stop().await;
    assert_eq!(db_scalar(&db, "SELECT COUNT(*) FROM rssi").await, tr.rssi.len() as i64);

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
    let stream = input_stream(&back, 0.0).unwrap();
    let mut rec = Recorder::default();
    replay(
        &back,
        &stream,
        &EngineConfig::default(),
        &swarmloc::engine::schedule::ScheduleConfig::default(),
        &mut rec,
        &|_| {},
    )
    .unwrap();
    let mut replayed: Vec<(String, f64, [f64; 3])> = rec
        .fixes
        .iter()
        .filter_map(|(t, u, r)| {
            r.as_ref().ok().map(|f| (back.uavs[*u as usize].clone(), *t, [f.pos.x, f.pos.y, f.pos.z]))
        })
        .collect();
    replayed.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));

    use sqlx::ConnectOptions;
    let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(&db).read_only(true).connect().await.unwrap();
    let live: Vec<(String, f64, f64, f64, f64)> = sqlx::query_as(
        "SELECT u.name, f.t, f.x, f.y, f.z FROM fixes f JOIN uavs u ON u.id = f.uav_id ORDER BY u.name, f.t",
    )
    .fetch_all(&mut c)
    .await
    .unwrap();
    assert!(live.len() > 2 * 20 * 10, "live fixes stored: {}", live.len());
    assert_eq!(live.len(), replayed.len(), "same number of fixes live and in the replay");
    for (l, r) in live.iter().zip(&replayed) {
        assert_eq!(l.0, r.0);
        assert_eq!(l.1, r.1, "same fix times");
        assert_eq!([l.2, l.3, l.4], r.2, "same position at {} for {}", l.1, l.0);
    }
}
