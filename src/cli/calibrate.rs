//! `swarmloc calibrate`: least-squares P0 and γ per node from RSSI and true distance (docs/METHOD.md
//! eq. 4–5, `crate::estimation::calibrate`), with standard errors; writes a nodes.csv.

use std::path::PathBuf;

use clap::Args;

use crate::eval::{calibration, nodes_file};

/// Options of `swarmloc calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Trace folder with truth.csv (the UAVs' true positions give the true distances).
    #[arg(value_name = "TRACE")]
    pub trace: PathBuf,

    /// Write the nodes with the fitted p0_dbm and gamma to this nodes.csv (for `evaluate --nodes`).
    #[arg(long, env = "SWARMLOC_CALIBRATE_OUT", value_name = "NODES_CSV")]
    pub out: Option<PathBuf>,

    /// Print the fits as JSON instead of a table.
    #[arg(long, env = "SWARMLOC_CALIBRATE_JSON")]
    pub json: bool,
}

pub(crate) fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    let trace = crate::trace::load(&args.trace)?;
    let cal = calibration::calibrate_trace(&trace)?;
    let failed: Vec<&str> = cal.iter().filter(|c| c.fit.is_err()).map(|c| c.node.as_str()).collect();
    if args.json {
        let nodes: Vec<serde_json::Value> = cal
            .iter()
            .map(|c| match &c.fit {
                Ok(f) => serde_json::json!({ "node": c.node, "fit": f }),
                Err(e) => serde_json::json!({ "node": c.node, "error": e.to_string() }),
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "trace": args.trace, "nodes": nodes }))?);
    } else {
        println!(
            "{:<14} {:>8} {:>7} {:>13} {:>18} {:>14} {:>8}",
            "node", "n", "places", "d range (m)", "P0 ± se (dBm)", "γ ± se", "σ (dB)"
        );
        for c in &cal {
            match &c.fit {
                Ok(f) => println!(
                    "{:<14} {:>8} {:>7} {:>6.2}–{:<6.2} {:>9.2} ± {:<6.2} {:>6.3} ± {:<5.3} {:>8.2}",
                    c.node,
                    f.n,
                    f.clusters,
                    f.d_min_m,
                    f.d_max_m,
                    f.p0_dbm,
                    f.se_p0_db,
                    f.gamma,
                    f.se_gamma,
                    f.sigma_db
                ),
                Err(e) => println!("{:<14} error: {e}", c.node),
            }
        }
    }
    if let Some(path) = &args.out {
        let nodes = calibration::calibrated_nodes(&trace, &cal);
        nodes_file::write_nodes_file(path, &nodes)?;
        eprintln!("calibrate: wrote {}", path.display());
    }
    if !args.json {
        println!(
            "se: standard errors with the reports of one {} m cell of the true position counted as one place \
             (their shadowing is shared), never below the independent-report ones",
            calibration::CLUSTER_CELL_M
        );
    }
    for (node, why) in calibration::warnings(&cal) {
        eprintln!("warning: node {node}: {why}");
    }
    if !failed.is_empty() {
        eprintln!("warning: no fit for {} node(s): {} (left uncalibrated)", failed.len(), failed.join(", "));
    }
    anyhow::ensure!(failed.len() < cal.len(), "no node could be calibrated");
    Ok(())
}
