//! `swarmloc export --db FILE OUT_DIR [--from T] [--to T]`: the raw data a server stored, written
//! as a trace folder (`docs/TRACE_FORMAT.md`): `nodes.csv` (with calibration), `node_track.csv`,
//! `rssi.csv`, `imu.csv`, plus a `trace.json` naming the source. There is no `truth.csv`: the
//! server never receives truth. Rows are written in the order the engine applied them (time,
//! then commit order), so `evaluate` on the folder replays exactly what the live server saw.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;

use crate::storage::Store;
use crate::trace::{ImuRow, PosRow, RssiRow, Trace};

/// Options of `swarmloc export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The server's database: its SQLite file or its PostgreSQL URL (`postgres://...`).
    #[arg(long, env = "SWARMLOC_EXPORT_DB", default_value = "./swarmloc.db", value_name = "FILE|URL")]
    pub db: crate::storage::DbLocation,
    /// Folder to write the trace into (created if missing).
    pub out_dir: PathBuf,
    /// Earliest time to export (Unix s); default: everything retained.
    #[arg(long, env = "SWARMLOC_EXPORT_FROM")]
    pub from: Option<f64>,
    /// Latest time to export (Unix s); default: up to the newest row.
    #[arg(long, env = "SWARMLOC_EXPORT_TO")]
    pub to: Option<f64>,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    if let Some(path) = args.db.sqlite_path()
        && !path.exists()
    {
        bail!("database {} does not exist", path.display());
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let trace = rt.block_on(load(&args))?;
    crate::trace::write(&args.out_dir, &trace).with_context(|| format!("writing {}", args.out_dir.display()))?;
    eprintln!(
        "exported {} reports, {} IMU samples, {} node positions of {} UAVs and {} nodes to {}",
        trace.rssi.len(),
        trace.imu.len(),
        trace.node_track.len(),
        trace.uavs.len(),
        trace.nodes.len(),
        args.out_dir.display()
    );
    Ok(())
}

/// The trace of `args`' time range, read from the database.
pub async fn load(args: &ExportArgs) -> anyhow::Result<Trace> {
    let from = args.from.unwrap_or(f64::NEG_INFINITY);
    let to = args.to.unwrap_or(f64::INFINITY);
    if from.is_nan() || to.is_nan() || from > to {
        bail!("--from must be a time before --to");
    }
    // Read-only: nothing is written, so a file the user may only read is exported too.
    let store = Store::open_read_only_at(&args.db).await.with_context(|| format!("opening database {}", args.db))?;
    let nodes: Vec<_> = store.nodes().await?.iter().map(|n| n.spec()).collect();
    let raw = store.raw_rows(from, to).await?;
    store.close().await;

    let node_ix: HashMap<&str, u32> = nodes.iter().enumerate().map(|(i, n)| (n.node.as_str(), i as u32)).collect();
    let mut uavs: Vec<String> = Vec::new();
    let mut uav_ix: HashMap<String, u32> = HashMap::new();
    let mut intern = |name: &str| -> u32 {
        if let Some(&i) = uav_ix.get(name) {
            return i;
        }
        let i = uavs.len() as u32;
        uavs.push(name.to_owned());
        uav_ix.insert(name.to_owned(), i);
        i
    };
    let node = |name: &str| node_ix.get(name).copied().with_context(|| format!("row names unknown node {name:?}"));
    let mut rssi = Vec::with_capacity(raw.rssi.len());
    for r in &raw.rssi {
        rssi.push(RssiRow { t: r.t, uav: intern(&r.uav), node: node(&r.node)?, rssi_dbm: r.rssi_dbm });
    }
    let mut imu = Vec::with_capacity(raw.imu.len());
    for s in &raw.imu {
        imu.push(ImuRow { t: s.t, uav: intern(&s.uav), vel: [s.vx, s.vy, s.vz], alt: s.alt });
    }
    let mut node_track = Vec::with_capacity(raw.node_positions.len());
    for p in &raw.node_positions {
        node_track.push(PosRow { t: p.t, id: node(&p.node)?, pos: [p.x, p.y, p.z] });
    }
    let mut gps = Vec::with_capacity(raw.gps.len());
    for g in &raw.gps {
        gps.push(PosRow { t: g.t, id: intern(&g.uav), pos: [g.x, g.y, g.z] });
    }
    let meta = serde_json::json!({
        "source": "swarmloc export",
        "database": args.db.to_string(),
        "from": args.from,
        "to": args.to,
    });
    Ok(Trace { dir: PathBuf::new(), nodes, uavs, node_track, rssi, imu, truth: Vec::new(), gps, meta })
}
