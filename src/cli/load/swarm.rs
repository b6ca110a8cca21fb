//! A simulated swarm as a stream of API request bodies in real time: the rows of a [`Trace`]
//! (RSSI reports, IMU samples, moving-node positions) rebased to the wall clock, looped so the
//! stream never ends, and cut into batches (at most `batch` reports, none waiting longer than
//! `max_wait_s`). Used by `swarmloc load` and `swarmloc demo`; JSON field names are docs/API.md's.

use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::trace::Trace;

/// What a batch carries, hence where it is posted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Kind {
    /// `POST /api/v1/reports` (`"reports"` on the ingest socket).
    Reports,
    /// `POST /api/v1/imu` (`"imu"`).
    Imu,
    /// `POST /api/v1/nodes/{node}/positions` (`"node"` + `"positions"`).
    Positions { node: String },
}

impl Kind {
    /// The JSON key of the batch's array.
    pub fn key(&self) -> &'static str {
        match self {
            Kind::Reports => "reports",
            Kind::Imu => "imu",
            Kind::Positions { .. } => "positions",
        }
    }
}

/// One request's worth of data.
#[derive(Debug, Clone)]
pub struct Batch {
    pub kind: Kind,
    /// Unix time (s) at which the newest item of the batch is due: send it then, not before.
    pub due_unix: f64,
    /// Number of items in `items_json`.
    pub n: usize,
    /// The JSON array of the items, e.g. `[{"t":..,"uav":..,"node":..,"rssi_dbm":..}]`.
    pub items_json: String,
    /// For report batches: each UAV in the batch with the time of its oldest report in it.
    pub uav_first_t: Vec<(u32, f64)>,
    /// The stream the batch belongs to (`node/<name>` for a node's reports and positions, `imu`):
    /// batches of one stream are sent in order, one at a time (each node's stream is in time
    /// order, as the server's scheduler expects).
    pub stream: String,
    /// The batch's `until`: its stream has sent everything before this time.
    pub until: Option<f64>,
    /// The batch's `quiet` as a JSON array (the UAVs an IMU batch's `until` is also for).
    pub quiet_json: Option<String>,
}

impl Batch {
    /// The HTTP body: `{"<key>": [...]}`.
    pub fn http_body(&self) -> String {
        format!("{{\"{}\":{}{}}}", self.kind.key(), self.items_json, self.until_json())
    }

    fn until_json(&self) -> String {
        let Some(u) = self.until.filter(|u| u.is_finite()) else { return String::new() };
        match &self.quiet_json {
            Some(q) => format!(",\"until\":{u},\"quiet\":{q}"),
            None => format!(",\"until\":{u}"),
        }
    }

    /// The ingest WebSocket frame with sequence number `seq`.
    pub fn ws_frame(&self, seq: u64) -> String {
        match &self.kind {
            Kind::Positions { node } => {
                let node = serde_json::to_string(node).unwrap_or_else(|_| "\"\"".into());
                format!("{{\"seq\":{seq},\"node\":{node},\"positions\":{}{}}}", self.items_json, self.until_json())
            }
            k => format!("{{\"seq\":{seq},\"{}\":{}{}}}", k.key(), self.items_json, self.until_json()),
        }
    }
}

#[derive(Serialize)]
struct WireReport<'a> {
    t: f64,
    uav: &'a str,
    node: &'a str,
    rssi_dbm: f64,
}

#[derive(Serialize)]
struct WireImu<'a> {
    t: f64,
    uav: &'a str,
    vx: f64,
    vy: f64,
    vz: f64,
    alt: Option<f64>,
}

#[derive(Serialize)]
struct WirePos {
    t: f64,
    x: f64,
    y: f64,
    z: f64,
}

/// The current Unix time in seconds.
pub fn unix_now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// A looping, rebased view of a trace.
#[derive(Debug)]
pub struct Swarm {
    trace: Trace,
    /// unix time = trace time + `offset` + `lap` × `period`.
    offset: f64,
    period: f64,
    lap: u64,
    rssi_i: usize,
    imu_i: usize,
    pos_i: usize,
    batch: usize,
    max_wait_s: f64,
    /// Cut each report batch by node (one stream per node, the default) or not (one gateway).
    per_node: bool,
    /// Per node: seconds its clock runs ahead (added to its report and position times).
    clock_ahead_s: Vec<f64>,
    /// Every UAV's name as a JSON array.
    uavs_json: String,
}

impl Swarm {
    /// Rebase `trace` so that its first row is due at `start_unix`. `batch` ≥ 1 reports per
    /// batch, `max_wait_s` the longest a report waits for its batch to fill.
    pub fn new(mut trace: Trace, start_unix: f64, batch: usize, max_wait_s: f64) -> anyhow::Result<Self> {
        if trace.rssi.is_empty() {
            anyhow::bail!("the simulated trace has no RSSI reports");
        }
        trace.rssi.sort_by(|a, b| a.t.total_cmp(&b.t));
        trace.imu.sort_by(|a, b| a.t.total_cmp(&b.t));
        trace.node_track.sort_by(|a, b| a.t.total_cmp(&b.t));
        let times = trace.rssi.iter().map(|r| r.t).chain(trace.imu.iter().map(|r| r.t));
        let times = times.chain(trace.node_track.iter().map(|r| r.t));
        let (t0, t1) = times.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| (a.min(t), b.max(t)));
        if !(t0.is_finite() && t1.is_finite()) {
            anyhow::bail!("the simulated trace has non-finite times");
        }
        let n_uav = trace.uavs.len();
        let n_node = trace.nodes.len();
        if let Some(r) = trace.rssi.iter().find(|r| r.uav as usize >= n_uav || r.node as usize >= n_node) {
            anyhow::bail!("the simulated trace has a report of unknown UAV {} or node {}", r.uav, r.node);
        }
        let trace_uavs = trace.uavs.clone();
        // One mean report interval between the last row of a lap and the first of the next.
        let gap = ((t1 - t0) / trace.rssi.len() as f64).clamp(1e-3, 1.0);
        Ok(Self {
            trace,
            offset: start_unix - t0,
            period: (t1 - t0) + gap,
            lap: 0,
            rssi_i: 0,
            imu_i: 0,
            pos_i: 0,
            batch: batch.max(1),
            max_wait_s: max_wait_s.max(0.0),
            per_node: true,
            clock_ahead_s: vec![0.0; n_node],
            uavs_json: serde_json::to_string(&trace_uavs).unwrap_or_else(|_| "[]".into()),
        })
    }

    /// Send every node's reports as one stream (a single gateway relaying all nodes) instead of
    /// one stream per node.
    pub fn single_gateway(mut self) -> Self {
        self.per_node = false;
        self
    }

    /// Make node `ix`'s clock run `ahead_s` seconds ahead: its reports and positions carry
    /// times that much later than they were taken (sent on time).
    pub fn clock_ahead(mut self, ix: usize, ahead_s: f64) -> anyhow::Result<Self> {
        let slot = self.clock_ahead_s.get_mut(ix).ok_or_else(|| anyhow::anyhow!("no node {ix} in the trace"))?;
        *slot = ahead_s;
        Ok(self)
    }

    pub fn trace(&self) -> &Trace {
        &self.trace
    }

    /// Reports per second the trace carries (its offered rate in real time).
    pub fn report_rate(&self) -> f64 {
        self.trace.rssi.len() as f64 / self.period
    }

    fn unix(&self, t: f64) -> f64 {
        t + self.offset + self.lap as f64 * self.period
    }

    /// The next step's batches, in send order: the IMU samples due up to its time, the node
    /// positions older than its first report, then its reports (one batch per node with
    /// one stream per node, else one). All but the last are appended to `side`; the last is
    /// returned and paces the step (it is due with the step's reports).
    pub fn next(&mut self, side: &mut Vec<Batch>) -> Batch {
        if self.rssi_i >= self.trace.rssi.len() {
            // Flush the rest of this lap's IMU and positions, then start the next lap.
            self.side_until(f64::INFINITY, f64::INFINITY, side);
            self.lap += 1;
            self.rssi_i = 0;
            self.imu_i = 0;
            self.pos_i = 0;
        }
        let rows = &self.trace.rssi;
        let i0 = self.rssi_i;
        // A step also ends at the next node position, so that each position is sent between
        // the reports older and newer than it (a node's reports and positions are one stream,
        // in time order).
        let track = &self.trace.node_track;
        let next_pos = track[self.pos_i.min(track.len())..].iter().map(|p| p.t).find(|&t| t >= rows[i0].t);
        let t_limit = (rows[i0].t + self.max_wait_s).min(next_pos.unwrap_or(f64::INFINITY));
        let mut i1 = i0;
        while i1 < rows.len() && i1 - i0 < self.batch && rows[i1].t <= t_limit {
            i1 += 1;
        }
        let due_unix = self.unix(rows[i1 - 1].t);
        let groups: Vec<Option<u32>> = if self.per_node {
            let mut nodes: Vec<u32> = rows[i0..i1].iter().map(|r| r.node).collect();
            nodes.sort_unstable();
            nodes.dedup();
            nodes.into_iter().map(Some).collect()
        } else {
            vec![None]
        };
        let mut batches: Vec<Batch> = groups
            .into_iter()
            .map(|g| {
                let mut uav_first_t: Vec<(u32, f64)> = Vec::new();
                let mut wire = Vec::new();
                for r in rows[i0..i1].iter().filter(|r| g.is_none_or(|n| n == r.node)) {
                    let t = self.unix(r.t) + self.clock_ahead_s[r.node as usize];
                    if !uav_first_t.iter().any(|(u, _)| *u == r.uav) {
                        uav_first_t.push((r.uav, t));
                    }
                    wire.push(WireReport {
                        t,
                        uav: &self.trace.uavs[r.uav as usize],
                        node: &self.trace.nodes[r.node as usize].node,
                        rssi_dbm: r.rssi_dbm,
                    });
                }
                let stream =
                    g.map_or_else(|| "gateway".to_owned(), |n| format!("node/{}", self.trace.nodes[n as usize].node));
                let n = wire.len();
                // Everything of the stream up to the step's time has been sent (on its clock).
                let ahead = g.map_or(0.0, |n| self.clock_ahead_s[n as usize]);
                let until = wire.iter().map(|r| r.t).fold(due_unix + ahead, f64::max);
                let items_json = serde_json::to_string(&wire).unwrap_or_default();
                Batch {
                    kind: Kind::Reports,
                    due_unix,
                    n,
                    items_json,
                    uav_first_t,
                    stream,
                    until: Some(until),
                    quiet_json: None,
                }
            })
            .collect();
        self.rssi_i = i1;
        // Send order: the IMU up to the step's time, the node positions before the step's first
        // report (newer than every report sent so far), then the reports.
        self.side_until(rows[i1 - 1].t, rows[i0].t, side);
        let mut last = batches.pop().unwrap_or_else(|| Batch {
            kind: Kind::Reports,
            due_unix,
            n: 0,
            items_json: "[]".into(),
            uav_first_t: Vec::new(),
            stream: "gateway".into(),
            until: None,
            quiet_json: None,
        });
        side.extend(batches);
        // The returned batch paces the step: it is due with the step's reports.
        last.due_unix = last.due_unix.max(due_unix);
        last
    }

    /// IMU rows with trace time ≤ `t_end` and node positions with time < `pos_end` (all when
    /// infinite), as batches.
    fn side_until(&mut self, t_end: f64, pos_end: f64, side: &mut Vec<Batch>) {
        let imu = &self.trace.imu;
        let i0 = self.imu_i;
        let mut i1 = i0;
        while i1 < imu.len() && imu[i1].t <= t_end {
            i1 += 1;
        }
        // Every step tells where the IMU stream is, samples or not (`quiet`: all UAVs), so a fix
        // never waits for a UAV's next sample to know that nothing earlier is coming.
        if i1 > i0 || (t_end.is_finite() && !imu.is_empty()) {
            let wire: Vec<WireImu> = imu[i0..i1]
                .iter()
                .filter_map(|r| {
                    let uav = self.trace.uavs.get(r.uav as usize)?;
                    Some(WireImu { t: self.unix(r.t), uav, vx: r.vel[0], vy: r.vel[1], vz: r.vel[2], alt: r.alt })
                })
                .collect();
            side.push(Batch {
                kind: Kind::Imu,
                due_unix: if t_end.is_finite() { self.unix(t_end) } else { self.unix(imu[i1 - 1].t) },
                n: wire.len(),
                items_json: serde_json::to_string(&wire).unwrap_or_default(),
                uav_first_t: Vec::new(),
                stream: "imu".into(),
                until: Some(if t_end.is_finite() { self.unix(t_end) } else { self.unix(imu[i1 - 1].t) }),
                quiet_json: Some(self.uavs_json.clone()),
            });
            self.imu_i = i1;
        }
        let track = &self.trace.node_track;
        let p0 = self.pos_i;
        let mut p1 = p0;
        while p1 < track.len() && (track[p1].t < pos_end || pos_end == f64::INFINITY) {
            p1 += 1;
        }
        for (ix, spec) in self.trace.nodes.iter().enumerate() {
            let ahead = self.clock_ahead_s[ix];
            let wire: Vec<WirePos> = track[p0..p1]
                .iter()
                .filter(|r| r.id as usize == ix)
                .map(|r| WirePos { t: self.unix(r.t) + ahead, x: r.pos[0], y: r.pos[1], z: r.pos[2] })
                .collect();
            if let Some(last) = wire.last() {
                side.push(Batch {
                    kind: Kind::Positions { node: spec.node.clone() },
                    due_unix: last.t - ahead,
                    n: wire.len(),
                    items_json: serde_json::to_string(&wire).unwrap_or_default(),
                    uav_first_t: Vec::new(),
                    stream: format!("node/{}", spec.node),
                    // The node's report batch of the step says `until` (for both).
                    until: None,
                    quiet_json: None,
                });
            }
        }
        self.pos_i = p1;
    }
}

/// The `PUT /api/v1/nodes/{node}` body of every node of the trace: fixed nodes with their
/// position, moving nodes (those with a track) with `x, y, z: null`.
pub fn node_bodies(trace: &Trace) -> Vec<(String, serde_json::Value)> {
    trace
        .nodes
        .iter()
        .map(|n| {
            let (x, y, z) = match n.pos {
                Some([x, y, z]) => (Some(x), Some(y), Some(z)),
                None => (None, None, None),
            };
            let body = serde_json::json!({"x": x, "y": y, "z": z, "p0_dbm": n.p0_dbm, "gamma": n.gamma});
            (n.node.clone(), body)
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::NodeSpec;
    use crate::trace::{ImuRow, PosRow, RssiRow};

    /// A small hand-made trace: `uavs` UAVs heard by 3 nodes (node 2 moving) at 10 Hz for `secs`.
    pub(crate) fn tiny_trace(uavs: u32, secs: u32) -> Trace {
        let mut t = Trace {
            nodes: vec![
                NodeSpec { node: "a".into(), pos: Some([0.0, 0.0, 0.0]), p0_dbm: Some(-40.0), gamma: Some(2.0) },
                NodeSpec { node: "b".into(), pos: Some([50.0, 0.0, 0.0]), p0_dbm: None, gamma: None },
                NodeSpec { node: "m".into(), pos: None, p0_dbm: None, gamma: None },
            ],
            uavs: (0..uavs).map(|k| format!("uav-{}", k + 1)).collect(),
            ..Trace::default()
        };
        for step in 0..secs * 10 {
            let time = 100.0 + step as f64 / 10.0;
            for u in 0..uavs {
                for n in 0..3 {
                    t.rssi.push(RssiRow { t: time + 0.001 * n as f64, uav: u, node: n, rssi_dbm: -60.0 });
                }
                t.imu.push(ImuRow { t: time, uav: u, vel: [1.0, 0.0, 0.0], alt: Some(10.0) });
            }
            t.node_track.push(PosRow { t: time, id: 2, pos: [0.0, time, 0.0] });
        }
        t
    }

    /// One step's batches in send order, and the step's report batch (single gateway).
    fn step(s: &mut Swarm, all: &mut Vec<Batch>) -> Batch {
        let mut side = Vec::new();
        let last = s.next(&mut side);
        side.push(last.clone());
        let reports = side.iter().find(|b| b.kind == Kind::Reports).cloned().unwrap();
        assert_eq!(last.due_unix, reports.due_unix, "the step is paced by its reports");
        all.extend(side);
        reports
    }

    #[test]
    fn batches_cover_every_report_in_order_and_loop() {
        let trace = tiny_trace(2, 3); // 30 steps × 2 UAVs × 3 nodes = 180 reports
        let mut s = Swarm::new(trace, 1000.0, 50, 10.0).unwrap().single_gateway();
        let mut side = Vec::new();
        let mut n = 0;
        let mut last_due = f64::NEG_INFINITY;
        while n < 180 {
            let b = step(&mut s, &mut side);
            assert!(b.n <= 50 && b.n > 0);
            assert!(b.due_unix >= last_due);
            last_due = b.due_unix;
            let v: serde_json::Value = serde_json::from_str(&b.http_body()).unwrap();
            assert_eq!(v["reports"].as_array().unwrap().len(), b.n);
            assert_eq!(v["reports"][0]["uav"].as_str().unwrap().len(), 5);
            n += b.n;
        }
        assert_eq!(n, 180);
        assert!((1000.0..1003.1).contains(&last_due), "rebased to start at 1000: {last_due}");
        let imu: usize = side.iter().filter(|b| b.kind == Kind::Imu).map(|b| b.n).sum();
        assert_eq!(imu, 60, "every IMU row of the lap is sent");
        // The next lap continues after the first, later in time; its first step sends the
        // positions of the end of the first lap (they wait for a later step's reports).
        let b = step(&mut s, &mut side);
        let pos: usize = side.iter().filter(|b| matches!(b.kind, Kind::Positions { .. })).map(|b| b.n).sum();
        assert_eq!(pos, 30, "every node position of the lap is sent");
        let first = b.uav_first_t.iter().map(|(_, t)| *t).fold(f64::INFINITY, f64::min);
        assert!(first > last_due && first < last_due + 0.1, "lap 2 starts {first} just after lap 1 ends {last_due}");
    }

    #[test]
    fn max_wait_cuts_batches_at_low_rates() {
        let mut trace = tiny_trace(1, 2);
        trace.node_track.clear(); // positions also end a step (see the next test)
        let mut s = Swarm::new(trace, 0.0, 500, 0.1).unwrap().single_gateway();
        let b = step(&mut s, &mut Vec::new());
        // Reports at 100.0, 100.001, 100.002, then 100.1 (within the 0.1 s wait of the first),
        // 100.101 (beyond it): 4 reports, not the 500 the batch size would allow.
        assert_eq!(b.n, 4);
        let frame: serde_json::Value = serde_json::from_str(&b.ws_frame(7)).unwrap();
        assert_eq!(frame["seq"], 7);
        assert_eq!(frame["reports"].as_array().unwrap().len(), 4);
        assert_eq!(b.uav_first_t, vec![(0, 0.0)]);
    }

    #[test]
    fn per_node_streams_split_each_step_by_node_and_a_fast_clock_shifts_its_times() {
        let mut trace = tiny_trace(2, 2);
        trace.node_track.clear();
        let mut s = Swarm::new(trace, 0.0, 500, 0.1).unwrap().clock_ahead(1, 4.9).unwrap();
        let mut side = Vec::new();
        let last = s.next(&mut side);
        side.push(last);
        let order: Vec<(&str, &str)> = side.iter().map(|b| (b.kind.key(), b.stream.as_str())).collect();
        assert_eq!(order, vec![("imu", "imu"), ("reports", "node/a"), ("reports", "node/b"), ("reports", "node/m")]);
        let reports: Vec<&Batch> = side.iter().filter(|b| b.kind == Kind::Reports).collect();
        for b in &reports {
            let v: serde_json::Value = serde_json::from_str(&b.http_body()).unwrap();
            let items = v["reports"].as_array().unwrap();
            assert_eq!(items.len(), b.n);
            assert!(items.iter().all(|r| format!("node/{}", r["node"].as_str().unwrap()) == b.stream));
            let t0 = items[0]["t"].as_f64().unwrap();
            if b.stream == "node/b" {
                assert!((t0 - 4.901).abs() < 1e-9, "node b runs 4.9 s ahead: {t0}");
            } else {
                assert!(t0 < 0.1, "{t0}");
            }
            assert!(v["until"].as_f64().unwrap() >= items.iter().map(|r| r["t"].as_f64().unwrap()).fold(0.0, f64::max));
        }
        assert_eq!(reports.iter().map(|b| b.n).sum::<usize>(), 8, "4 steps of 0.1 s within the wait, 2 UAVs, 3 nodes");
        assert!(Swarm::new(tiny_trace(1, 1), 0.0, 1, 0.1).unwrap().clock_ahead(9, 1.0).is_err());
    }

    #[test]
    fn each_stream_is_sent_in_time_order_positions_among_reports() {
        // Node m moves: its positions (every 0.1 s) and its reports are one stream.
        let mut s = Swarm::new(tiny_trace(2, 3), 0.0, 500, 0.25).unwrap();
        let mut sent: Vec<Batch> = Vec::new();
        while sent.iter().filter(|b| b.kind == Kind::Reports).map(|b| b.n).sum::<usize>() < 180 {
            let last = s.next(&mut sent);
            sent.push(last);
        }
        let mut newest: std::collections::HashMap<String, f64> = Default::default();
        let mut positions = 0;
        for b in &sent {
            let v: serde_json::Value = serde_json::from_str(&b.http_body()).unwrap();
            let items = v[b.kind.key()].as_array().unwrap();
            positions += usize::from(matches!(b.kind, Kind::Positions { .. })) * items.len();
            for it in items {
                let t = it["t"].as_f64().unwrap();
                let n = newest.entry(b.stream.clone()).or_insert(f64::NEG_INFINITY);
                assert!(t >= *n, "stream {} goes back from {} to {t}", b.stream, *n);
                *n = t;
            }
            if let Some(u) = b.until {
                let n = newest.entry(b.stream.clone()).or_insert(f64::NEG_INFINITY);
                assert!(u >= *n);
                *n = u;
            }
        }
        assert!(positions >= 25, "positions were sent: {positions}");
    }

    #[test]
    fn nodes_register_with_null_position_when_moving() {
        let bodies = node_bodies(&tiny_trace(1, 1));
        assert_eq!(bodies[0].1["x"], 0.0);
        assert_eq!(bodies[0].1["gamma"], 2.0);
        assert!(bodies[2].1["x"].is_null() && bodies[2].1["z"].is_null());
    }
}
