//! Validation of every ingested item (docs/API.md, "Ingestion"). A batch is all or nothing: every
//! problem of the batch is collected (up to [`MAX_DETAILS`]) and the batch is rejected whole.
//!
//! Rules:
//! - ids (`uav`, `node`): non-empty, at most [`MAX_ID_BYTES`] bytes, no comma (the trace format is
//!   CSV), no control characters;
//! - numbers finite; `rssi_dbm` within [`RSSI_MIN_DBM`]…[`RSSI_MAX_DBM`];
//! - positions (a fixed node's declaration, a moving node's positions, GPS) within the site
//!   radius (`--site-radius-m`, [`DEFAULT_SITE_RADIUS_M`]) of the origin (0, 0, 0) of the local
//!   frame: a finite but absurd coordinate (1e308) would otherwise poison the estimates;
//! - `t` at most `future_margin_s` ahead of the server clock and at most `max_age_s` old;
//! - a report's `node` must be registered (`PUT /api/v1/nodes/{node}`): reports naming an unknown
//!   node are rejected, never auto-registered, because a node without a position cannot be used
//!   and a typo would silently create one. UAVs are registered on first sight.

use super::rejection::{MAX_DETAILS, Problem, Rejection, sentence};
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};

pub use crate::model::{MAX_ID_BYTES, RSSI_MAX_DBM, RSSI_MIN_DBM, check_id};

/// Default site radius (m): positions farther from the origin of the local frame are refused.
pub const DEFAULT_SITE_RADIUS_M: f64 = 100_000.0;

/// Whether `pos` is finite and within `radius` m of the site origin (0, 0, 0).
pub fn within_site(pos: [f64; 3], radius: f64) -> bool {
    pos.iter().all(|v| v.is_finite()) && distance(pos) <= radius
}

/// Distance from the origin without overflow (1e308 stays finite).
fn distance(pos: [f64; 3]) -> f64 {
    pos[0].hypot(pos[1]).hypot(pos[2])
}

/// The time window of accepted data.
#[derive(Debug, Clone, Copy)]
pub struct TimeRule {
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

    /// A position (`x`, `y`, `z` finite) within `radius` m of the site's origin (0, 0, 0): the
    /// problem is put on the coordinate farthest out.
    fn within(&mut self, index: Option<usize>, pos: [f64; 3], radius: f64) {
        if !pos.iter().all(|v| v.is_finite()) || within_site(pos, radius) {
            return; // a non-finite value is already named by `finite`
        }
        let d = distance(pos);
        let k = (0..3).max_by(|&a, &b| pos[a].abs().total_cmp(&pos[b].abs())).unwrap_or(0);
        let field = ["x", "y", "z"][k];
        // Short numbers whatever the value (`{}` would print 1e308 with 309 digits).
        let num = |v: f64| if v.abs() < 1e7 { format!("{v}") } else { format!("{v:e}") };
        let p = format!(
            "the position ({}, {}, {}) is {d:.3e} m from the site origin (0, 0, 0); positions must be within --site-radius-m ({radius} m)",
            num(pos[0]),
            num(pos[1]),
            num(pos[2])
        );
        self.add(index, field, p, "out_of_site");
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
pub fn until(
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
            "invalid_value",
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
pub fn reports(items: &[RssiReport], rule: &TimeRule, known_node: impl Fn(&str) -> bool) -> Result<(), Rejection> {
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
pub fn imu(items: &[ImuSample], rule: &TimeRule) -> Result<(), Rejection> {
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

/// Validate GPS positions of UAVs (within `radius` m of the site origin).
pub fn gps(items: &[GpsFix], rule: &TimeRule, radius: f64) -> Result<(), Rejection> {
    let mut p = Problems::default();
    for (i, s) in items.iter().enumerate() {
        let i = Some(i);
        p.time(i, s.t, rule);
        p.id(i, "uav", &s.uav);
        p.finite(i, "x", s.x);
        p.finite(i, "y", s.y);
        p.finite(i, "z", s.z);
        p.within(i, [s.x, s.y, s.z], radius);
    }
    p.finish()
}

/// Validate positions of a moving node (`moving`: whether the node is declared as moving),
/// within `radius` m of the site origin.
pub fn positions(items: &[NodePosition], rule: &TimeRule, known: Option<bool>, radius: f64) -> Result<(), Rejection> {
    let mut p = Problems::default();
    if let Some(first) = items.first() {
        match known {
            None => p.add(None, "node", format!("unknown node {:?}; register it first", first.node), "unknown_node"),
            Some(false) => p.add(
                None,
                "node",
                format!("node {:?} has a fixed position; declare it with x, y, z null to send positions", first.node),
                "invalid_value",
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
        p.within(i, [q.x, q.y, q.z], radius);
    }
    p.finish()
}

/// Validate a node declaration (a fixed node within `radius` m of the site origin).
pub fn node(spec: &NodeSpec, partial_position: bool, radius: f64) -> Result<(), Rejection> {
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
        p.within(None, pos, radius);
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
        let pos = |t: f64, x: f64, y: f64| NodePosition { t, node: "relay".into(), x, y, z: 10.0 };
        let items = [pos(999.0, 10.0, 20.0), pos(999.0, 1e308, 0.0), pos(999.0, 3.0, -2e5)];
        let Err(Rejection::Invalid { details, .. }) = positions(&items, &rule(), Some(true), 1e5) else { panic!() };
        let got: Vec<_> = details.iter().map(|p| (p.index.unwrap(), p.field.as_str(), p.reason)).collect();
        assert_eq!(got, vec![(1, "x", "out_of_site"), (2, "y", "out_of_site")]);
        assert!(details[0].problem.starts_with("the position (1e308, 0, 10) is 1.000e308 m"), "{}", details[0].problem);
        assert!(positions(&items[..1], &rule(), Some(true), 1e5).is_ok());
        let far = NodeSpec { node: "gs".into(), pos: Some([0.0, 0.0, 1e6]), p0_dbm: None, gamma: None };
        let Err(Rejection::Invalid { details, .. }) = node(&far, false, 1e5) else { panic!() };
        assert_eq!((details[0].field.as_str(), details[0].reason), ("z", "out_of_site"));
    }

    #[test]
    fn ids_are_bounded() {
        assert!(check_id("gs-a").is_ok());
        assert!(check_id("").is_err());
        assert!(check_id(&"x".repeat(65)).is_err());
        assert!(check_id(&"x".repeat(64)).is_ok());
        assert!(check_id("a\nb").is_err());
    }
}
