//! Writing trace folders (`docs/TRACE_FORMAT.md`): every file of the format, optional files only when
//! they have rows, `trace.json` only when `meta` is not `null`.
//!
//! Floats are written with `f64`'s `Display`, which prints the shortest text that parses back to
//! the same value, so [`super::load`] of a written trace gives back the same numbers exactly.
//! Ids containing a comma, a quote or a line break cannot be written (the format has no quoting)
//! and are an error.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use super::{Trace, TraceError};

/// Write `trace` into the folder `dir` (created if missing), replacing the files of the format.
pub fn write(dir: &Path, trace: &Trace) -> Result<(), TraceError> {
    let dir_name = dir.display().to_string();
    std::fs::create_dir_all(dir).map_err(|source| TraceError::Io { file: dir_name, source })?;
    check_ids(dir, trace)?;
    let node = |i: u32| trace.nodes.get(i as usize).map(|n| n.node.as_str());
    let uav = |i: u32| trace.uavs.get(i as usize).map(String::as_str);

    let mut out = String::with_capacity(64 * trace.nodes.len() + 32);
    out.push_str("node,x,y,z,p0_dbm,gamma\n");
    for n in &trace.nodes {
        match n.pos {
            Some([x, y, z]) => write!(out, "{},{x},{y},{z},", n.node),
            None => write!(out, "{},,,,", n.node),
        }
        .ok();
        opt(&mut out, n.p0_dbm);
        out.push(',');
        opt(&mut out, n.gamma);
        out.push('\n');
    }
    save(dir, "nodes.csv", &out)?;

    let file = "rssi.csv";
    out = String::with_capacity(32 * trace.rssi.len() + 32);
    out.push_str("t,uav,node,rssi_dbm\n");
    for (k, r) in trace.rssi.iter().enumerate() {
        let (u, n) = (
            uav(r.uav).ok_or_else(|| bad_ix(dir, file, k, "uav"))?,
            node(r.node).ok_or_else(|| bad_ix(dir, file, k, "node"))?,
        );
        writeln!(out, "{},{u},{n},{}", r.t, r.rssi_dbm).ok();
    }
    save(dir, file, &out)?;

    if !trace.node_track.is_empty() {
        let file = "node_track.csv";
        out = String::with_capacity(48 * trace.node_track.len() + 32);
        out.push_str("t,node,x,y,z\n");
        for (k, r) in trace.node_track.iter().enumerate() {
            let n = node(r.id).ok_or_else(|| bad_ix(dir, file, k, "node"))?;
            writeln!(out, "{},{n},{},{},{}", r.t, r.pos[0], r.pos[1], r.pos[2]).ok();
        }
        save(dir, file, &out)?;
    }

    if !trace.imu.is_empty() {
        let file = "imu.csv";
        out = String::with_capacity(64 * trace.imu.len() + 32);
        out.push_str("t,uav,vx,vy,vz,alt\n");
        for (k, r) in trace.imu.iter().enumerate() {
            let u = uav(r.uav).ok_or_else(|| bad_ix(dir, file, k, "uav"))?;
            write!(out, "{},{u},{},{},{},", r.t, r.vel[0], r.vel[1], r.vel[2]).ok();
            opt(&mut out, r.alt);
            out.push('\n');
        }
        save(dir, file, &out)?;
    }

    for (file, rows) in [("truth.csv", &trace.truth), ("gps.csv", &trace.gps)] {
        if rows.is_empty() {
            continue;
        }
        out = String::with_capacity(48 * rows.len() + 32);
        out.push_str("t,uav,x,y,z\n");
        for (k, r) in rows.iter().enumerate() {
            let u = uav(r.id).ok_or_else(|| bad_ix(dir, file, k, "uav"))?;
            writeln!(out, "{},{u},{},{},{}", r.t, r.pos[0], r.pos[1], r.pos[2]).ok();
        }
        save(dir, file, &out)?;
    }

    if !trace.meta.is_null() {
        let mut text = serde_json::to_string_pretty(&trace.meta).map_err(|e| TraceError::File {
            file: dir.join("trace.json").display().to_string(),
            problem: e.to_string(),
        })?;
        text.push('\n');
        save(dir, "trace.json", &text)?;
    }
    Ok(())
}

fn opt(out: &mut String, v: Option<f64>) {
    if let Some(v) = v {
        write!(out, "{v}").ok();
    }
}

fn save(dir: &Path, name: &str, text: &str) -> Result<(), TraceError> {
    let path = dir.join(name);
    let file = path.display().to_string();
    let mut f = std::fs::File::create(&path).map_err(|source| TraceError::Io { file: file.clone(), source })?;
    f.write_all(text.as_bytes()).map_err(|source| TraceError::Io { file, source })
}

/// A row whose interned id has no entry in `nodes` / `uavs`: the in-memory trace is inconsistent.
fn bad_ix(dir: &Path, name: &str, row: usize, what: &str) -> TraceError {
    TraceError::Line {
        file: dir.join(name).display().to_string(),
        line: row as u64 + 2,
        problem: format!("row {} refers to a {what} index that the trace does not have", row + 1),
    }
}

fn check_ids(dir: &Path, trace: &Trace) -> Result<(), TraceError> {
    let bad = |id: &str| id.is_empty() || id.trim_ascii() != id || id.contains([',', '"', '\n', '\r']);
    for n in &trace.nodes {
        if let Some(p) = n.problems().into_iter().find(|p| p.field != "node") {
            return Err(TraceError::File {
                file: dir.join("nodes.csv").display().to_string(),
                problem: format!("node {:?} cannot be written: {} {}", n.node, p.field, p.problem),
            });
        }
        if bad(&n.node) {
            return Err(TraceError::File {
                file: dir.join("nodes.csv").display().to_string(),
                problem: format!(
                    "node id {:?} cannot be written: ids must be non-empty, untrimmed text without commas, quotes or line breaks",
                    n.node
                ),
            });
        }
    }
    for u in &trace.uavs {
        if bad(u) {
            return Err(TraceError::File {
                file: dir.join("rssi.csv").display().to_string(),
                problem: format!(
                    "UAV id {u:?} cannot be written: ids must be non-empty, untrimmed text without commas, quotes or line breaks"
                ),
            });
        }
    }
    Ok(())
}
