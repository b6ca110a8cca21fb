//! Validation of every ingested item (docs/API.md, "Ingestion"). A batch is all or nothing: every
//! problem of the batch is collected (up to [`MAX_DETAILS`]) and the batch is rejected whole.
//!
//! Rules:
//! - ids (`uav`, `node`): the one id rule, [`check_id`] (also the trace reader's and writer's);
//! - numbers finite; `rssi_dbm` within [`RSSI_MIN_DBM`]…[`RSSI_MAX_DBM`];
//! - positions (a fixed node's declaration, a moving node's positions, GPS) inside the [`Site`]:
//!   within `--site-radius-m` ([`DEFAULT_SITE_RADIUS_M`]) of its centre, and each coordinate
//!   within [`MAX_COORD_M`] of 0: a finite but absurd coordinate (1e308) would otherwise poison
//!   the estimates;
//! - `t` at most `future_margin_s` ahead of the server clock and at most `max_age_s` old;
//! - a report's `node` must be registered (`PUT /api/v1/nodes/{node}`): reports naming an unknown
//!   node are rejected, never auto-registered, because a node without a position cannot be used
//!   and a typo would silently create one. UAVs are registered on first sight.

use super::rejection::{MAX_DETAILS, Problem, Rejection, sentence};
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};

pub(crate) use crate::model::{MAX_COORD_M, RSSI_MAX_DBM, RSSI_MIN_DBM, check_id};

/// Default site radius (m) around the site's centre (see [`Site`]).
pub(crate) const DEFAULT_SITE_RADIUS_M: f64 = 100_000.0;

/// Where positions may be: within `radius` m of the site's centre, and no coordinate beyond
/// [`MAX_COORD_M`] of the frame's 0. The centre is (0, 0, 0) when the server has a WGS84
/// origin (`--origin`: the ENU frame is centred there); otherwise the median, coordinate by
/// coordinate, of the declared fixed nodes (a robust centroid: one absurd node does not move
/// it); with neither, only the absolute bound applies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Site {
    pub radius: f64,
    pub center: Option<[f64; 3]>,
    /// The centre is the WGS84 origin's (0, 0, 0), not the nodes' median.
    pub from_origin: bool,
}

impl Site {
    /// Whether `pos` is finite and inside the site.
    pub fn contains(&self, pos: [f64; 3]) -> bool {
        in_frame(pos) && self.center.is_none_or(|c| distance(sub(pos, c)) <= self.radius)
    }

    /// The site of `radius` around `origin`'s (0, 0, 0) (`from_origin`), or around the median of
    /// the fixed node positions `nodes` (those within [`MAX_COORD_M`]).
    pub fn new(radius: f64, from_origin: bool, nodes: impl Iterator<Item = [f64; 3]>) -> Self {
        if from_origin {
            return Site { radius, center: Some([0.0; 3]), from_origin };
        }
        let unbounded = Site { radius, center: None, from_origin };
        let pts: Vec<[f64; 3]> = nodes.filter(|p| unbounded.contains(*p)).collect();
        if pts.is_empty() {
            return unbounded;
        }
        let median = |k: usize| {
            let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
            v.sort_by(f64::total_cmp);
            let n = v.len();
            if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
        };
        Site { radius, center: Some([median(0), median(1), median(2)]), from_origin }
    }
}

/// Every coordinate finite and within [`MAX_COORD_M`] of 0 (the OpenAPI document's bounds).
fn in_frame(pos: [f64; 3]) -> bool {
    pos.iter().all(|v| v.is_finite() && v.abs() <= MAX_COORD_M)
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Distance from the origin without overflow (1e308 stays finite).
fn distance(pos: [f64; 3]) -> f64 {
    pos[0].hypot(pos[1]).hypot(pos[2])
}

/// The time window of accepted data.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TimeRule {
    pub now: f64,
    pub future_margin_s: f64,
    pub max_age_s: f64,
}

#[derive(Default)]
struct Problems(Vec<Problem>);

impl Problems {
    fn add(&mut self, index: Option<usize>, field: &str, problem: String, reason: &'static str) {
        if self.0.len() < MAX_DETAILS {
            self.0.push(Problem { index, field: field.into(), problem, reason });
        }
    }

    fn id(&mut self, index: Option<usize>, field: &str, value: &str) {
        if let Err(p) = check_id(value) {
            self.add(index, field, p, "invalid_id");
        }
    }

    fn finite(&mut self, index: Option<usize>, field: &str, v: f64) {
        if !v.is_finite() {
            self.add(index, field, "must be a finite number".into(), "invalid_value");
        }
    }

    fn time(&mut self, index: Option<usize>, t: f64, rule: &TimeRule) {
        if !t.is_finite() {
            self.add(index, "t", "must be a finite number (Unix seconds)".into(), "invalid_value");
        } else if t > rule.now + rule.future_margin_s {
            let p = format!(
                "{:.3} s ahead of the server clock (limit {} s); check the nodes' clock",
                t - rule.now,
                rule.future_margin_s
            );
            self.add(index, "t", p, "time");
        } else if t < rule.now - rule.max_age_s {
            let p = format!("{:.3} s old (limit {} s)", rule.now - t, rule.max_age_s);
            self.add(index, "t", p, "time");
        }
    }

    /// A position (`x`, `y`, `z` finite) inside `site`: the problem is put on the coordinate
    /// farthest out.
    fn within(&mut self, index: Option<usize>, pos: [f64; 3], site: &Site) {
        if !pos.iter().all(|v| v.is_finite()) || site.contains(pos) {
            return; // a non-finite value is already named by `finite`
        }
        // Short numbers whatever the value (`{}` would print 1e308 with 309 digits).
        let num = |v: f64| if v.abs() < 1e7 { format!("{v}") } else { format!("{v:e}") };
        let at = format!("the position ({}, {}, {})", num(pos[0]), num(pos[1]), num(pos[2]));
        // Outside a site with a centre is `out_of_site` even beyond the frame: a position given in
        // WGS84 lands anywhere on Earth, and no schema of lat, lon can say where the site ends.
        let reason = if site.center.is_some() { "out_of_site" } else { "invalid_value" };
        let (off, p) = match site.center {
            Some(c) if in_frame(pos) => {
                let off = sub(pos, c);
                let from = if site.from_origin {
                    "the site origin (0, 0, 0) (--origin)".to_string()
                } else {
                    format!(
                        "the site centre ({}, {}, {}), the declared fixed nodes' median",
                        num(c[0]),
                        num(c[1]),
                        num(c[2])
                    )
                };
                let p = format!(
                    "{at} is {:.3e} m from {from}; positions must be within --site-radius-m ({} m) of it",
                    distance(off),
                    site.radius
                );
                (off, p)
            }
            _ => (pos, format!("{at} has a coordinate beyond ±{MAX_COORD_M:e} m; no local frame reaches that far")),
        };
        let k = (0..3).max_by(|&a, &b| off[a].abs().total_cmp(&off[b].abs())).unwrap_or(0);
        self.add(index, ["x", "y", "z"][k], p, reason);
    }

    fn finish(self) -> Result<(), Rejection> {
        if self.0.is_empty() {
            return Ok(());
        }
        Err(Rejection::Invalid { message: sentence(&self.0), details: self.0 })
    }
}

/// Validate a batch's `until` (the sender has sent everything up to it): finite, not before any
/// item of the batch (the items are up to it), and within the accepted time window.
/// `quiet` ids must be valid, and registered nodes when `known_node` is given (a report batch).
pub(crate) fn until(
    until: Option<&super::Until>,
    times: impl Iterator<Item = f64>,
    rule: &TimeRule,
    known_node: Option<&dyn Fn(&str) -> bool>,
) -> Result<(), Rejection> {
    let Some(super::Until { t: u, quiet }) = until else { return Ok(()) };
    let u = *u;
    let mut p = Problems::default();
    for (i, q) in quiet.iter().enumerate() {
        p.id(Some(i), "quiet", q);
        if let Some(known) = known_node
            && check_id(q).is_ok()
            && !known(q)
        {
            p.add(Some(i), "quiet", format!("unknown node {q:?}"), "unknown_node");
        }
    }
    if !u.is_finite() {
        p.add(None, "until", "must be a finite number (Unix seconds)".into(), "invalid_value");
    } else if let Some(t) = times.filter(|t| *t > u).reduce(f64::max) {
        p.add(
            None,
            "until",
            format!("is {:.3} s before the batch's newest item (t = {t}); it must not be", t - u),
            "until_before_items",
        );
    } else if u > rule.now + rule.future_margin_s {
        p.add(
            None,
            "until",
            format!("{:.3} s ahead of the server clock (limit {} s)", u - rule.now, rule.future_margin_s),
            "time",
        );
    }
    p.finish()
}

/// Validate RSSI reports; `known_node` says whether a node is registered.
pub(crate) fn reports(
    items: &[RssiReport],
    rule: &TimeRule,
    known_node: impl Fn(&str) -> bool,
) -> Result<(), Rejection> {
    let mut p = Problems::default();
    for (i, r) in items.iter().enumerate() {
        let i = Some(i);
        p.time(i, r.t, rule);
        p.id(i, "uav", &r.uav);
        p.id(i, "node", &r.node);
        if check_id(&r.node).is_ok() && !known_node(&r.node) {
            let m = format!("unknown node {:?}; register it first with PUT /api/v1/nodes/{{node}}", r.node);
            p.add(i, "node", m, "unknown_node");
        }
        if !(r.rssi_dbm.is_finite() && (RSSI_MIN_DBM..=RSSI_MAX_DBM).contains(&r.rssi_dbm)) {
            let m = format!("must be a finite number between {RSSI_MIN_DBM} and {RSSI_MAX_DBM} dBm");
            p.add(i, "rssi_dbm", m, "invalid_value");
        }
    }
    p.finish()
}

/// Validate IMU samples.
pub(crate) fn imu(items: &[ImuSample], rule: &TimeRule) -> Result<(), Rejection> {
    let mut p = Problems::default();
    for (i, s) in items.iter().enumerate() {
        let i = Some(i);
        p.time(i, s.t, rule);
        p.id(i, "uav", &s.uav);
        p.finite(i, "vx", s.vx);
        p.finite(i, "vy", s.vy);
        p.finite(i, "vz", s.vz);
        if let Some(a) = s.alt {
            p.finite(i, "alt", a);
        }
    }
    p.finish()
}

/// Validate GPS positions of UAVs (inside `site`).
pub(crate) fn gps(items: &[GpsFix], rule: &TimeRule, site: &Site) -> Result<(), Rejection> {
    let mut p = Problems::default();
    for (i, s) in items.iter().enumerate() {
        let i = Some(i);
        p.time(i, s.t, rule);
        p.id(i, "uav", &s.uav);
        p.finite(i, "x", s.x);
        p.finite(i, "y", s.y);
        p.finite(i, "z", s.z);
        p.within(i, [s.x, s.y, s.z], site);
    }
    p.finish()
}

/// Validate positions of a moving node (`moving`: whether the node is declared as moving),
/// inside `site`.
pub(crate) fn positions(
    items: &[NodePosition],
    rule: &TimeRule,
    known: Option<bool>,
    site: &Site,
) -> Result<(), Rejection> {
    let mut p = Problems::default();
    if let Some(first) = items.first() {
        match known {
            None => p.add(None, "node", format!("unknown node {:?}; register it first", first.node), "unknown_node"),
            Some(false) => p.add(
                None,
                "node",
                format!("node {:?} has a fixed position; declare it with x, y, z null to send positions", first.node),
                "not_moving",
            ),
            Some(true) => {}
        }
    }
    for (i, q) in items.iter().enumerate() {
        let i = Some(i);
        p.time(i, q.t, rule);
        p.finite(i, "x", q.x);
        p.finite(i, "y", q.y);
        p.finite(i, "z", q.z);
        p.within(i, [q.x, q.y, q.z], site);
    }
    p.finish()
}

/// Validate a node declaration (a fixed node inside `site`).
pub(crate) fn node(spec: &NodeSpec, partial_position: bool, site: &Site) -> Result<(), Rejection> {
    let mut p = Problems::default();
    if partial_position {
        p.add(
            None,
            "x",
            "x, y and z must be all numbers (fixed node) or all null (moving node)".into(),
            "invalid_value",
        );
    }
    for sp in spec.problems() {
        let reason = if sp.field == "node" { "invalid_id" } else { "invalid_value" };
        p.add(None, sp.field, sp.problem, reason);
    }
    if let Some(pos) = spec.pos {
        p.within(None, pos, site);
    }
    p.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rule() -> TimeRule {
        TimeRule { now: 1000.0, future_margin_s: 5.0, max_age_s: 3600.0 }
    }

    fn r(t: f64, node: &str, rssi: f64) -> RssiReport {
        RssiReport { t, uav: "u".into(), node: node.into(), rssi_dbm: rssi }
    }

    #[test]
    fn every_problem_is_named_with_index_and_field() {
        let items = [r(999.0, "a", -60.0), r(1006.0, "a", -60.0), r(999.0, "zz", 25.0), r(-3000.0, "a,b", f64::NAN)];
        let Err(Rejection::Invalid { details, .. }) = reports(&items, &rule(), |n| n == "a") else { panic!() };
        let got: Vec<_> = details.iter().map(|p| (p.index.unwrap(), p.field.as_str(), p.reason)).collect();
        assert_eq!(
            got,
            vec![
                (1, "t", "time"),
                (2, "node", "unknown_node"),
                (2, "rssi_dbm", "invalid_value"),
                (3, "t", "time"),
                (3, "node", "invalid_id"),
                (3, "rssi_dbm", "invalid_value"),
            ]
        );
        assert!(reports(&items[..1], &rule(), |n| n == "a").is_ok());
    }

    #[test]
    fn positions_outside_the_site_are_named_by_index_and_field() {
        let site = Site::new(1e5, true, std::iter::empty());
        let pos = |t: f64, x: f64, y: f64| NodePosition { t, node: "relay".into(), x, y, z: 10.0 };
        let items = [pos(999.0, 10.0, 20.0), pos(999.0, 1e308, 0.0), pos(999.0, 3.0, -2e5)];
        let Err(Rejection::Invalid { details, .. }) = positions(&items, &rule(), Some(true), &site) else { panic!() };
        let got: Vec<_> = details.iter().map(|p| (p.index.unwrap(), p.field.as_str(), p.reason)).collect();
        assert_eq!(got, vec![(1, "x", "out_of_site"), (2, "y", "out_of_site")]);
        assert!(
            details[0].problem.starts_with("the position (1e308, 0, 10) has a coordinate beyond ±1e7 m"),
            "{}",
            details[0].problem
        );
        assert!(positions(&items[..1], &rule(), Some(true), &site).is_ok());
        let far = NodeSpec { node: "gs".into(), pos: Some([0.0, 0.0, 1e6]), p0_dbm: None, gamma: None };
        let Err(Rejection::Invalid { details, .. }) = node(&far, false, &site) else { panic!() };
        assert_eq!((details[0].field.as_str(), details[0].reason), ("z", "out_of_site"));
    }

    #[test]
    fn without_an_origin_the_site_is_centred_on_the_fixed_nodes_median() {
        // A map grid: the nodes are half a million metres from (0, 0, 0).
        let nodes = [[500_000.0, 5_800_000.0, 100.0], [500_100.0, 5_800_050.0, 110.0], [1e308, 0.0, 0.0]];
        let site = Site::new(1e5, false, nodes.into_iter());
        assert_eq!(site.center, Some([500_050.0, 5_800_025.0, 105.0]), "the absurd node is not in the median");
        assert!(site.contains([520_000.0, 5_790_000.0, 50.0]));
        assert!(!site.contains([0.0, 0.0, 0.0]), "(0, 0, 0) is far from this site");
        assert!(!site.contains([500_000.0, 5_950_000.0, 100.0]));
        // No fixed node yet: only the absolute bound.
        let open = Site::new(1e5, false, std::iter::empty());
        assert!(open.contains([500_000.0, 5_800_000.0, 100.0]) && !open.contains([2e7, 0.0, 0.0]));
    }

    #[test]
    fn ids_are_bounded() {
        assert!(check_id("gs-a").is_ok());
        assert!(check_id("").is_err());
        assert!(check_id(&"x".repeat(65)).is_err());
        assert!(check_id(&"x".repeat(64)).is_ok());
        assert!(check_id("a\nb").is_err());
        for bad in [" u1", "u1 ", "u\"1", "u1\u{a0}"] {
            assert!(check_id(bad).is_err(), "{bad:?}");
        }
        assert!(check_id("u 1").is_ok());
    }
}
