//! The replay and scoring against whatever methods have landed: causality, determinism, the JSON
//! shape, and scoring on a case whose answer is known.

mod common;

use swarmloc::engine::{EngineConfig, MethodKind};
use swarmloc::eval::{self, EvalOptions, Recorder, input_stream, replay, report};

fn opts() -> EvalOptions {
    EvalOptions { calibrate_seconds: 5.0, ..EvalOptions::default() }
}

#[test]
fn every_method_is_causal() {
    let full = common::synth_trace(2, 6, 5.0, 40.0, 1);
    for cut in [12.34, 27.0] {
        let part = common::truncate(&full, cut);
        for method in MethodKind::ALL {
            let config = EngineConfig { method, ..EngineConfig::default() };
            let run = |tr: &swarmloc::trace::Trace| {
                let s = input_stream(tr, 5.0).unwrap();
                let mut rec = Recorder::default();
                replay(tr, &s, &config, &swarmloc::engine::schedule::ScheduleConfig::default(), &mut rec, &|_| {})
                    .unwrap();
                (rec, s.t_end)
            };
            let (a, _) = run(&full);
            // Not vacuous: the method does produce fixes and ranges on this trace.
            assert!(a.fixes.iter().any(|f| f.2.is_ok()), "{method}: no fix at all");
            assert!(!a.ranges.is_empty() || method == MethodKind::Tight, "{method}: no range estimate");
            let (b, t_end_part) = run(&part);
            let before = |t: f64| t <= t_end_part;
            let ra: Vec<_> = a.ranges.iter().filter(|r| before(r.t)).collect();
            let rb: Vec<_> = b.ranges.iter().collect();
            assert_eq!(ra, rb, "{method}: range estimates up to {cut} changed when later data were removed");
            let fa: Vec<_> = a.fixes.iter().filter(|f| before(f.0)).collect();
            let fb: Vec<_> = b.fixes.iter().collect();
            assert!(!fb.is_empty());
            assert_eq!(fa, fb, "{method}: fixes up to {cut} changed when later data were removed");
        }
    }
}

fn without_timing(mut v: serde_json::Value) -> serde_json::Value {
    for (_, m) in v["methods"].as_object_mut().unwrap() {
        let m = m.as_object_mut().unwrap();
        m.remove("reports_per_s");
        m.remove("wall_s");
    }
    v
}

#[test]
fn every_method_is_deterministic() {
    let tr = common::synth_trace(3, 5, 5.0, 30.0, 2);
    let o = EvalOptions { record: true, ..opts() };
    let a = eval::evaluate(&tr, &o, &|_| {}).unwrap();
    let b = eval::evaluate(&tr, &EvalOptions { threads: Some(1), ..o.clone() }, &|_| {}).unwrap();
    assert_eq!(without_timing(report::to_json(&a)), without_timing(report::to_json(&b)));
    for (x, y) in a.methods.iter().zip(&b.methods) {
        assert_eq!(x.ranges, y.ranges, "{}", x.method);
        assert_eq!(x.fixes, y.fixes, "{}", x.method);
    }
}

#[test]
fn json_has_the_documented_shape() {
    let tr = common::synth_trace(1, 4, 5.0, 20.0, 3);
    let ev = eval::evaluate(&tr, &opts(), &|_| {}).unwrap();
    common::assert_shape(&report::to_json(&ev), &MethodKind::ALL);
}

#[test]
fn scoring_of_a_perfect_range_sink_is_zero() {
    // Score truth itself through the Scorer: every error must be 0 and availability 1.
    use swarmloc::engine::schedule::ScheduleSink;
    use swarmloc::engine::{Fix, RangeEstimate};
    use swarmloc::eval::{Scorer, TruthTable};
    let tr = common::synth_trace(1, 3, 5.0, 10.0, 4);
    let truth = TruthTable::new(&tr);
    let mut sc = Scorer::new(&truth, 1, 2.0, false);
    for r in &tr.rssi {
        let Some(d) = truth.distance(r.uav, r.node, r.t) else { continue };
        sc.range(&RangeEstimate { t: r.t, uav: r.uav, node: r.node, d_m: d, sigma_m: 1.0 });
    }
    let mut k = 0;
    while k as f64 / 10.0 <= 9.8 {
        let t = k as f64 / 10.0;
        let pos = truth.uav_at(0, t).unwrap();
        let fix = Fix {
            t,
            uav: 0,
            pos,
            cov: nalgebra::Matrix3::identity(),
            links: 3,
            gdop: 1.0,
            method: MethodKind::Ls,
            velocity: None,
        };
        sc.fix(t, 0, &Ok(fix));
        k += 1;
    }
    let (s, _, _) = sc.finish();
    assert!(s.range.n > 50 && s.range.p95_m.unwrap() < 1e-9, "{:?}", s.range);
    assert!(s.position.n > 50 && s.position.rmse_m.unwrap() < 1e-9);
    assert_eq!(s.availability, Some(1.0));
    assert_eq!(s.nees_mean, Some(0.0));
}
