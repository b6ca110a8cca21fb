//! In-test flight simulator and scorer for the `tight` tests (independent of `swarmloc simulate`):
//! nodes near the ground, one UAV on a smooth 3-D path, log-distance channel with per-node P0 and
//! γ, Gauss–Markov shadowing per link, white noise, occasional deep fades, integer dBm, packet
//! loss, IMU velocity with a random-walk bias, barometric altitude with an offset.
#![allow(dead_code)]

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use swarmloc::engine::{Engine, EngineConfig, Input, MethodKind};
use swarmloc::estimation::params::NoiseParams;
use swarmloc::model::NodeSpec;

#[derive(Debug, Clone)]
pub struct SimCfg {
    pub seed: u64,
    pub nodes: usize,
    pub duration_s: f64,
    pub rate_hz: f64,
    pub sigma_v_db: f64,
    pub sigma_phi_db: f64,
    pub tau_s: f64,
    /// Deep fades: probability per report, depth uniform in [fade_min_db, fade_min_db + fade_extra_db].
    pub fade_prob: f64,
    pub fade_min_db: f64,
    pub fade_extra_db: f64,
    pub loss: f64,
    pub quantise: bool,
    /// IMU velocity: rate (Hz, 0 = none), white σ (m/s), bias random walk (m/s/√s), initial bias.
    pub imu_hz: f64,
    pub imu_sigma: f64,
    pub imu_bias_walk: f64,
    pub imu_bias0: Vector3<f64>,
    /// Barometric altitude offset (m), None = no baro.
    pub baro_offset: Option<f64>,
    /// Node layout: "ring" (ground ring of radius `ring_m`, heights 0–3 m) or "line" (collinear).
    pub layout: &'static str,
    /// Radius of the "ring" layout (m). Default 35.
    pub ring_m: f64,
    /// One more node at this height over the ring's centre (a mast or a hovering relay), after
    /// the others. Default none.
    pub relay_z: Option<f64>,
    pub speed_scale: f64,
}

impl Default for SimCfg {
    fn default() -> Self {
        Self {
            seed: 1,
            nodes: 8,
            duration_s: 120.0,
            rate_hz: 10.0,
            sigma_v_db: 3.0,
            sigma_phi_db: 2.0,
            tau_s: 20.0,
            fade_prob: 0.0,
            fade_min_db: 10.0,
            fade_extra_db: 15.0,
            loss: 0.02,
            quantise: true,
            imu_hz: 0.0,
            imu_sigma: 0.1,
            imu_bias_walk: 0.0,
            imu_bias0: Vector3::zeros(),
            baro_offset: None,
            layout: "ring",
            ring_m: 35.0,
            relay_z: None,
            speed_scale: 1.0,
        }
    }
}

impl SimCfg {
    pub fn noiseless(mut self) -> Self {
        self.sigma_v_db = 0.0;
        self.sigma_phi_db = 0.0;
        self.fade_prob = 0.0;
        self.loss = 0.0;
        self.quantise = false;
        self
    }
}

pub struct Sim {
    pub cfg: SimCfg,
    pub specs: Vec<NodeSpec>,
    /// Inputs in time order, UAV index 0, node index = position in `specs`.
    pub inputs: Vec<Input>,
}

/// The true UAV position at `t`: a smooth loop at 5–8 m/s, 10–20 m above the ground.
pub fn truth(t: f64, speed_scale: f64) -> Vector3<f64> {
    let w = 0.2 * speed_scale;
    Vector3::new(25.0 * (w * t).cos(), 18.0 * (1.3 * w * t).sin(), 15.0 + 5.0 * (0.7 * w * t).sin())
}

pub fn simulate(cfg: SimCfg) -> Sim {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let std = Normal::new(0.0, 1.0).unwrap();
    let mut fade_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xfade);
    let mut specs = Vec::new();
    for j in 0..cfg.nodes {
        let pos = match cfg.layout {
            "line" => [-30.0 + 60.0 * j as f64 / (cfg.nodes.max(2) - 1) as f64, 5.0, 1.0],
            _ => {
                let a = std::f64::consts::TAU * j as f64 / cfg.nodes as f64 + rng.random_range(-0.2..0.2);
                [cfg.ring_m * a.cos(), cfg.ring_m * a.sin(), rng.random_range(0.0..3.0)]
            }
        };
        specs.push(NodeSpec {
            node: format!("n{j}"),
            pos: Some(pos),
            p0_dbm: Some(-40.0 + rng.random_range(-3.0..3.0)),
            gamma: Some(2.0 + rng.random_range(-0.2..0.2)),
        });
    }
    if let Some(z) = cfg.relay_z {
        specs.push(NodeSpec {
            node: "relay".into(),
            pos: Some([0.0, 0.0, z]),
            p0_dbm: Some(-40.0 + rng.random_range(-3.0..3.0)),
            gamma: Some(2.0 + rng.random_range(-0.2..0.2)),
        });
    }
    let dt = 1.0 / cfg.rate_hz;
    let (a, q) = ((-dt / cfg.tau_s).exp(), cfg.sigma_phi_db * (1.0 - (-2.0 * dt / cfg.tau_s).exp()).sqrt());
    let mut phi: Vec<f64> = (0..specs.len()).map(|_| cfg.sigma_phi_db * std.sample(&mut rng)).collect();
    let mut inputs = Vec::new();
    let steps = (cfg.duration_s * cfg.rate_hz) as usize;
    let imu_every = if cfg.imu_hz > 0.0 { (cfg.rate_hz / cfg.imu_hz).round().max(1.0) as usize } else { 0 };
    let mut bias = cfg.imu_bias0;
    for k in 0..steps {
        let t0 = k as f64 * dt;
        let p = truth(t0, cfg.speed_scale);
        for (j, s) in specs.iter().enumerate() {
            phi[j] = a * phi[j] + q * std.sample(&mut rng);
            if rng.random::<f64>() < cfg.loss {
                continue;
            }
            let t = t0 + 0.001 * j as f64;
            let pt = truth(t, cfg.speed_scale);
            let r = Vector3::from(s.pos.unwrap());
            let d = (pt - r).norm();
            let mut y = s.p0_dbm.unwrap() - 10.0 * s.gamma.unwrap() * d.log10()
                + phi[j]
                + cfg.sigma_v_db * std.sample(&mut rng);
            // Fades drawn from their own stream, so a run with and without fades shares the rest.
            let (u, depth) = (fade_rng.random::<f64>(), fade_rng.random::<f64>());
            if u < cfg.fade_prob {
                y -= cfg.fade_min_db + cfg.fade_extra_db * depth;
            }
            if cfg.quantise {
                y = y.round();
            }
            inputs.push(Input::Rssi { t, uav: 0, node: j as u32, rssi_dbm: y });
        }
        if imu_every > 0 && k % imu_every == 0 {
            let h = 1e-4;
            let vel = (truth(t0 + h, cfg.speed_scale) - truth(t0 - h, cfg.speed_scale)) / (2.0 * h);
            let noise = Vector3::from_fn(|_, _| cfg.imu_sigma * std.sample(&mut rng));
            let alt = cfg.baro_offset.map(|o| p.z + o + 0.3 * std.sample(&mut rng));
            inputs.push(Input::Imu { t: t0 + 0.0095, uav: 0, vel: vel + bias + noise, alt });
            let walk = cfg.imu_bias_walk * (imu_every as f64 * dt).sqrt();
            bias += Vector3::from_fn(|_, _| walk * std.sample(&mut rng));
        }
    }
    inputs.sort_by(|a, b| a.t().total_cmp(&b.t()));
    Sim { cfg, specs, inputs }
}

/// The engine configuration matched to the simulator's noise (σ floored at 0.3 dB).
pub fn config(cfg: &SimCfg) -> EngineConfig {
    let mut c = config_inner(cfg);
    if let Ok(v) = std::env::var("TIGHT_PROBE_ADR") {
        c.tight.adaptive_r = v == "1";
    }
    if let Ok(v) = std::env::var("TIGHT_PROBE_GATE") {
        c.tight.fade_gate_sigma = v.parse().unwrap();
    }
    if let Ok(v) = std::env::var("TIGHT_PROBE_FH") {
        c.tight.fade_huber_sigma = v.parse().unwrap();
    }
    c
}

fn config_inner(cfg: &SimCfg) -> EngineConfig {
    EngineConfig {
        method: MethodKind::Tight,
        noise: NoiseParams {
            sigma_v_db: cfg.sigma_v_db.max(0.3),
            sigma_phi_db: cfg.sigma_phi_db.max(0.3),
            tau_s: cfg.tau_s,
            ..NoiseParams::default()
        },
        ..EngineConfig::default()
    }
}

/// One scored fix.
#[derive(Debug, Clone, Copy)]
pub struct Scored {
    pub t: f64,
    pub pos: Vector3<f64>,
    pub cov: Matrix3<f64>,
    pub err: f64,
    pub nees: f64,
}

/// Replay `inputs` through an engine with `config`, asking a fix every 0.1 s (after the inputs up
/// to that time); returns the fixes (or their failure reasons as `None`) paired with truth.
pub fn run(sim: &Sim, config: EngineConfig, inputs: &[Input]) -> Vec<(f64, Option<Scored>)> {
    let mut e = Engine::new(config, &sim.specs).unwrap();
    assert_eq!(e.uav_ix("u0"), 0);
    let mut out = Vec::new();
    let mut i = 0;
    let end = sim.cfg.duration_s;
    let mut k = 1;
    loop {
        let tq = k as f64 * 0.1;
        if tq > end {
            break;
        }
        while i < inputs.len() && inputs[i].t() <= tq {
            e.push(&inputs[i]).unwrap();
            i += 1;
        }
        let s = e.fix(0, tq).ok().map(|f| {
            let d = f.pos - truth(tq, sim.cfg.speed_scale);
            let nees = f.cov.try_inverse().map(|ci| (d.transpose() * ci * d)[0]).unwrap_or(f64::INFINITY);
            assert!(f.pos.iter().all(|v| v.is_finite()) && f.cov.iter().all(|v| v.is_finite()));
            Scored { t: tq, pos: f.pos, cov: f.cov, err: d.norm(), nees }
        });
        out.push((tq, s));
        k += 1;
    }
    out
}

pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// (p80 error, mean NEES, availability) of the fixes after `warmup` s.
pub fn score(fixes: &[(f64, Option<Scored>)], warmup: f64) -> (f64, f64, f64) {
    let after: Vec<_> = fixes.iter().filter(|(t, _)| *t >= warmup).collect();
    let ok: Vec<Scored> = after.iter().filter_map(|(_, s)| *s).collect();
    assert!(!ok.is_empty(), "no fixes after {warmup} s");
    let mut errs: Vec<f64> = ok.iter().map(|s| s.err).collect();
    let nees = ok.iter().map(|s| s.nees).sum::<f64>() / ok.len() as f64;
    (quantile(&mut errs, 0.8), nees, ok.len() as f64 / after.len() as f64)
}

/// Plain baseline (invert each sample, 1 s moving mean of the distance per link, Gauss–Newton
/// least-squares multilateration from the node centroid lifted 10 m): p80 error after `warmup`.
pub fn baseline_p80(sim: &Sim, warmup: f64) -> f64 {
    let n = sim.specs.len();
    let mut hist: Vec<Vec<(f64, f64)>> = vec![Vec::new(); n];
    let mut errs = Vec::new();
    let mut i = 0;
    let nodes: Vec<Vector3<f64>> = sim.specs.iter().map(|s| Vector3::from(s.pos.unwrap())).collect();
    let centroid = nodes.iter().sum::<Vector3<f64>>() / n as f64;
    let mut k = 1;
    while k as f64 * 0.1 <= sim.cfg.duration_s {
        let tq = k as f64 * 0.1;
        k += 1;
        while i < sim.inputs.len() && sim.inputs[i].t() <= tq {
            if let Input::Rssi { t, node, rssi_dbm, .. } = sim.inputs[i] {
                let s = &sim.specs[node as usize];
                let d = 10f64.powf((s.p0_dbm.unwrap() - rssi_dbm) / (10.0 * s.gamma.unwrap()));
                hist[node as usize].push((t, d));
            }
            i += 1;
        }
        let mut ranges = Vec::new();
        for (j, h) in hist.iter().enumerate() {
            let w: Vec<f64> = h.iter().filter(|(t, _)| tq - t <= 1.0).map(|(_, d)| *d).collect();
            if !w.is_empty() {
                ranges.push((nodes[j], w.iter().sum::<f64>() / w.len() as f64));
            }
        }
        if ranges.len() < 4 || tq < warmup {
            continue;
        }
        let mut p = centroid + Vector3::new(0.0, 0.0, 10.0);
        for _ in 0..30 {
            let mut a = Matrix3::zeros();
            let mut b = Vector3::zeros();
            for (r, d) in &ranges {
                let diff = p - r;
                let dist = diff.norm().max(0.1);
                let u = diff / dist;
                a += u * u.transpose();
                b += u * (d - dist);
            }
            match (a + Matrix3::identity() * 1e-6).try_inverse() {
                Some(ai) => p += ai * b,
                None => break,
            }
        }
        errs.push((p - truth(tq, sim.cfg.speed_scale)).norm());
    }
    quantile(&mut errs, 0.8)
}
