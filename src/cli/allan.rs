//! `swarmloc allan`: Allan deviation of the channel-model residual per link and pooled, with χ²
//! intervals (docs/METHOD.md eq. 6–7), and the fit of σv, σφ and T (eq. 8–11); `crate::eval::noise`.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::Args;

use crate::eval::noise::{self, LinkNoise};
use crate::eval::{calibration, figures, nodes_file};

/// Options of `swarmloc allan`.
#[derive(Debug, Args)]
pub struct AllanArgs {
    /// Trace folder with truth.csv (residuals need the true distance).
    #[arg(value_name = "TRACE")]
    pub trace: PathBuf,

    /// A nodes.csv with p0_dbm and gamma (from `swarmloc calibrate`). Without it the trace's
    /// nodes.csv is used, and nodes it leaves uncalibrated are fitted on this same trace.
    #[arg(long, env = "SWARMLOC_ALLAN_NODES", value_name = "FILE")]
    pub nodes: Option<PathBuf>,

    /// Write allan.csv and allan.svg into this folder.
    #[arg(long, env = "SWARMLOC_ALLAN_OUT", value_name = "DIR")]
    pub out: Option<PathBuf>,

    /// Confidence level of the χ² intervals.
    #[arg(long, env = "SWARMLOC_ALLAN_CONFIDENCE", default_value_t = 0.95, value_name = "P")]
    pub confidence: f64,

    /// Print the analysis as JSON instead of a table.
    #[arg(long, env = "SWARMLOC_ALLAN_JSON")]
    pub json: bool,
}

fn row(l: &LinkNoise) -> String {
    let link = format!("{}/{}", l.uav, l.node);
    match &l.fit {
        Ok(f) => format!(
            "{:<34} {:>8} {:>8.3} {:>7.2} {:>7.2} {:>7.2} {:>9.3}{}",
            link,
            l.n,
            l.dt_s,
            l.residual_sd_db,
            f.sigma_v,
            f.sigma_phi,
            f.tau_s,
            if f.t_at_bound { "  (T at search bound: not identified)" } else { "" }
        ),
        Err(e) => format!("{:<34} {:>8} {:>8.3} {:>7.2}  no fit: {e}", link, l.n, l.dt_s, l.residual_sd_db),
    }
}

fn csv(a: &noise::NoiseAnalysis) -> String {
    let mut s = String::from("uav,node,m,tau_s,adev_db,adev_lo_db,adev_hi_db,dof,fit_adev_db\n");
    for l in std::iter::once(&a.pooled).chain(&a.links) {
        for p in &l.points {
            let fit = match &l.fit {
                Ok(f) => crate::estimation::allan::fit::model_avar(
                    p.tau_s,
                    l.dt_s,
                    f.sigma_v.powi(2),
                    f.sigma_phi.powi(2),
                    f.tau_s,
                )
                .sqrt()
                .to_string(),
                Err(_) => String::new(),
            };
            writeln!(
                s,
                "{},{},{},{},{},{},{},{},{}",
                l.uav,
                l.node,
                p.m,
                p.tau_s,
                p.adev(),
                p.lo.sqrt(),
                p.hi.sqrt(),
                p.dof,
                fit
            )
            .ok();
        }
    }
    s
}

/// Smallest σφ written to `noise.toml` (the filters' Gauss–Markov state needs a positive variance).
const MIN_SIGMA_PHI_DB: f64 = 0.1;

/// The pooled fit as a config file (`crate::config`) for `evaluate --config` and `serve --config`.
/// The between-places line of the summary.
fn places_line(p: &calibration::PlaceShadowing) -> String {
    format!(
        "between places: σ {:.2} dB over {} places ({} node–cell means, {} m cells of the true position): \
         shadowing that is constant at a static place, so the fit over time above cannot see it; a target \
         moving through these places meets it as coloured noise",
        p.sigma_db,
        p.places,
        p.node_cells,
        calibration::CLUSTER_CELL_M
    )
}

fn noise_toml(
    trace: &std::path::Path,
    f: &crate::estimation::allan::fit::NoiseFit,
    places: Option<&calibration::PlaceShadowing>,
) -> String {
    let mut s = format!(
        "# Noise parameters fitted by `swarmloc allan {}` (pooled over every link).\n\
         # Use: swarmloc evaluate TRACE --config noise.toml (or serve --config noise.toml).\n",
        trace.display()
    );
    if f.t_at_bound {
        s.push_str("# T hit the edge of its search range: it is not identified by these data.\n");
    }
    // The filters need a positive σφ; a fit of (almost) no coloured noise is written as the floor.
    let sigma_phi = f.sigma_phi.max(MIN_SIGMA_PHI_DB);
    if sigma_phi > f.sigma_phi {
        writeln!(
            s,
            "# Fitted σφ = {:.3} dB: no coloured noise found; written as the floor {MIN_SIGMA_PHI_DB} dB.",
            f.sigma_phi
        )
        .ok();
    }
    if let Some(p) = places {
        writeln!(s, "# {}.", places_line(p)).ok();
    }
    for table in ["evaluate", "serve"] {
        writeln!(
            s,
            "\n[{table}]\nsigma-v-db = {:.3}\nsigma-phi-db = {:.3}\ntau-s = {:.3}",
            f.sigma_v, sigma_phi, f.tau_s
        )
        .ok();
    }
    s
}

pub(crate) fn run(args: AllanArgs) -> anyhow::Result<()> {
    let mut trace = crate::trace::load(&args.trace)?;
    if let Some(path) = &args.nodes {
        let file_nodes = nodes_file::read_nodes_file(path)?;
        nodes_file::apply_calibration(&mut trace.nodes, &file_nodes, &path.display().to_string())?;
    }
    let nodes = if trace.nodes.iter().all(|n| n.p0_dbm.is_some() && n.gamma.is_some()) {
        trace.nodes.clone()
    } else {
        if !args.json {
            eprintln!("note: fitting P0 and γ of uncalibrated nodes on this same trace");
        }
        let cal = calibration::calibrate_trace(&trace)?;
        let fitted = calibration::calibrated_nodes(&trace, &cal);
        trace
            .nodes
            .iter()
            .zip(fitted)
            .map(|(n, f)| if n.p0_dbm.is_some() && n.gamma.is_some() { n.clone() } else { f })
            .collect()
    };
    let residuals = calibration::link_residuals(&trace, &nodes)?;
    let analysis = noise::analyse(&trace, &residuals, args.confidence)?;
    let places = calibration::place_shadowing(&trace, &nodes)?;
    if args.json {
        let mut v = serde_json::to_value(&analysis)?;
        v["between_places"] = serde_json::to_value(places)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let header = format!(
            "{:<34} {:>8} {:>8} {:>7} {:>7} {:>7} {:>9}",
            "link (uav/node)", "n", "Δ (s)", "sd dB", "σv dB", "σφ dB", "T (s)"
        );
        println!("pooled over every link (this fit goes into noise.toml):\n{header}\n{}", row(&analysis.pooled));
        if let Some(p) = &places {
            println!("{}", places_line(p));
        }
        println!("\nper link:\n{header}");
        for l in &analysis.links {
            println!("{}", row(l));
        }
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let (c, s) = (dir.join("allan.csv"), dir.join("allan.svg"));
        std::fs::write(&c, csv(&analysis)).map_err(|e| anyhow::anyhow!("{}: {e}", c.display()))?;
        std::fs::write(&s, figures::allan_svg(&analysis)).map_err(|e| anyhow::anyhow!("{}: {e}", s.display()))?;
        eprintln!("allan: wrote {} and {}", c.display(), s.display());
        if let Ok(fit) = &analysis.pooled.fit {
            let n = dir.join("noise.toml");
            std::fs::write(&n, noise_toml(&args.trace, fit, places.as_ref()))
                .map_err(|e| anyhow::anyhow!("{}: {e}", n.display()))?;
            eprintln!("allan: wrote {} (use it with --config for evaluate and serve)", n.display());
        }
    }
    Ok(())
}
