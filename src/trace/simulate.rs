//! The flight simulator: a pure, deterministic function from a [`SimConfig`] (seed included) to a
//! [`Trace`]. It implements the channel of docs/METHOD.md eq. 4–5 with the first-order Gauss–Markov
//! shadowing of eq. 8–11, discretised exactly:
//!
//! ```text
//! y = P0_j − 10·(γ_j + δγ_ij(t))·log10 d_ij(t) + φ_ij(t) + v − fade,   then rounded to whole dBm
//! φ(n) = a·φ(n−1) + w2,  a = e^{−Δ/T},  Var[w2] = σφ²(1 − a²),   φ(0) ~ N(0, σφ²)
//! ```
//!
//! with `v ~ N(0, σv²)` white, `δγ` a slow Gauss–Markov drift of the exponent per link, one-sided
//! deep fades, packet loss and a sensitivity floor. UAVs fly smooth random-waypoint paths
//! (`flight.rs`); each broadcasts at `rate_hz` and every node hears every broadcast unless it is
//! lost; with `clock_jitter_s` each report's timestamp carries a node clock error, and with
//! `node_links_hz` the ground nodes also hear each other. The IMU reports velocity with a
//! random-walk bias and white noise, and a barometric altitude with a constant offset and white
//! noise. Truth is sampled on its own grid.
//!
//! Every random draw is made whether or not its outcome is used (a packet that is lost still
//! draws its noise), and each UAV has its own random streams for motion, channel and IMU, so
//! changing one parameter (say σφ or T in a sweep) changes only what that parameter drives:
//! runs of a sweep share their trajectories, losses and white noise.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use thiserror::Error;

use super::flight::{Flight, FlightLimits, Orbit};
use super::{ImuRow, PosRow, RssiRow, Trace};
use crate::estimation::channel::Channel;
use crate::model::NodeSpec;

pub use super::sim_config::SimConfig;

/// A simulation that cannot be run: an invalid setting, or an outcome that is not a trace.
#[derive(Debug, Error)]
pub enum SimError {
    #[error("invalid simulation setting `{field}`: {problem}")]
    Invalid { field: &'static str, problem: String },
    #[error(
        "UAV {uav} was never heard by any node (every report lost or below the sensitivity floor); \
         shrink the area, raise the power or lower the losses"
    )]
    Unheard { uav: usize },
}

/// Round to 10⁻⁶ (µs, µm, µm/s, µdB): far below anything measured, and it keeps the trace
/// files short and fast to parse while `write` → `load` stays exact.
fn micro(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

fn micro3(p: [f64; 3]) -> [f64; 3] {
    p.map(micro)
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// An independent random stream of `seed`: stream 0 lays out the nodes, then 8 per UAV.
fn stream(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// One exact Gauss–Markov step of length `dt` (docs/METHOD.md eq. 8–11).
fn gauss_markov(x: f64, dt: f64, sigma: f64, tau_s: f64, rng: &mut ChaCha8Rng) -> f64 {
    let a = (-dt / tau_s).exp();
    a * x + sigma * (1.0 - a * a).max(0.0).sqrt() * normal(rng)
}

/// Where the reference nodes are and what their channels are.
struct Layout {
    specs: Vec<NodeSpec>,
    /// True P0 and nominal γ of each node.
    channel: Vec<Channel>,
    orbit: Option<Orbit>,
}

impl Layout {
    fn new(cfg: &SimConfig) -> Layout {
        let mut rng = stream(cfg.seed, 0);
        let n_ground = cfg.nodes - usize::from(cfg.moving_node);
        let half = cfg.area_m / 2.0;
        let mut specs = Vec::with_capacity(cfg.nodes);
        let mut channel = Vec::with_capacity(cfg.nodes);
        for j in 0..cfg.nodes {
            let p0 = micro(cfg.p0_dbm + cfg.p0_spread_db * normal(&mut rng));
            let gamma = micro((cfg.gamma + cfg.gamma_spread * normal(&mut rng)).max(1.0));
            let angle = std::f64::consts::FRAC_PI_4
                + std::f64::consts::TAU * (j as f64 + 0.1 * rng.random_range(-1.0..1.0)) / n_ground.max(1) as f64;
            let radius = half * std::f64::consts::SQRT_2 * rng.random_range(0.9..1.0);
            let z = rng.random_range(cfg.node_height_min_m..=cfg.node_height_max_m);
            let (name, pos) = if j < n_ground {
                (format!("gnd-{:02}", j + 1), Some(micro3([radius * angle.cos(), radius * angle.sin(), z])))
            } else {
                ("relay".to_string(), None)
            };
            let (p0_dbm, g) = if cfg.calibrated { (Some(p0), Some(gamma)) } else { (None, None) };
            specs.push(NodeSpec { node: name, pos, p0_dbm, gamma: g });
            channel.push(Channel::new(p0, gamma));
        }
        let orbit = cfg.moving_node.then(|| Orbit {
            radius_m: 0.4 * half,
            alt_m: cfg.relay_alt_m,
            speed_mps: cfg.relay_speed_mps,
            phase_rad: rng.random_range(0.0..std::f64::consts::TAU),
        });
        Layout { specs, channel, orbit }
    }

    fn position(&self, j: usize, t: f64) -> [f64; 3] {
        match (self.specs[j].pos, &self.orbit) {
            (Some(p), _) => p,
            (None, Some(o)) => o.position(t),
            (None, None) => [0.0; 3],
        }
    }
}

/// Simulate a flight. Deterministic: the same `cfg` (seed included) gives the same trace.
pub fn simulate(cfg: &SimConfig) -> Result<Trace, SimError> {
    cfg.validate()?;
    let layout = Layout::new(cfg);
    let n_uav = cfg.uavs;
    let n_node = cfg.nodes;
    let per_uav_reports = (cfg.duration_s * cfg.rate_hz) as usize + 1;
    let mut rssi = Vec::with_capacity(n_uav * n_node * per_uav_reports);
    let mut imu = Vec::new();
    let mut truth = Vec::new();
    let limits = FlightLimits {
        half_side_m: cfg.area_m / 2.0,
        alt_min_m: cfg.alt_min_m,
        alt_max_m: cfg.alt_max_m,
        speed_min_mps: cfg.speed_min_mps,
        speed_max_mps: cfg.speed_max_mps,
        accel_max_mps2: cfg.accel_max_mps2,
    };

    for i in 0..n_uav {
        let base = 1 + 8 * i as u64;
        let (mut fly_rng, mut ch_rng, mut imu_rng, mut clock_rng) = (
            stream(cfg.seed, base),
            stream(cfg.seed, base + 1),
            stream(cfg.seed, base + 2),
            stream(cfg.seed, base + 3),
        );
        let mut flight = Flight::new(limits, &mut fly_rng);
        let uav = i as u32;
        let phase = ch_rng.random_range(0.0..1.0 / cfg.rate_hz);
        let mut phi: Vec<f64> = (0..n_node).map(|_| cfg.sigma_phi_db * normal(&mut ch_rng)).collect();
        let mut dgamma: Vec<f64> = (0..n_node).map(|_| cfg.gamma_drift * normal(&mut ch_rng)).collect();
        let mut bias = [0.0; 3].map(|_: f64| cfg.imu_bias_mps * normal(&mut imu_rng));
        let baro_offset = cfg.baro_offset_m * normal(&mut imu_rng);

        let (mut kb, mut ki, mut kt) = (0u64, 0u64, 0u64);
        let mut last_b: Option<f64> = None;
        let mut last_i: Option<f64> = None;
        loop {
            let tb = micro(phase + kb as f64 / cfg.rate_hz);
            let ti = if cfg.imu { micro(ki as f64 / cfg.imu_rate_hz) } else { f64::INFINITY };
            let tt = micro(kt as f64 / cfg.truth_rate_hz);
            let t = tb.min(ti).min(tt);
            if t > cfg.duration_s {
                break;
            }
            flight.advance_to(t, &mut fly_rng);
            if tt == t {
                truth.push(PosRow { t, id: uav, pos: micro3(flight.pos) });
                kt += 1;
            }
            if ti == t {
                let dt = last_i.map_or(0.0, |l| t - l);
                let walk = cfg.imu_bias_walk * dt.sqrt();
                for b in bias.iter_mut() {
                    *b += walk * normal(&mut imu_rng);
                }
                let vel = std::array::from_fn(|k| flight.vel[k] + bias[k] + cfg.imu_noise_mps * normal(&mut imu_rng));
                let baro = flight.pos[2] + baro_offset + cfg.baro_noise_m * normal(&mut imu_rng);
                imu.push(ImuRow { t, uav, vel: micro3(vel), alt: cfg.baro.then_some(micro(baro)) });
                last_i = Some(t);
                ki += 1;
            }
            if tb == t {
                let dt = last_b.map_or(0.0, |l| t - l);
                for j in 0..n_node {
                    if dt > 0.0 {
                        phi[j] = gauss_markov(phi[j], dt, cfg.sigma_phi_db, cfg.tau_s, &mut ch_rng);
                        dgamma[j] = gauss_markov(dgamma[j], dt, cfg.gamma_drift, cfg.gamma_drift_tau_s, &mut ch_rng);
                    }
                    let white = cfg.sigma_v_db * normal(&mut ch_rng);
                    let (u_fade, fade_depth) = (ch_rng.random::<f64>(), ch_rng.random_range(0.0..=1.0));
                    let u_loss = ch_rng.random::<f64>();
                    let node_pos = layout.position(j, t);
                    let d = (0..3).map(|k| (flight.pos[k] - node_pos[k]).powi(2)).sum::<f64>().sqrt();
                    let ch = layout.channel[j];
                    let mut y = Channel::new(ch.p0_dbm, ch.gamma + dgamma[j]).rssi(d) + phi[j] + white;
                    if u_fade < cfg.fade_prob {
                        y -= cfg.fade_min_db + (cfg.fade_max_db - cfg.fade_min_db) * fade_depth;
                    }
                    y = if cfg.quantize { y.round() } else { micro(y) };
                    // Drawn only with jitter on, from its own stream: traces without jitter are
                    // unchanged, and a jitter sweep keeps every other draw.
                    let t_report = if cfg.clock_jitter_s > 0.0 {
                        micro((t + cfg.clock_jitter_s * normal(&mut clock_rng)).max(0.0))
                    } else {
                        t
                    };
                    if y >= cfg.sensitivity_dbm && u_loss >= cfg.loss_prob {
                        rssi.push(RssiRow { t: t_report, uav, node: j as u32, rssi_dbm: y });
                    }
                }
                last_b = Some(t);
                kb += 1;
            }
        }
    }

    let mut node_track = Vec::new();
    if let Some(o) = &layout.orbit {
        let j = (n_node - 1) as u32;
        let mut k = 0u64;
        loop {
            let t = micro(k as f64 / cfg.track_rate_hz);
            if t > cfg.duration_s {
                break;
            }
            node_track.push(PosRow { t, id: j, pos: micro3(o.position(t)) });
            k += 1;
        }
    }

    // One time-ordered stream; UAVs renumbered in order of first appearance in rssi (as `load`).
    rssi.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.uav.cmp(&b.uav)));
    imu.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.uav.cmp(&b.uav)));
    truth.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.id.cmp(&b.id)));
    let mut renumber = vec![u32::MAX; n_uav];
    let mut next = 0u32;
    for r in &rssi {
        if renumber[r.uav as usize] == u32::MAX {
            renumber[r.uav as usize] = next;
            next += 1;
        }
    }
    if let Some(uav) = renumber.iter().position(|&k| k == u32::MAX) {
        return Err(SimError::Unheard { uav });
    }
    rssi.iter_mut().for_each(|r| r.uav = renumber[r.uav as usize]);
    imu.iter_mut().for_each(|r| r.uav = renumber[r.uav as usize]);
    truth.iter_mut().for_each(|r| r.id = renumber[r.id as usize]);
    let mut uavs: Vec<String> = (1..=n_uav).map(|k| format!("uav-{k:02}")).collect();

    // Ground nodes hearing each other: "UAV" n_uav + k is ground node k sending.
    if cfg.node_links_hz > 0.0 {
        let mut rng = stream(cfg.seed, 1 + 8 * n_uav as u64);
        let ground: Vec<usize> = (0..n_node).filter(|&j| layout.specs[j].pos.is_some()).collect();
        let mut rows = Vec::new();
        for (k, &tx) in ground.iter().enumerate() {
            uavs.push(layout.specs[tx].node.clone());
            for &rx in ground.iter().filter(|&&rx| rx != tx) {
                let phi = cfg.sigma_phi_db * normal(&mut rng);
                let (a, b) = (layout.position(tx, 0.0), layout.position(rx, 0.0));
                let d = (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
                let mut step = 0u64;
                loop {
                    let t = micro((step as f64 + rng.random_range(0.0..1.0)) / cfg.node_links_hz);
                    if t > cfg.duration_s {
                        break;
                    }
                    let white = cfg.sigma_v_db * normal(&mut rng);
                    let mut y = layout.channel[rx].rssi(d) + phi + white;
                    y = if cfg.quantize { y.round() } else { micro(y) };
                    if y >= cfg.sensitivity_dbm {
                        rows.push(RssiRow { t, uav: (n_uav + k) as u32, node: rx as u32, rssi_dbm: y });
                    }
                    step += 1;
                }
            }
        }
        rssi.extend(rows);
        rssi.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.uav.cmp(&b.uav)));
    }

    let meta = serde_json::json!({
        "generator": "swarmloc simulate",
        "version": env!("CARGO_PKG_VERSION"),
        "config": cfg,
    });
    Ok(Trace {
        dir: Default::default(),
        nodes: layout.specs,
        uavs,
        node_track,
        rssi,
        imu,
        truth,
        gps: Vec::new(),
        meta,
    })
}
