//! Ground truth for scoring and calibration: UAV positions interpolated linearly in time between
//! truth rows (never extrapolated), and reference-node positions at any time.
//!
//! A UAV's truth is valid at `t` when `t` lies between two truth rows at most
//! [`TRUTH_MAX_GAP_S`] apart (or on a row). A UAV whose truth rows are all the same point is
//! static (a surveyed point, `danis-static`) and valid within `TRUTH_MAX_GAP_S` of its rows' span.

use nalgebra::Vector3;

use crate::trace::{PosRow, Trace};

/// Longest gap between truth rows that is interpolated across (s).
pub(crate) const TRUTH_MAX_GAP_S: f64 = 1.0;

/// Tolerance on gap comparisons (truth written at exactly 1 Hz has gaps of 1 s ± rounding).
const GAP_EPS: f64 = 1e-6;

#[derive(Debug, Clone, Default)]
struct Track {
    t: Vec<f64>,
    pos: Vec<Vector3<f64>>,
    is_static: bool,
    /// Every time is finite (so `t` is sorted and the search predicate monotone): a cursor may
    /// stand in for the binary search.
    finite: bool,
}

impl Track {
    fn from_rows(mut rows: Vec<PosRow>) -> Self {
        rows.sort_by(|a, b| a.t.total_cmp(&b.t));
        let is_static = rows.windows(2).all(|w| w[0].pos == w[1].pos) && !rows.is_empty();
        Track {
            t: rows.iter().map(|r| r.t).collect(),
            pos: rows.iter().map(|r| Vector3::from(r.pos)).collect(),
            is_static,
            finite: rows.iter().all(|r| r.t.is_finite()),
        }
    }

    /// `self.t.partition_point(|&ti| ti <= t)`, starting from the previous answer `hint` and
    /// stepping a few rows when the query moved little (time-ordered queries: O(1)). The same
    /// index as the binary search, which it falls back to.
    #[inline]
    fn locate(&self, t: f64, hint: &mut usize) -> usize {
        let ts = &self.t;
        if self.finite {
            let mut i = (*hint).min(ts.len());
            for _ in 0..4 {
                let after = i == 0 || ts[i - 1] <= t;
                let before = i == ts.len() || ts[i] > t;
                match (after, before) {
                    (true, true) => {
                        *hint = i;
                        return i;
                    }
                    (true, false) => i += 1,
                    _ => break,
                }
            }
        }
        let i = ts.partition_point(|&ti| ti <= t);
        *hint = i;
        i
    }

    fn at(&self, t: f64, max_gap: f64) -> Option<Vector3<f64>> {
        self.at_hint(t, max_gap, &mut 0)
    }

    fn at_hint(&self, t: f64, max_gap: f64, hint: &mut usize) -> Option<Vector3<f64>> {
        let (first, last) = (*self.t.first()?, *self.t.last()?);
        if self.is_static {
            return (t >= first - max_gap && t <= last + max_gap).then_some(self.pos[0]);
        }
        if !(t >= first && t <= last) {
            return None;
        }
        let i = self.locate(t, hint);
        // t ≥ first, so i ≥ 1; t[i−1] ≤ t.
        let (t0, p0) = (self.t[i - 1], self.pos[i - 1]);
        if t == t0 {
            return Some(p0);
        }
        let (t1, p1) = (*self.t.get(i)?, self.pos[i]);
        if t1 - t0 > max_gap + GAP_EPS {
            return None;
        }
        Some(p0 + (p1 - p0) * ((t - t0) / (t1 - t0)))
    }

    fn span(&self) -> Option<(f64, f64)> {
        Some((*self.t.first()?, *self.t.last()?))
    }
}

/// Per-UAV and per-node positions in the truth tracks of one [`TruthTable`], for queries in time
/// order (a scorer's); any order gives the same answers, only slower.
#[derive(Debug, Clone, Default)]
pub struct TruthCursor {
    uavs: Vec<usize>,
    nodes: Vec<usize>,
}

/// Truth of every UAV and positions of every node of one trace.
#[derive(Debug, Clone)]
pub struct TruthTable {
    uavs: Vec<Track>,
    nodes: Vec<NodeTrack>,
    max_gap_s: f64,
}

#[derive(Debug, Clone)]
enum NodeTrack {
    Fixed(Vector3<f64>),
    Moving(Track),
}

impl TruthTable {
    /// Index the truth and node positions of `trace` (rows of unknown ids are ignored here; the
    /// replay reports them).
    pub fn new(trace: &Trace) -> Self {
        let mut per_uav: Vec<Vec<PosRow>> = vec![Vec::new(); trace.uavs.len()];
        for r in &trace.truth {
            if let Some(v) = per_uav.get_mut(r.id as usize) {
                v.push(*r);
            }
        }
        let mut per_node: Vec<Vec<PosRow>> = vec![Vec::new(); trace.nodes.len()];
        for r in &trace.node_track {
            if let Some(v) = per_node.get_mut(r.id as usize) {
                v.push(*r);
            }
        }
        let nodes = trace
            .nodes
            .iter()
            .zip(per_node)
            .map(|(spec, rows)| match spec.pos {
                Some(p) => NodeTrack::Fixed(Vector3::from(p)),
                None => NodeTrack::Moving(Track::from_rows(rows)),
            })
            .collect();
        TruthTable { uavs: per_uav.into_iter().map(Track::from_rows).collect(), nodes, max_gap_s: TRUTH_MAX_GAP_S }
    }

    /// True position of UAV `uav` at `t`, where truth covers `t`.
    pub fn uav_at(&self, uav: u32, t: f64) -> Option<Vector3<f64>> {
        self.uavs.get(uav as usize)?.at(t, self.max_gap_s)
    }

    /// A cursor for [`Self::uav_at_cursor`] and [`Self::distance_cursor`].
    pub fn cursor(&self) -> TruthCursor {
        TruthCursor { uavs: vec![0; self.uavs.len()], nodes: vec![0; self.nodes.len()] }
    }

    /// [`Self::uav_at`], searching from `cursor` (the same result).
    pub fn uav_at_cursor(&self, uav: u32, t: f64, cursor: &mut TruthCursor) -> Option<Vector3<f64>> {
        let hint = cursor.uavs.get_mut(uav as usize)?;
        self.uavs.get(uav as usize)?.at_hint(t, self.max_gap_s, hint)
    }

    /// [`Self::distance`], searching from `cursor` (the same result).
    pub fn distance_cursor(&self, uav: u32, node: u32, t: f64, cursor: &mut TruthCursor) -> Option<f64> {
        let u = self.uav_at_cursor(uav, t, cursor)?;
        let n = match self.nodes.get(node as usize)? {
            NodeTrack::Fixed(p) => *p,
            NodeTrack::Moving(tr) => {
                let (first, last) = tr.span()?;
                tr.at_hint(t.clamp(first, last), f64::INFINITY, cursor.nodes.get_mut(node as usize)?)?
            }
        };
        Some((u - n).norm())
    }

    /// Time span of UAV `uav`'s truth rows.
    pub fn uav_span(&self, uav: u32) -> Option<(f64, f64)> {
        self.uavs.get(uav as usize)?.span()
    }

    /// Whether any UAV has truth.
    pub fn has_truth(&self) -> bool {
        self.uavs.iter().any(|t| !t.t.is_empty())
    }

    /// Position of node `node` at `t`: fixed, or its whole track interpolated (held beyond its ends).
    pub fn node_at(&self, node: u32, t: f64) -> Option<Vector3<f64>> {
        match self.nodes.get(node as usize)? {
            NodeTrack::Fixed(p) => Some(*p),
            NodeTrack::Moving(tr) => {
                let (first, last) = tr.span()?;
                tr.at(t.clamp(first, last), f64::INFINITY)
            }
        }
    }

    /// True distance of link (uav, node) at `t`.
    pub fn distance(&self, uav: u32, node: u32, t: f64) -> Option<f64> {
        Some((self.uav_at(uav, t)? - self.node_at(node, t)?).norm())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::NodeSpec;

    fn trace() -> Trace {
        let row = |t: f64, x: f64| PosRow { t, id: 0, pos: [x, 0.0, 0.0] };
        Trace {
            nodes: vec![NodeSpec { node: "n".into(), pos: Some([0.0, 3.0, 0.0]), p0_dbm: None, gamma: None }],
            uavs: vec!["u".into(), "s".into()],
            truth: vec![
                row(0.0, 0.0),
                row(1.0, 4.0),
                row(3.0, 8.0),
                PosRow { t: 10.0, id: 1, pos: [1.0, 1.0, 1.0] },
                PosRow { t: 20.0, id: 1, pos: [1.0, 1.0, 1.0] },
            ],
            ..Default::default()
        }
    }

    #[test]
    fn interpolates_within_gaps_and_never_extrapolates() {
        let tt = TruthTable::new(&trace());
        assert_eq!(tt.uav_at(0, 0.5).unwrap().x, 2.0);
        assert_eq!(tt.uav_at(0, 1.0).unwrap().x, 4.0);
        assert!(tt.uav_at(0, 2.0).is_none(), "gap of 2 s is not interpolated");
        assert_eq!(tt.uav_at(0, 3.0).unwrap().x, 8.0);
        assert!(tt.uav_at(0, -0.1).is_none());
        assert!(tt.uav_at(0, 3.1).is_none());
        assert_eq!(tt.distance(0, 0, 1.0), Some(5.0));
    }

    #[test]
    fn static_uav_is_valid_across_its_span() {
        let tt = TruthTable::new(&trace());
        assert!(tt.uav_at(1, 15.0).is_some());
        assert!(tt.uav_at(1, 25.0).is_none());
    }
}
