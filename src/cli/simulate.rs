//! `swarmloc simulate OUT`: run the flight simulator (`trace::simulate`, docs/METHOD.md eq. 4–11) on a
//! preset, with any flag overriding the preset's value, and write the trace folder.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};

use crate::trace::simulate::{SimConfig, simulate};

/// Starting point of the settings; every other option overrides one of its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    /// The paper's set-up: one UAV, four corner nodes, 2.462 GHz at 5 dBm, range < 60 m, 10 Hz.
    Paper,
    /// A small swarm: 4 UAVs, 5 ground nodes and a relay UAV, 120 s at 10 Hz over 150 m.
    Swarm,
}

/// Options of `swarmloc simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Folder to write the trace into (created if missing; files of the format are replaced).
    #[arg(value_name = "OUT_DIR")]
    pub out: PathBuf,
    /// Preset to start from; the flags below override its values, and the written trace.json
    /// records every value used.
    #[arg(long, env = "SWARMLOC_SIMULATE_PRESET", value_enum, default_value_t = Preset::Swarm)]
    pub preset: Preset,
    /// Overrides of the preset's values (boxed: keeps the `Command` enum small).
    #[command(flatten)]
    pub set: Box<SimOverrides>,
}

/// Options that override one value of the preset each.
#[derive(Debug, Args)]
pub struct SimOverrides {
    /// Number of UAVs.
    #[arg(long, env = "SWARMLOC_SIMULATE_UAVS")]
    pub uavs: Option<usize>,
    /// Number of reference nodes, the moving relay included.
    #[arg(long, env = "SWARMLOC_SIMULATE_NODES")]
    pub nodes: Option<usize>,
    /// Flight length in seconds.
    #[arg(long, env = "SWARMLOC_SIMULATE_DURATION", value_name = "S")]
    pub duration: Option<f64>,
    /// Broadcast rate of each UAV in Hz (every node hears every broadcast unless it is lost).
    #[arg(long, env = "SWARMLOC_SIMULATE_RATE", value_name = "HZ")]
    pub rate: Option<f64>,
    /// Random seed: the same seed and settings give the same trace.
    #[arg(long, env = "SWARMLOC_SIMULATE_SEED", value_name = "K")]
    pub seed: Option<u64>,
    /// White RSS noise σv per report (dB). Like `--sigma-phi-db` and `--tau-s`, this is the
    /// simulated truth; `evaluate`'s options of the same name (and environment variable) are the
    /// filter's assumption — set them per subcommand (`[simulate]` table) in a config file.
    #[arg(long, env = "SWARMLOC_SIMULATE_SIGMA_V_DB", value_name = "X")]
    pub sigma_v_db: Option<f64>,
    /// Stationary standard deviation σφ of the Gauss–Markov shadowing per link (dB).
    #[arg(long, env = "SWARMLOC_SIMULATE_SIGMA_PHI_DB", value_name = "X")]
    pub sigma_phi_db: Option<f64>,
    /// Correlation time T of the shadowing (s).
    #[arg(long, env = "SWARMLOC_SIMULATE_TAU_S", value_name = "X")]
    pub tau_s: Option<f64>,
    /// Mean path-loss exponent γ of the nodes (not `--gamma`: that is evaluate's
    /// `fixed|adaptive` choice, and both would read `SWARMLOC_GAMMA`).
    #[arg(long, env = "SWARMLOC_SIMULATE_PATH_LOSS_EXPONENT", value_name = "X")]
    pub path_loss_exponent: Option<f64>,
    /// Stationary standard deviation of the slow drift of γ on each link (0 = none).
    #[arg(long, env = "SWARMLOC_SIMULATE_GAMMA_DRIFT", value_name = "X")]
    pub gamma_drift: Option<f64>,
    /// Standard deviation of a node's P0 about `--p0-dbm` (dB): unit-to-unit differences.
    #[arg(long, env = "SWARMLOC_SIMULATE_P0_SPREAD_DB", value_name = "X")]
    pub p0_spread_db: Option<f64>,
    /// Standard deviation of a node's γ about `--path-loss-exponent`.
    #[arg(long, env = "SWARMLOC_SIMULATE_GAMMA_SPREAD", value_name = "X")]
    pub gamma_spread: Option<f64>,
    /// Correlation time of the drift of γ (s).
    #[arg(long, env = "SWARMLOC_SIMULATE_GAMMA_DRIFT_TAU_S", value_name = "S")]
    pub gamma_drift_tau_s: Option<f64>,
    /// Standard deviation of each report's timestamp error (s): node clock jitter.
    #[arg(long, env = "SWARMLOC_SIMULATE_CLOCK_JITTER_S", value_name = "S")]
    pub clock_jitter_s: Option<f64>,
    /// Rate (Hz) at which every ground node hears every other one (node-to-node reports; 0 = none).
    #[arg(long, env = "SWARMLOC_SIMULATE_NODE_LINKS_HZ", value_name = "HZ")]
    pub node_links_hz: Option<f64>,
    /// Mean RSS at 1 m of the nodes (dBm).
    #[arg(long, env = "SWARMLOC_SIMULATE_P0_DBM", value_name = "X", allow_negative_numbers = true)]
    pub p0_dbm: Option<f64>,
    /// Side of the square flight area (m).
    #[arg(long, env = "SWARMLOC_SIMULATE_AREA", value_name = "M")]
    pub area: Option<f64>,
    /// Probability that a report is in a deep (one-sided) fade.
    #[arg(long, env = "SWARMLOC_SIMULATE_FADE_PROB", value_name = "P")]
    pub fade_prob: Option<f64>,
    /// Probability that a report is lost.
    #[arg(long, env = "SWARMLOC_SIMULATE_LOSS_PROB", value_name = "P")]
    pub loss_prob: Option<f64>,
    /// IMU rate (Hz).
    #[arg(long, env = "SWARMLOC_SIMULATE_IMU_RATE", value_name = "HZ")]
    pub imu_rate: Option<f64>,
    /// Rate of the truth rows (Hz).
    #[arg(long, env = "SWARMLOC_SIMULATE_TRUTH_RATE", value_name = "HZ")]
    pub truth_rate: Option<f64>,
    /// Make the last node a relay UAV that knows its position (writes node_track.csv).
    #[arg(long, env = "SWARMLOC_SIMULATE_MOVING_NODE", conflicts_with = "no_moving_node")]
    pub moving_node: bool,
    /// No moving node: every node stands on the ground.
    #[arg(long, env = "SWARMLOC_SIMULATE_NO_MOVING_NODE")]
    pub no_moving_node: bool,
    /// Leave the barometric altitude (`alt` of imu.csv) empty.
    #[arg(long, env = "SWARMLOC_SIMULATE_NO_BARO")]
    pub no_baro: bool,
    /// Write no imu.csv at all (no velocity, no altitude).
    #[arg(long, env = "SWARMLOC_SIMULATE_NO_IMU")]
    pub no_imu: bool,
    /// Leave p0_dbm and gamma empty in nodes.csv (an uncalibrated deployment).
    #[arg(long, env = "SWARMLOC_SIMULATE_UNCALIBRATED")]
    pub uncalibrated: bool,
    /// Report RSS as floats instead of whole dBm.
    #[arg(long, env = "SWARMLOC_SIMULATE_NO_QUANTIZE")]
    pub no_quantize: bool,
}

impl SimulateArgs {
    /// The preset with every given option applied.
    pub fn config(&self) -> SimConfig {
        let mut c = match self.preset {
            Preset::Paper => SimConfig::paper(),
            Preset::Swarm => SimConfig::default(),
        };
        let o = &self.set;
        macro_rules! set {
            ($($arg:ident => $field:ident),* $(,)?) => { $(if let Some(v) = o.$arg { c.$field = v; })* };
        }
        set!(uavs => uavs, nodes => nodes, duration => duration_s, rate => rate_hz, seed => seed,
             sigma_v_db => sigma_v_db, sigma_phi_db => sigma_phi_db, tau_s => tau_s, path_loss_exponent => gamma,
             gamma_drift => gamma_drift, p0_dbm => p0_dbm, p0_spread_db => p0_spread_db,
             gamma_spread => gamma_spread, gamma_drift_tau_s => gamma_drift_tau_s, clock_jitter_s => clock_jitter_s, node_links_hz => node_links_hz, area => area_m, fade_prob => fade_prob,
             loss_prob => loss_prob, imu_rate => imu_rate_hz, truth_rate => truth_rate_hz);
        if o.moving_node {
            c.moving_node = true;
        }
        if o.no_moving_node {
            c.moving_node = false;
        }
        c.baro &= !o.no_baro;
        c.imu &= !o.no_imu;
        c.calibrated &= !o.uncalibrated;
        c.quantize &= !o.no_quantize;
        c
    }
}

pub(crate) fn run(args: SimulateArgs) -> anyhow::Result<()> {
    let cfg = args.config();
    let trace = simulate(&cfg).context("simulating")?;
    crate::trace::write(&args.out, &trace).context("writing the trace")?;
    let broadcasts = cfg.uavs as f64 * cfg.nodes as f64 * (cfg.duration_s * cfg.rate_hz).floor().max(1.0);
    // Node-to-node rows carry a node's name in the `uav` column (UAV indices from `cfg.uavs` on).
    let node_link_rows = trace.rssi.iter().filter(|r| r.uav as usize >= cfg.uavs).count();
    let uav_rows = trace.rssi.len() - node_link_rows;
    eprintln!(
        "simulate: wrote {} ({:?} preset, seed {}): {} UAV(s), {} node(s){}, {} s at {} Hz: {} RSSI reports \
         ({:.1} % of broadcasts){}, {} IMU rows, {} truth rows",
        args.out.display(),
        args.preset,
        cfg.seed,
        cfg.uavs,
        trace.nodes.len(),
        if cfg.moving_node { " incl. 1 moving" } else { "" },
        cfg.duration_s,
        cfg.rate_hz,
        uav_rows,
        100.0 * uav_rows as f64 / broadcasts,
        if node_link_rows > 0 { format!(" and {node_link_rows} node-to-node reports") } else { String::new() },
        trace.imu.len(),
        trace.truth.len(),
    );
    Ok(())
}
