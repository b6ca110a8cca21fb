//! `swarmloc evaluate`: replay a trace causally through each method and score it against truth
//! (`crate::eval`; docs/TRACE_FORMAT.md "Scoring").

use std::io::IsTerminal as _;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::serve::EngineArgs;
use crate::engine::MethodKind;
use crate::eval::{self, EvalOptions, nodes_file, report};

/// Options of `swarmloc evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// Trace folder (docs/TRACE_FORMAT.md) with a truth.csv to score against.
    #[arg(value_name = "TRACE")]
    pub trace: PathBuf,

    /// Methods to run, comma-separated (default: all).
    #[arg(long, env = "SWARMLOC_EVALUATE_METHODS", value_enum, value_delimiter = ',', value_name = "A,B,..")]
    pub methods: Vec<MethodKind>,

    /// A nodes.csv (e.g. from `swarmloc calibrate`) whose p0_dbm and gamma replace the trace's.
    #[arg(long, env = "SWARMLOC_EVALUATE_NODES", value_name = "FILE")]
    pub nodes: Option<PathBuf>,

    /// Truth is given to the methods as GPS for the first N seconds (GPS worked, then failed);
    /// scoring starts after them.
    #[arg(long, env = "SWARMLOC_EVALUATE_CALIBRATE_SECONDS", default_value_t = 0.0, value_name = "N")]
    pub calibrate_seconds: f64,

    /// The engine and scheduler options of `serve` (its flags, read from `SWARMLOC_EVALUATE_<FLAG>`).
    #[command(flatten)]
    pub engine: EngineArgs,

    /// Print the result as JSON on stdout (no table, no progress bar).
    #[arg(long, env = "SWARMLOC_EVALUATE_JSON")]
    pub json: bool,

    /// Write ranges.csv, positions.csv (each estimate with the truth, its error and whether it is
    /// scored), cdf.svg and tracks.svg into this folder.
    #[arg(long, env = "SWARMLOC_EVALUATE_OUT", value_name = "DIR")]
    pub out: Option<PathBuf>,

    /// Which of the --out files to write, comma-separated (default: all).
    #[arg(
        long,
        env = "SWARMLOC_EVALUATE_OUT_FILES",
        value_enum,
        value_delimiter = ',',
        value_name = "A,B,..",
        requires = "out"
    )]
    pub out_files: Vec<report::OutFile>,

    /// Write every N-th row of each link (ranges.csv) and of each UAV (positions.csv): a long
    /// swarm flight at 10 Hz writes hundreds of MB otherwise. Scores use every row regardless.
    #[arg(long, env = "SWARMLOC_EVALUATE_OUT_EVERY", default_value_t = 1, value_name = "N", value_parser = clap::value_parser!(u32).range(1..), requires = "out")]
    pub out_every: u32,

    /// Worker threads (default: the available cores, at most one per method).
    #[arg(long, env = "SWARMLOC_EVALUATE_THREADS", value_name = "N")]
    pub threads: Option<usize>,
}

pub(crate) fn run(args: EvaluateArgs) -> anyhow::Result<()> {
    let mut trace = crate::trace::load(&args.trace)?;
    if let Some(path) = &args.nodes {
        let file_nodes = nodes_file::read_nodes_file(path)?;
        nodes_file::apply_calibration(&mut trace.nodes, &file_nodes, &path.display().to_string())?;
    }
    let methods = if args.methods.is_empty() { MethodKind::ALL.to_vec() } else { args.methods.clone() };
    // The method is replaced by each of `methods` in turn.
    let engine = args.engine.config(MethodKind::Tight)?;
    let opts = EvalOptions {
        methods,
        engine,
        calibrate_seconds: args.calibrate_seconds,
        schedule: args.engine.schedule()?,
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
    if let Some(dir) = &args.out {
        let out = report::OutOptions {
            files: if args.out_files.is_empty() { report::OutFile::ALL.to_vec() } else { args.out_files.clone() },
            every: args.out_every as usize,
        };
        // The bar goes on through the writing, which takes seconds on a long swarm flight.
        bar.set_length(total + out.rows(&ev));
        bar.set_message(format!("writing to {}", dir.display()));
        report::write_out(dir, &trace, &ev, &out, &|n| bar.inc(n))
            .with_context(|| format!("writing results to {}", dir.display()))?;
        bar.finish_and_clear();
        eprintln!("evaluate: wrote {} to {}", out.file_names().join(", "), dir.display());
    }
    bar.finish_and_clear();
    for w in warnings(&ev, stream.t_end) {
        eprintln!("evaluate: warning: {w}");
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report::to_json(&ev))?);
    } else {
        print!("{}", report::table(&ev));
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
