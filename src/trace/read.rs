//! Reading trace folders (`docs/TRACE_FORMAT.md`) into a [`Trace`] with interned ids.
//!
//! Checks, each an error naming the file, the line and the column: required files (`nodes.csv`,
//! `rssi.csv`) and columns present; every number finite; no empty file; no duplicate node; no
//! unknown node id (in `rssi.csv`, `node_track.csv`) or UAV id (in `imu.csv`, `truth.csv`: a UAV
//! must appear in `rssi.csv`); times non-decreasing within a link of `rssi.csv` (rows need not be
//! sorted across links), within a node of `node_track.csv` and within a UAV of `imu.csv` and
//! `truth.csv`; every moving node (empty `x,y,z`) has `node_track.csv` rows and no fixed node
//! has any. Unknown files and columns are ignored. `p0_dbm` and `gamma` are optional columns.

use std::collections::HashMap;
use std::hash::{BuildHasher, Hasher, RandomState};
use std::path::Path;

use thiserror::Error;

use super::csv::{CsvFile, Row, Table};
use super::{ImuRow, PosRow, RssiRow, Trace};
use crate::model::{NodeSpec, Origin};

/// A trace that cannot be read or written: always names the file, and the line and column
/// (1-based index and header name) where there is one.
#[derive(Debug, Error)]
pub enum TraceError {
    #[error("{file}: {problem}")]
    File { file: String, problem: String },
    #[error("{file}:{line}: {problem}")]
    Line { file: String, line: u64, problem: String },
    #[error("{file}:{line}:{col} ({column}): {problem}")]
    At { file: String, line: u64, col: usize, column: String, problem: String },
    #[error("{file}: {source}")]
    Io { file: String, source: std::io::Error },
}

impl TraceError {
    /// The file the error is about.
    pub fn file(&self) -> &str {
        match self {
            TraceError::File { file, .. }
            | TraceError::Line { file, .. }
            | TraceError::At { file, .. }
            | TraceError::Io { file, .. } => file,
        }
    }
}

/// Ids seen so far, interned in order of first appearance.
///
/// Each id is keyed by its length and first 8 bytes, which for ids of up to 8 bytes is the id
/// itself (no string comparison needed). A one-entry cache catches runs of one id; up to
/// `LINEAR_MAX` ids a linear scan of keys beats hashing.
struct Interner<'a> {
    ids: Vec<(Key, &'a str)>,
    map: HashMap<&'a str, u32, IdHashBuilder>,
    last: Option<(Key, &'a str, u32)>,
}

type Key = (u64, usize);

const LINEAR_MAX: usize = 16;

#[inline]
fn key(id: &str) -> Key {
    let b = id.as_bytes();
    let mut head = [0u8; 8];
    let n = b.len().min(8);
    head[..n].copy_from_slice(&b[..n]);
    (u64::from_le_bytes(head), b.len())
}

#[inline]
fn same(k: Key, s: &str, kid: Key, id: &str) -> bool {
    k == kid && (kid.1 <= 8 || s == id)
}

impl<'a> Interner<'a> {
    fn new() -> Self {
        Self { ids: Vec::new(), map: HashMap::with_hasher(IdHashBuilder::new()), last: None }
    }

    #[inline]
    fn get(&mut self, id: &str) -> Option<u32> {
        let kid = key(id);
        if let Some((k, s, ix)) = self.last
            && same(k, s, kid, id)
        {
            return Some(ix);
        }
        let ix = if self.ids.len() <= LINEAR_MAX {
            self.ids.iter().position(|&(k, s)| same(k, s, kid, id))? as u32
        } else {
            *self.map.get(id)?
        };
        let (k, s) = self.ids[ix as usize];
        self.last = Some((k, s, ix));
        Some(ix)
    }

    fn insert(&mut self, id: &'a str) -> u32 {
        let ix = self.ids.len() as u32;
        self.ids.push((key(id), id));
        self.map.insert(id, ix);
        ix
    }
}

/// Hashing of ids for [`Interner`]: 8 bytes per multiply and a final avalanche (murmur3's
/// `fmix64`), from a per-process random seed (no fixed collision set to aim a file at). About 5×
/// cheaper than SipHash on short ids; interning order does not depend on it.
#[derive(Clone)]
struct IdHashBuilder(u64);

impl IdHashBuilder {
    fn new() -> Self {
        Self(RandomState::new().hash_one(0x5a17_10c0u64))
    }
}

impl BuildHasher for IdHashBuilder {
    type Hasher = IdHasher;
    fn build_hasher(&self) -> IdHasher {
        IdHasher(self.0)
    }
}

struct IdHasher(u64);

const HASH_K: u64 = 0x9e37_79b9_7f4a_7c15;

impl Hasher for IdHasher {
    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.0 = (self.0 ^ u64::from_le_bytes(b)).wrapping_mul(HASH_K).rotate_left(31);
        }
    }

    #[inline]
    fn write_u8(&mut self, i: u8) {
        self.0 = (self.0 ^ u64::from(i)).wrapping_mul(HASH_K).rotate_left(31);
    }

    #[inline]
    fn finish(&self) -> u64 {
        let mut h = self.0;
        h ^= h >> 33;
        h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
        h ^= h >> 33;
        h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        h ^ (h >> 33)
    }
}

/// Last time and line seen per key, for the "times must not decrease" checks.
struct LastSeen(Vec<(f64, u64)>);

impl LastSeen {
    #[inline]
    fn check(&mut self, key: usize, t: f64, row: &Row<'_, '_>, t_col: usize, what: &str) -> Result<(), TraceError> {
        if key >= self.0.len() {
            self.0.resize(key + 1, (f64::NEG_INFINITY, 0));
        }
        let (last_t, last_line) = self.0[key];
        if t < last_t {
            return Err(
                row.err(t_col, format!("time {t} is before time {last_t} on line {last_line} of the same {what}"))
            );
        }
        self.0[key] = (t, row.line);
        Ok(())
    }
}

/// Read the trace folder `dir`.
pub fn load(dir: &Path) -> Result<Trace, TraceError> {
    if !dir.is_dir() {
        let problem = if dir.exists() {
            "is not a folder: a trace is a folder holding nodes.csv, rssi.csv and the optional CSVs (docs/TRACE_FORMAT.md)"
        } else {
            "trace folder does not exist"
        };
        return Err(TraceError::File { file: dir.display().to_string(), problem: problem.into() });
    }
    let nodes_file = CsvFile::open(dir, "nodes.csv", true)?.ok_or_else(|| missing(dir, "nodes.csv"))?;
    let rssi_file = CsvFile::open(dir, "rssi.csv", true)?.ok_or_else(|| missing(dir, "rssi.csv"))?;

    let meta = read_meta(dir)?;
    let origin = meta_origin(dir, &meta)?;
    let (nodes, node_lines) = read_nodes(&nodes_file.table()?, origin.as_ref())?;
    let mut node_ix: Interner<'_> = Interner::new();
    for n in &nodes {
        node_ix.insert(&n.node);
    }

    let mut uav_ix = Interner::new();
    let rssi_table = rssi_file.table()?;
    let rssi = read_rssi(&rssi_table, &mut node_ix, &mut uav_ix, nodes.len())?;
    let uavs: Vec<String> = uav_ix.ids.iter().map(|(_, s)| (*s).to_string()).collect();

    let track_file = CsvFile::open(dir, "node_track.csv", false)?;
    let node_track = match &track_file {
        Some(f) => read_track(&f.table()?, &mut node_ix, &nodes)?,
        None => Vec::new(),
    };
    let mut tracked = vec![false; nodes.len()];
    for r in &node_track {
        tracked[r.id as usize] = true;
    }
    for (i, n) in nodes.iter().enumerate() {
        if n.pos.is_none() && !tracked[i] {
            let why =
                if track_file.is_some() { "node_track.csv has no rows for it" } else { "there is no node_track.csv" };
            return Err(TraceError::At {
                file: nodes_file.file.clone(),
                line: node_lines[i],
                col: 2,
                column: "x".into(),
                problem: format!("node {:?} has no position (a moving node), but {why}", n.node),
            });
        }
    }

    let imu = match CsvFile::open(dir, "imu.csv", false)? {
        Some(f) => read_imu(&f.table()?, &mut uav_ix)?,
        None => Vec::new(),
    };
    let truth = match CsvFile::open(dir, "truth.csv", false)? {
        Some(f) => read_truth(&f.table()?, &mut uav_ix)?,
        None => Vec::new(),
    };
    let gps = match CsvFile::open(dir, "gps.csv", false)? {
        Some(f) => read_truth(&f.table()?, &mut uav_ix)?,
        None => Vec::new(),
    };

    Ok(Trace { dir: dir.to_path_buf(), nodes, uavs, node_track, rssi, imu, truth, gps, meta })
}

fn missing(dir: &Path, name: &str) -> TraceError {
    TraceError::File { file: dir.join(name).display().to_string(), problem: "required file is missing".into() }
}

/// `trace.json`'s `origin` (`{"lat", "lon", "alt"}`), if it has one.
fn meta_origin(dir: &Path, meta: &serde_json::Value) -> Result<Option<Origin>, TraceError> {
    let Some(o) = meta.get("origin").filter(|o| !o.is_null()) else { return Ok(None) };
    let file = dir.join("trace.json").display().to_string();
    let origin: Origin = serde_json::from_value(o.clone()).map_err(|e| TraceError::File {
        file: file.clone(),
        problem: format!("origin must be {{\"lat\": .., \"lon\": .., \"alt\": ..}} (degrees, ellipsoidal metres): {e}"),
    })?;
    crate::estimation::geodesy::check_wgs84(origin.lat, origin.lon, origin.alt)
        .map_err(|(field, problem)| TraceError::File { file, problem: format!("origin.{field}: {problem}") })?;
    Ok(Some(origin))
}

/// `nodes.csv`: `node` and `x,y,z` (ENU metres) or, with an origin in `trace.json`, `lat,lon,alt`
/// (WGS84 degrees and ellipsoidal metres); a row gives one of the two, or neither (moving node).
fn read_nodes(t: &Table<'_>, origin: Option<&Origin>) -> Result<(Vec<NodeSpec>, Vec<u64>), TraceError> {
    let c_node = t.require("node")?;
    let geo_cols = [t.col("lat"), t.col("lon"), t.col("alt")];
    let has_geo = geo_cols.iter().any(Option::is_some);
    let xyz_cols = [t.col("x"), t.col("y"), t.col("z")];
    let (c_x, c_y, c_z) = match xyz_cols {
        [Some(x), Some(y), Some(z)] => (x, y, z),
        _ if has_geo && xyz_cols.iter().all(Option::is_none) => (c_node, c_node, c_node),
        _ => (t.require("x")?, t.require("y")?, t.require("z")?),
    };
    let has_xyz = xyz_cols.iter().all(Option::is_some);
    if has_geo {
        for (name, c) in ["lat", "lon", "alt"].into_iter().zip(geo_cols) {
            if c.is_none() {
                t.require(name)?;
            }
        }
    }
    let (c_p0, c_gamma) = (t.col("p0_dbm"), t.col("gamma"));
    let mut nodes: Vec<NodeSpec> = Vec::new();
    let mut lines = Vec::new();
    let mut seen: HashMap<String, u64> = HashMap::new();
    t.for_each_row(|r| {
        let node = r.id(c_node)?;
        if let Some(first) = seen.get(node) {
            return Err(r.err(c_node, format!("duplicate node {node:?} (first declared on line {first})")));
        }
        let xyz = if has_xyz { [r.opt_num(c_x)?, r.opt_num(c_y)?, r.opt_num(c_z)?] } else { [None; 3] };
        let mut pos = match xyz {
            [Some(x), Some(y), Some(z)] => Some([x, y, z]),
            [None, None, None] => None,
            _ => {
                let empty = [c_x, c_y, c_z][xyz.iter().position(Option::is_none).unwrap_or(0)];
                return Err(r.err(empty, "x, y and z must all be given (a fixed node) or all be empty (a moving node)"));
            }
        };
        if let [Some(c_lat), Some(c_lon), Some(c_alt)] = geo_cols {
            let geo = [r.opt_num(c_lat)?, r.opt_num(c_lon)?, r.opt_num(c_alt)?];
            match geo {
                [None, None, None] => {}
                _ if pos.is_some() => {
                    return Err(r.err(c_lat, "give either x, y, z (ENU metres) or lat, lon, alt (WGS84), not both"));
                }
                [Some(lat), Some(lon), Some(alt)] => {
                    let Some(o) = origin else {
                        return Err(r.err(
                            c_lat,
                            "a position in latitude and longitude needs the trace's WGS84 origin \
                             (trace.json {\"origin\": {\"lat\", \"lon\", \"alt\"}}); give x, y, z in ENU metres otherwise",
                        ));
                    };
                    crate::estimation::geodesy::check_wgs84(lat, lon, alt).map_err(|(field, problem)| {
                        r.err(if field == "lat" { c_lat } else if field == "lon" { c_lon } else { c_alt }, problem)
                    })?;
                    pos = Some(crate::estimation::geodesy::wgs84_to_enu(o, lat, lon, alt));
                }
                _ => {
                    let empty = [c_lat, c_lon, c_alt][geo.iter().position(Option::is_none).unwrap_or(0)];
                    return Err(r.err(empty, "lat, lon and alt must all be given (a fixed node) or all be empty"));
                }
            }
        }
        let p0_dbm = r.opt_col_num(c_p0)?;
        let gamma = r.opt_col_num(c_gamma)?;
        let spec = NodeSpec { node: node.to_string(), pos, p0_dbm, gamma };
        if let Some(p) = spec.problems().into_iter().next() {
            let col = match p.field {
                "x" => c_x,
                "y" => c_y,
                "z" => c_z,
                "p0_dbm" => c_p0.unwrap_or(c_node),
                "gamma" => c_gamma.unwrap_or(c_node),
                _ => c_node,
            };
            return Err(r.err(col, format!("{} {}", p.field, p.problem)));
        }
        seen.insert(node.to_string(), r.line);
        lines.push(r.line);
        nodes.push(spec);
        Ok(())
    })?;
    Ok((nodes, lines))
}

fn read_rssi<'a>(
    t: &Table<'a>,
    node_ix: &mut Interner<'_>,
    uav_ix: &mut Interner<'a>,
    n_nodes: usize,
) -> Result<Vec<RssiRow>, TraceError> {
    let (c_t, c_uav, c_node, c_rssi) = (t.require("t")?, t.require("uav")?, t.require("node")?, t.require("rssi_dbm")?);
    let mut rows = Vec::with_capacity(t.row_estimate(16));
    let mut last = LastSeen(Vec::new());
    t.for_each_row(|r| {
        let time = r.num(c_t)?;
        let uav_id = r.id(c_uav)?;
        let uav = match uav_ix.get(uav_id) {
            Some(u) => u,
            None => {
                // The one id rule, checked once per UAV (nodes are checked in nodes.csv).
                crate::model::check_id(uav_id).map_err(|p| r.err(c_uav, format!("UAV id {uav_id:?} {p}")))?;
                uav_ix.insert(uav_id)
            }
        };
        let node_id = r.id(c_node)?;
        let node = node_ix
            .get(node_id)
            .ok_or_else(|| r.err(c_node, format!("unknown node {node_id:?} (not in nodes.csv)")))?;
        let rssi_dbm = r.num(c_rssi)?;
        last.check(uav as usize * n_nodes + node as usize, time, r, c_t, "link (uav, node)")?;
        rows.push(RssiRow { t: time, uav, node, rssi_dbm });
        Ok(())
    })?;
    Ok(rows)
}

fn known_uav(r: &Row<'_, '_>, col: usize, uav_ix: &mut Interner<'_>) -> Result<u32, TraceError> {
    let id = r.id(col)?;
    uav_ix.get(id).ok_or_else(|| r.err(col, format!("unknown UAV {id:?} (never heard in rssi.csv)")))
}

fn read_track(t: &Table<'_>, node_ix: &mut Interner<'_>, nodes: &[NodeSpec]) -> Result<Vec<PosRow>, TraceError> {
    let (c_t, c_node) = (t.require("t")?, t.require("node")?);
    let (c_x, c_y, c_z) = (t.require("x")?, t.require("y")?, t.require("z")?);
    let mut rows = Vec::with_capacity(t.row_estimate(16));
    let mut last = LastSeen(Vec::new());
    t.for_each_row(|r| {
        let time = r.num(c_t)?;
        let id = r.id(c_node)?;
        let node = node_ix.get(id).ok_or_else(|| r.err(c_node, format!("unknown node {id:?} (not in nodes.csv)")))?;
        if nodes[node as usize].pos.is_some() {
            return Err(r.err(
                c_node,
                format!("node {id:?} has a fixed position in nodes.csv; only moving nodes have a track"),
            ));
        }
        let pos = [r.num(c_x)?, r.num(c_y)?, r.num(c_z)?];
        last.check(node as usize, time, r, c_t, "node")?;
        rows.push(PosRow { t: time, id: node, pos });
        Ok(())
    })?;
    Ok(rows)
}

fn read_imu(t: &Table<'_>, uav_ix: &mut Interner<'_>) -> Result<Vec<ImuRow>, TraceError> {
    let (c_t, c_uav) = (t.require("t")?, t.require("uav")?);
    let (c_vx, c_vy, c_vz) = (t.require("vx")?, t.require("vy")?, t.require("vz")?);
    let c_alt = t.col("alt");
    let mut rows = Vec::with_capacity(t.row_estimate(16));
    let mut last = LastSeen(Vec::new());
    t.for_each_row(|r| {
        let time = r.num(c_t)?;
        let uav = known_uav(r, c_uav, uav_ix)?;
        let vel = [r.num(c_vx)?, r.num(c_vy)?, r.num(c_vz)?];
        let alt = r.opt_col_num(c_alt)?;
        last.check(uav as usize, time, r, c_t, "UAV")?;
        rows.push(ImuRow { t: time, uav, vel, alt });
        Ok(())
    })?;
    Ok(rows)
}

fn read_truth(t: &Table<'_>, uav_ix: &mut Interner<'_>) -> Result<Vec<PosRow>, TraceError> {
    let (c_t, c_uav) = (t.require("t")?, t.require("uav")?);
    let (c_x, c_y, c_z) = (t.require("x")?, t.require("y")?, t.require("z")?);
    let mut rows = Vec::with_capacity(t.row_estimate(16));
    let mut last = LastSeen(Vec::new());
    t.for_each_row(|r| {
        let time = r.num(c_t)?;
        let uav = known_uav(r, c_uav, uav_ix)?;
        let pos = [r.num(c_x)?, r.num(c_y)?, r.num(c_z)?];
        last.check(uav as usize, time, r, c_t, "UAV")?;
        rows.push(PosRow { t: time, id: uav, pos });
        Ok(())
    })?;
    Ok(rows)
}

fn read_meta(dir: &Path) -> Result<serde_json::Value, TraceError> {
    let path = dir.join("trace.json");
    let file = path.display().to_string();
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| TraceError::Line {
            file,
            line: e.line() as u64,
            problem: format!("invalid JSON: {e}"),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(serde_json::Value::Null),
        Err(source) => Err(TraceError::Io { file, source }),
    }
}
