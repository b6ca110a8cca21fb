//! A `nodes.csv` on its own (`docs/TRACE_FORMAT.md`: `node,x,y,z,p0_dbm,gamma`): read for
//! `evaluate --nodes FILE` / `allan --nodes FILE`, written by `calibrate --out`.
//!
//! Only `node` is required: the positions (`x,y,z`, or `lat,lon,alt` as a trace's nodes.csv may
//! give them) are not what `--nodes` takes, P0 and γ are. Errors name the file, the line and the
//! column (1-based index and header name). `x,y,z` all empty = a moving node; `p0_dbm`, `gamma`
//! empty or absent = unknown.

use std::fmt::Write as _;
use std::path::Path;

use super::EvalError;
use crate::model::NodeSpec;

/// Read a `nodes.csv` file.
pub fn read_nodes_file(path: &Path) -> Result<Vec<NodeSpec>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    parse_nodes(&path.display().to_string(), &text)
}

/// Parse the text of a `nodes.csv`; `file` names it in errors.
pub fn parse_nodes(file: &str, text: &str) -> Result<Vec<NodeSpec>, EvalError> {
    let err = |line: usize, col: usize, column: &str, problem: String| EvalError::NodesFile {
        file: file.to_owned(),
        line: line as u64,
        col,
        column: column.to_owned(),
        problem,
    };
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    let Some((_, header)) = lines.next() else {
        return Err(err(1, 0, "", "the file is empty (no header row)".into()));
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| cols.iter().position(|c| *c == name);
    let node_col = find("node").ok_or_else(|| err(1, 0, "node", "missing required column \"node\"".into()))?;
    // Positions are optional: `apply_calibration` takes only P0 and γ (the trace has the
    // positions), so a nodes.csv that gives lat, lon, alt instead of x, y, z serves too.
    let xyz_cols = match [find("x"), find("y"), find("z")] {
        [Some(x), Some(y), Some(z)] => Some([x, y, z]),
        [None, None, None] => None,
        cols3 => {
            let missing = ["x", "y", "z"][cols3.iter().position(Option::is_none).unwrap_or(0)];
            return Err(err(1, 0, missing, format!("missing column {missing:?} (give x, y and z, or none of them)")));
        }
    };
    let (p0_col, gamma_col) = (find("p0_dbm"), find("gamma"));
    let mut out: Vec<NodeSpec> = Vec::new();
    for (line, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = l.split(',').map(str::trim).collect();
        let cell = |c: usize| cells.get(c).copied().unwrap_or("");
        let num = |c: usize| -> Result<Option<f64>, EvalError> {
            let s = cell(c);
            if s.is_empty() {
                return Ok(None);
            }
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(Some(v)),
                Ok(_) => Err(err(line, c + 1, cols[c], format!("{s:?} is not a finite number"))),
                Err(_) => Err(err(line, c + 1, cols[c], format!("{s:?} is not a number"))),
            }
        };
        let name = cell(node_col);
        if name.is_empty() {
            return Err(err(line, node_col + 1, "node", "empty node id".into()));
        }
        if out.iter().any(|n| n.node == name) {
            return Err(err(line, node_col + 1, "node", format!("node {name:?} is declared twice")));
        }
        let pos = match xyz_cols {
            None => None,
            Some(c3) => {
                let xyz = [num(c3[0])?, num(c3[1])?, num(c3[2])?];
                match xyz {
                    [Some(x), Some(y), Some(z)] => Some([x, y, z]),
                    [None, None, None] => None,
                    _ => {
                        let k = xyz.iter().position(Option::is_none).unwrap_or(0);
                        return Err(err(
                            line,
                            c3[k] + 1,
                            cols[c3[k]],
                            "x, y, z must all be given or all be empty".into(),
                        ));
                    }
                }
            }
        };
        let p0_dbm = match p0_col {
            Some(c) => num(c)?,
            None => None,
        };
        let gamma = match gamma_col {
            Some(c) => num(c)?,
            None => None,
        };
        let spec = NodeSpec { node: name.to_owned(), pos, p0_dbm, gamma };
        if let Some(p) = spec.problems().into_iter().next() {
            let c = match p.field {
                "p0_dbm" => p0_col,
                "gamma" => gamma_col,
                "x" => xyz_cols.map(|c3| c3[0]),
                "y" => xyz_cols.map(|c3| c3[1]),
                "z" => xyz_cols.map(|c3| c3[2]),
                _ => Some(node_col),
            };
            let c = c.unwrap_or(node_col);
            return Err(err(line, c + 1, cols[c], format!("{} {}", p.field, p.problem)));
        }
        out.push(spec);
    }
    if out.is_empty() {
        return Err(err(1, 0, "", "no node rows".into()));
    }
    Ok(out)
}

/// The text of a `nodes.csv` for `nodes` (floats in shortest round-trip form).
pub fn format_nodes(nodes: &[NodeSpec]) -> String {
    let mut s = String::from("node,x,y,z,p0_dbm,gamma\n");
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    for n in nodes {
        let [x, y, z] = n.pos.map_or([None; 3], |p| p.map(Some));
        writeln!(s, "{},{},{},{},{},{}", n.node, opt(x), opt(y), opt(z), opt(n.p0_dbm), opt(n.gamma)).ok();
    }
    s
}

/// Write `nodes` as a `nodes.csv` at `path`.
pub fn write_nodes_file(path: &Path, nodes: &[NodeSpec]) -> Result<(), EvalError> {
    std::fs::write(path, format_nodes(nodes)).map_err(|e| EvalError::io(path, e))
}

/// Replace the calibration (`p0_dbm`, `gamma`) of `trace_nodes` by that of `file_nodes` (read
/// from `file`), matched by node id. A trace node missing from the file is an error; positions
/// stay those of the trace.
pub fn apply_calibration(trace_nodes: &mut [NodeSpec], file_nodes: &[NodeSpec], file: &str) -> Result<(), EvalError> {
    for n in trace_nodes.iter_mut() {
        let Some(f) = file_nodes.iter().find(|f| f.node == n.node) else {
            return Err(EvalError::Option(format!("{file}: has no row for node {:?} of the trace", n.node)));
        };
        n.p0_dbm = f.p0_dbm;
        n.gamma = f.gamma;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        let nodes = vec![
            NodeSpec { node: "a".into(), pos: Some([1.0, 2.5, -3.0]), p0_dbm: Some(-45.25), gamma: Some(2.1) },
            NodeSpec { node: "m".into(), pos: None, p0_dbm: None, gamma: None },
        ];
        assert_eq!(parse_nodes("f", &format_nodes(&nodes)).unwrap(), nodes);
    }

    #[test]
    fn errors_name_line_and_column() {
        let e = parse_nodes("n.csv", "node,x,y,z,p0_dbm,gamma\na,1,2,3,,\nb,1,zz,3,,\n").unwrap_err();
        assert_eq!(e.to_string(), "n.csv:3:3 (y): \"zz\" is not a number");
        let e = parse_nodes("n.csv", "node,x,y\n").unwrap_err();
        assert!(e.to_string().contains("missing column \"z\""), "{e}");
        let e = parse_nodes("n.csv", "x,y,z\n").unwrap_err();
        assert!(e.to_string().contains("missing required column \"node\""), "{e}");
        // A nodes.csv by latitude and longitude: its P0 and γ are what --nodes takes.
        let geo = parse_nodes("n.csv", "node,lat,lon,alt,p0_dbm,gamma\na,52.1,21.0,110,-45,2.2\n").unwrap();
        assert_eq!(geo, vec![NodeSpec { node: "a".into(), pos: None, p0_dbm: Some(-45.0), gamma: Some(2.2) }]);
        let e = parse_nodes("n.csv", "node,x,y,z,gamma\na,1,2,3,NaN\n").unwrap_err();
        assert!(e.to_string().starts_with("n.csv:2:5 (gamma)"), "{e}");
        assert!(parse_nodes("n.csv", "").is_err());
    }
}
