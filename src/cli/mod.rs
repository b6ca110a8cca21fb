//! The command line: clap derive, one file per subcommand.
//!
//! Every option can be given as `--flag`, as an environment variable `SWARMLOC_<FLAG>` (named on
//! each option in `--help`), or in a TOML file passed with `--config FILE` (see `crate::config`).
//! Precedence: flag, then environment, then config file, then the built-in default.

pub(crate) mod allan;
pub(crate) mod calibrate;
pub(crate) mod demo;
pub(crate) mod evaluate;
pub mod export;
pub(crate) mod healthcheck;
pub mod load;
pub(crate) mod serve;
pub(crate) mod simulate;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

use crate::telemetry::{self, LogFormat};

/// Positions a UAV swarm from the signal strength of its radio links when GPS fails.
#[derive(Debug, Parser)]
#[command(name = "swarmloc", version, about, long_about = None)]
pub struct Cli {
    /// TOML configuration file: top-level keys and a table per subcommand, named like the flags
    /// (e.g. `[serve]` / `bind = "127.0.0.1:8080"`).
    #[arg(long, global = true, env = "SWARMLOC_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,

    /// Log format on stderr. Filter with `RUST_LOG` (e.g. `RUST_LOG=swarmloc=debug`).
    #[arg(long, global = true, env = "SWARMLOC_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,

    #[command(subcommand)]
    pub command: Command,
}

// Parsed once at start-up: the size of `serve`'s arguments costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the ground-station server (HTTP + WebSocket ingestion, live fixes, web map).
    Serve(serve::ServeArgs),
    /// Start the server and drive it with a simulated swarm: open the printed URL to watch.
    Demo(demo::DemoArgs),
    /// Write a simulated flight as a trace folder.
    Simulate(simulate::SimulateArgs),
    /// Replay a trace through each method and score it against truth.
    Evaluate(evaluate::EvaluateArgs),
    /// Fit P0 and γ per node from RSSI and true distance; write nodes.csv.
    Calibrate(calibrate::CalibrateArgs),
    /// Allan deviation of the channel-model residual; fit σv, σφ and T.
    Allan(allan::AllanArgs),
    /// Export the flights stored in a server database as a trace folder.
    Export(export::ExportArgs),
    /// Drive a running server with a simulated swarm and report its capacity.
    Load(load::LoadArgs),
    /// Exit 0 when a server's /healthz answers 200 (for container health checks).
    Healthcheck(healthcheck::HealthcheckArgs),
}

/// The command line, with an environment variable on every option that names none itself:
/// `crate::config::env_name` of its subcommand and flag (the options shared by `serve` and
/// `evaluate` so read `SWARMLOC_SIGMA_V_DB` in one and `SWARMLOC_EVALUATE_SIGMA_V_DB` in the other).
pub fn command() -> clap::Command {
    Cli::command().mut_subcommands(|sub| {
        let name = sub.get_name().to_owned();
        sub.mut_args(|a| match a.get_long() {
            Some(long) if a.get_env().is_none() && long != "help" && long != "version" => {
                let env: &'static str = Box::leak(crate::config::env_name(Some(&name), long).into_boxed_str());
                a.env(env)
            }
            _ => a,
        })
    })
}

/// Entry point of the binary: config file, logging, dispatch; errors are printed, exit code 1.
pub fn main() -> ExitCode {
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if let Err(e) = crate::config::apply_config_file(&argv, &config_schema()) {
        eprintln!("error: {e:#}");
        return ExitCode::from(2);
    }
    let cli = match command().try_get_matches_from(argv).and_then(|m| Cli::from_arg_matches(&m)) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    telemetry::init(cli.log_format, "info");
    if cli.command.is_offline() {
        quiet_on_closed_stdout();
    }
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The keys a configuration file may hold, from the command line's own definition.
pub fn config_schema() -> crate::config::Schema {
    let c = command();
    let longs = |cmd: &clap::Command, global: bool| -> Vec<String> {
        cmd.get_arguments()
            .filter(|a| a.is_global_set() == global)
            .filter_map(|a| a.get_long().map(str::to_string))
            .collect()
    };
    crate::config::Schema {
        subcommands: c.get_subcommands().map(|s| (s.get_name().to_string(), longs(s, false))).collect(),
        global: longs(&c, true),
    }
}

/// The methods on the command line: their names and order come from `MethodKind::ALL` alone
/// (help, errors and completion list them from it).
impl clap::ValueEnum for crate::engine::MethodKind {
    fn value_variants<'a>() -> &'a [Self] {
        &crate::engine::MethodKind::ALL
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()))
    }
}

impl Command {
    /// Subcommands that read files and print, and open no sockets.
    fn is_offline(&self) -> bool {
        match self {
            Command::Simulate(_)
            | Command::Evaluate(_)
            | Command::Calibrate(_)
            | Command::Allan(_)
            | Command::Export(_) => true,
            Command::Serve(_) | Command::Demo(_) | Command::Load(_) | Command::Healthcheck(_) => false,
        }
    }
}

/// Restore the default action of SIGPIPE (Rust ignores it, so a closed stdout makes `println!`
/// panic): `swarmloc allan TRACE | head` then ends quietly, like any Unix tool. Only for the
/// offline subcommands: in the server and the load generator a peer closing a socket must be an
/// error on that socket, not the end of the process.
#[cfg(unix)]
fn quiet_on_closed_stdout() {
    // SAFETY: `signal` with `SIG_DFL` has no memory-safety preconditions; the disposition is
    // process-wide and nothing else in swarmloc sets one.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn quiet_on_closed_stdout() {}

/// Run one subcommand.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Serve(a) => serve::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Evaluate(a) => evaluate::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Allan(a) => allan::run(a),
        Command::Export(a) => export::run(a),
        Command::Load(a) => load::run(a),
        Command::Healthcheck(a) => healthcheck::run(a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cli_is_consistent() {
        command().debug_assert();
    }

    /// One rule for every option's variable (README "Configuration"), so that a config-file key,
    /// which is exported under that rule, always reaches its option.
    #[test]
    fn every_option_reads_the_variable_of_the_naming_rule() {
        let c = command();
        for sub in c.get_subcommands() {
            for a in sub.get_arguments() {
                let Some(long) = a.get_long() else { continue };
                if a.is_global_set() {
                    continue;
                }
                let env = a.get_env().map(|e| e.to_string_lossy().into_owned());
                let rule = crate::config::env_name(Some(sub.get_name()), long);
                assert_eq!(env.as_deref(), Some(rule.as_str()), "{} --{long}", sub.get_name());
            }
        }
    }

    #[test]
    fn config_schema_lists_each_subcommands_flags() {
        let s = config_schema();
        let serve = &s.subcommands.iter().find(|(n, _)| n == "serve").unwrap().1;
        assert!(serve.iter().any(|f| f == "bind") && serve.iter().any(|f| f == "sigma-v-db"), "{serve:?}");
        assert!(!serve.iter().any(|f| f == "log-format"), "global flags are listed once");
        assert!(s.global.iter().any(|f| f == "log-format"), "{:?}", s.global);
    }

    #[test]
    fn shared_engine_options_read_their_subcommands_variables() {
        let find = |sub: &str, long: &str| {
            let c = command();
            let s = c.find_subcommand(sub).unwrap();
            let a = s.get_arguments().find(|a| a.get_long() == Some(long)).unwrap();
            a.get_env().map(|e| e.to_string_lossy().into_owned())
        };
        assert_eq!(find("serve", "sigma-v-db").as_deref(), Some("SWARMLOC_SIGMA_V_DB"));
        assert_eq!(find("evaluate", "sigma-v-db").as_deref(), Some("SWARMLOC_EVALUATE_SIGMA_V_DB"));
        assert_eq!(find("evaluate", "max-hold-s").as_deref(), Some("SWARMLOC_EVALUATE_MAX_HOLD_S"));
    }
}
