//! Writing trace folders (`docs/TRACE_FORMAT.md`): every file of the format, optional files only when
//! they have rows, `trace.json` only when `meta` is not `null`.
//!
//! Floats are written with `f64`'s `Display`, which prints the shortest text that parses back to
//! the same value, so [`super::load`] of a written trace gives back the same numbers exactly.
//! Ids outside the one id rule ([`crate::model::check_id`]: which is also what ingest accepts)
//! cannot be written and are an error.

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

/// Every id under the one id rule ([`crate::model::check_id`]), and every node declaration under
/// the node rules: whatever ingest accepted is written, and reads back as the same text.
fn check_ids(dir: &Path, trace: &Trace) -> Result<(), TraceError> {
    for n in &trace.nodes {
        if let Some(p) = n.problems().into_iter().next() {
            let field = if p.field == "node" { "id" } else { p.field };
            return Err(TraceError::File {
                file: dir.join("nodes.csv").display().to_string(),
                problem: format!("node {:?} cannot be written: {field} {}", n.node, p.problem),
            });
        }
    }
    for u in &trace.uavs {
        if let Err(p) = crate::model::check_id(u) {
            return Err(TraceError::File {
                file: dir.join("rssi.csv").display().to_string(),
                problem: format!("UAV id {u:?} cannot be written: it {p}"),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{NodeSpec, check_id};
    use crate::trace::RssiRow;

    /// Every id of a deterministic sample of strings over characters that trouble CSV (spaces of
    /// several kinds, quotes, commas, line breaks, a byte-order mark, non-ASCII): under the one id
    /// rule, the writer takes it and the reader gives back the same text; outside it, the writer
    /// refuses it. (Before the rule, ingest took `" u1"` and `u"1`, which the writer refused.)
    #[test]
    fn an_id_under_the_rule_reads_back_unchanged_and_others_are_refused() {
        let alphabet =
            ['a', 'Z', '7', ' ', '\u{a0}', '\u{3000}', '"', '\'', ',', '\t', '\n', '\r', '\u{feff}', 'é', '#', '='];
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let dir = tempfile::tempdir().unwrap();
        let (mut valid, mut refused) = (0, 0);
        for _ in 0..400 {
            let len = 1 + (next() % 5) as usize;
            let id: String = (0..len).map(|_| alphabet[(next() % alphabet.len() as u64) as usize]).collect();
            let trace = Trace {
                nodes: vec![NodeSpec { node: "gs".into(), pos: Some([0.0; 3]), p0_dbm: None, gamma: None }],
                uavs: vec![id.clone()],
                rssi: vec![RssiRow { t: 1.0, uav: 0, node: 0, rssi_dbm: -60.0 }],
                ..Trace::default()
            };
            match (check_id(&id), write(dir.path(), &trace)) {
                (Ok(()), Ok(())) => {
                    let back = crate::trace::load(dir.path()).unwrap_or_else(|e| panic!("{id:?}: {e}"));
                    assert_eq!(back.uavs, vec![id.clone()], "{id:?} reads back unchanged");
                    valid += 1;
                }
                (Err(_), Err(e)) => {
                    assert!(e.to_string().contains("cannot be written"), "{id:?}: {e}");
                    refused += 1;
                }
                (rule, written) => panic!("{id:?}: the rule says {rule:?}, the writer {written:?}"),
            }
        }
        assert!(valid > 50 && refused > 50, "both kinds sampled: {valid} valid, {refused} refused");
    }
}

#[cfg(test)]
mod reader_tests {
    /// The reader applies the same rule to a hand-written file, naming file, line and column.
    #[test]
    fn the_reader_refuses_an_id_outside_the_rule() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("nodes.csv"), "node,x,y,z\ngs,0,0,0\n").unwrap();
        std::fs::write(dir.path().join("rssi.csv"), "t,uav,node,rssi_dbm\n1,u\"1,gs,-60\n").unwrap();
        let e = crate::trace::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("rssi.csv:2:2 (uav)"), "{e}");
        assert!(e.contains("double quote"), "{e}");
    }
}
