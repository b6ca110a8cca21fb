//! Measurement helper (ignored by default): evaluates `tight` on a trace folder with tuning from
//! environment variables, printing position p50/p80/p95 and NEES. Used to tune on the
//! calibration traces only (never on the scored ones), e.g.
//! `TRACE=data/kolakowski-robot-calibration NODES=/tmp/k.csv QH=0.5 cargo test --release --test tight_trace_probe -- --ignored --nocapture`

use std::path::Path;

use swarmloc::engine::{EngineConfig, MethodKind};
use swarmloc::eval::{self, EvalOptions, nodes_file};

fn env_f(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|s| s.parse().ok())
}

#[test]
#[ignore]
fn probe_trace() {
    let Ok(dir) = std::env::var("TRACE") else { return };
    let mut trace = swarmloc::trace::load(Path::new(&dir)).unwrap();
    if let Ok(n) = std::env::var("NODES") {
        let file_nodes = nodes_file::read_nodes_file(Path::new(&n)).unwrap();
        nodes_file::apply_calibration(&mut trace.nodes, &file_nodes, &n).unwrap();
    }
    let mut engine = EngineConfig::default();
    let t = &mut engine.tight;
    for (name, slot) in [
        ("QH", &mut t.accel_psd_h),
        ("QV", &mut t.accel_psd_v),
        ("GATE", &mut t.fade_gate_sigma),
        ("HUBER", &mut t.huber_high_sigma),
        ("FH", &mut t.fade_huber_sigma),
        ("Q2", &mut t.consistency_chi2),
        ("CHK", &mut t.consistency_check_s),
        ("BOFF", &mut t.baro_offset_sigma_m),
        ("IMUB", &mut t.imu_bias_sigma_mps),
        ("IVEL", &mut t.init_vel_sigma_mps),
    ] {
        if let Some(v) = env_f(name) {
            *slot = v;
        }
    }
    if let Some(v) = env_f("ADR") {
        t.adaptive_r = v > 0.0;
    }
    if let Some(v) = env_f("ADRN") {
        t.adaptive_r_reports = v;
    }
    if let Some(v) = env_f("SO") {
        t.second_order = v > 0.0;
    }
    if let Some(v) = env_f("GROUND") {
        t.ground_z_m = (v > -1e6).then_some(v);
    }
    for (name, slot) in [
        ("SV", &mut engine.noise.sigma_v_db),
        ("SPHI", &mut engine.noise.sigma_phi_db),
        ("TAU", &mut engine.noise.tau_s),
    ] {
        if let Some(v) = env_f(name) {
            *slot = v;
        }
    }
    let methods = match std::env::var("METHODS") {
        Ok(m) => m.split(',').map(|s| s.parse().unwrap()).collect(),
        Err(_) => vec![MethodKind::Tight],
    };
    let opts = EvalOptions {
        methods,
        engine,
        calibrate_seconds: env_f("CAL").unwrap_or(0.0),
        threads: Some(1),
        ..EvalOptions::default()
    };
    let ev = eval::evaluate(&trace, &opts, &|_| {}).unwrap();
    for m in &ev.methods {
        let p = &m.scores.position;
        println!(
            "{}: position p50 {:.2} p80 {:.2} p95 {:.2} n {} availability {:.3} NEES {:.2}",
            m.method,
            p.p50_m.unwrap_or(f64::NAN),
            p.p80_m.unwrap_or(f64::NAN),
            p.p95_m.unwrap_or(f64::NAN),
            p.n,
            m.scores.availability.unwrap_or(f64::NAN),
            m.scores.nees_mean.unwrap_or(f64::NAN)
        );
    }
}
