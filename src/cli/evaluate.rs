//! `swarmloc evaluate`: replay a trace causally through each method and score it against truth
//! (`crate::eval`; docs/TRACE_FORMAT.md "Scoring").

use std::io::IsTerminal as _;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::engine::{EngineConfig, GammaMode, MethodKind};
use crate::estimation::params::NoiseParams;
use crate::eval::{self, EvalOptions, nodes_file, report};

/// Options of `swarmloc evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// Trace folder (docs/TRACE_FORMAT.md) with a truth.csv to score against.
    #[arg(value_name = "TRACE")]
    pub trace: PathBuf,

    /// Methods to run, comma-separated (default: all): baseline, ls, ekf-white, ekf-colored,
    /// ekf-colored-imu, tight.
    #[arg(long, env = "SWARMLOC_EVALUATE_METHODS", value_delimiter = ',', value_name = "A,B,..")]
    pub methods: Vec<MethodKind>,

    /// A nodes.csv (e.g. from `swarmloc calibrate`) whose p0_dbm and gamma replace the trace's.
    #[arg(long, env = "SWARMLOC_EVALUATE_NODES", value_name = "FILE")]
    pub nodes: Option<PathBuf>,

    /// Path-loss exponent: `fixed` (from nodes.csv) or `adaptive` (damped Gauss–Newton, docs/METHOD.md
    /// eq. 24–29).
    #[arg(long, env = "SWARMLOC_EVALUATE_GAMMA", default_value = "fixed", value_name = "fixed|adaptive")]
    pub gamma: GammaMode,

    /// Truth is given to the methods as GPS for the first N seconds (GPS worked, then failed);
    /// scoring starts after them.
    #[arg(long, env = "SWARMLOC_EVALUATE_CALIBRATE_SECONDS", default_value_t = 0.0, value_name = "N")]
    pub calibrate_seconds: f64,

    /// Rate of the fix grid (Hz): every UAV's fix is requested at t = k/R as soon as the stream
    /// passes t.
    #[arg(long, env = "SWARMLOC_EVALUATE_FIX_RATE_HZ", default_value_t = 10.0, value_name = "R")]
    pub fix_rate_hz: f64,

    /// Print the result as JSON on stdout (no table, no progress bar).
    #[arg(long, env = "SWARMLOC_EVALUATE_JSON")]
    pub json: bool,

    /// Write ranges.csv, positions.csv, cdf.svg and tracks.svg into this folder.
    #[arg(long, env = "SWARMLOC_EVALUATE_OUT", value_name = "DIR")]
    pub out: Option<PathBuf>,

    /// White RSS noise σv (dB) [default: the engine's, see README "Noise parameters"].
    #[arg(long, env = "SWARMLOC_EVALUATE_SIGMA_V_DB", value_name = "DB")]
    pub sigma_v_db: Option<f64>,

    /// Stationary σφ (dB) of the Gauss–Markov shadowing.
    #[arg(long, env = "SWARMLOC_EVALUATE_SIGMA_PHI_DB", value_name = "DB")]
    pub sigma_phi_db: Option<f64>,

    /// Correlation time T (s) of the shadowing.
    #[arg(long, env = "SWARMLOC_EVALUATE_TAU_S", value_name = "S")]
    pub tau_s: Option<f64>,

    /// Range random-walk intensity q_d (m²/s).
    #[arg(long, env = "SWARMLOC_EVALUATE_Q_D", value_name = "M2_PER_S")]
    pub q_d: Option<f64>,

    /// Tuning of the `tight` filter as a JSON object of `TightParams` fields, the others at their
    /// defaults, e.g. `{"self_calibrate": false}`.
    #[arg(long, env = "SWARMLOC_EVALUATE_TIGHT", value_name = "JSON")]
    pub tight: Option<String>,

    /// Priors and drift of the node channel estimates as a JSON object of `ChannelPrior`
    /// fields, e.g. `{"unknown_p0_sigma_db": 6}`.
    #[arg(long, env = "SWARMLOC_EVALUATE_CHANNEL_PRIOR", value_name = "JSON")]
    pub channel_prior: Option<String>,

    /// Worker threads (default: the available cores, at most one per method).
    #[arg(long, env = "SWARMLOC_EVALUATE_THREADS", value_name = "N")]
    pub threads: Option<usize>,
}

/// The noise parameters: defaults with the given overrides (each must be finite and positive).
pub fn noise_params(
    sigma_v_db: Option<f64>,
    sigma_phi_db: Option<f64>,
    tau_s: Option<f64>,
    q_d: Option<f64>,
) -> anyhow::Result<NoiseParams> {
    let mut n = NoiseParams::default();
    for (flag, v, slot) in [
        ("--sigma-v-db", sigma_v_db, &mut n.sigma_v_db),
        ("--sigma-phi-db", sigma_phi_db, &mut n.sigma_phi_db),
        ("--tau-s", tau_s, &mut n.tau_s),
        ("--q-d", q_d, &mut n.q_d),
    ] {
        if let Some(v) = v {
            anyhow::ensure!(v.is_finite() && v > 0.0, "{flag} must be a positive number, not {v}");
            *slot = v;
        }
    }
    Ok(n)
}

pub fn run(args: EvaluateArgs) -> anyhow::Result<()> {
    let noise = noise_params(args.sigma_v_db, args.sigma_phi_db, args.tau_s, args.q_d)?;
    let mut trace = crate::trace::load(&args.trace)?;
    if let Some(path) = &args.nodes {
        let file_nodes = nodes_file::read_nodes_file(path)?;
        nodes_file::apply_calibration(&mut trace.nodes, &file_nodes, &path.display().to_string())?;
    }
    let methods = if args.methods.is_empty() { MethodKind::ALL.to_vec() } else { args.methods.clone() };
    let mut engine = EngineConfig { gamma: args.gamma, noise, ..EngineConfig::default() };
    super::serve::apply_filter_json(&mut engine, args.tight.as_deref(), args.channel_prior.as_deref())?;
    let opts = EvalOptions {
        methods,
        engine,
        calibrate_seconds: args.calibrate_seconds,
        fix_rate_hz: args.fix_rate_hz,
        record: args.out.is_some(),
        threads: args.threads,
    };
    let stream = eval::input_stream(&trace, opts.calibrate_seconds)?;
    let total = (stream.inputs.len() * opts.methods.len()) as u64;
    let bar = if args.json || !std::io::stderr().is_terminal() {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(total);
        if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:40}] {percent}% {elapsed_precise} eta {eta}") {
            b.set_style(style.progress_chars("=> "));
        }
        b.set_message(format!("evaluating {} method(s)", opts.methods.len()));
        b
    };
    let ev = eval::evaluate_stream(&trace, &stream, &opts, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    for w in warnings(&ev, stream.t_end) {
        eprintln!("evaluate: warning: {w}");
    }
    if let Some(dir) = &args.out {
        report::write_out(dir, &trace, &ev).with_context(|| format!("writing results to {}", dir.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report::to_json(&ev))?);
    } else {
        print!("{}", report::table(&ev));
        if let Some(dir) = &args.out {
            println!("wrote ranges.csv, positions.csv, cdf.svg, tracks.svg to {}", dir.display());
        }
    }
    Ok(())
}

/// What a reader of the result must be told: nothing left to score, or a method that never
/// produced a scored fix (with why, from its no-fix reasons).
fn warnings(ev: &eval::Evaluation, t_end: f64) -> Vec<String> {
    let mut out = Vec::new();
    if ev.calibrate_until >= t_end {
        out.push(format!(
            "the GPS period ends at t = {:.3} s, at or after the trace's last input (t = {t_end:.3} s): nothing is scored",
            ev.calibrate_until
        ));
        return out;
    }
    for m in &ev.methods {
        if m.scores.position.n == 0 {
            let c = &m.scores.no_fix;
            out.push(format!(
                "{}: no scored fix (fix requests without a fix: too few links {}, singular geometry {}, not converged {}, \
                 not initialised {}, numerical {}, unavailable {})",
                m.method, c.too_few_links, c.singular_geometry, c.not_converged, c.not_initialised, c.numerical, c.unavailable
            ));
        }
    }
    out
}
