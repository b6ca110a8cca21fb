//! The optional TOML configuration file.
//!
//! Its keys are the long flag names (`bind`, `db`, `sigma-v-db`, ...): top-level keys apply to
//! every subcommand, a table named after a subcommand (`[serve]`) to that one only. Values are
//! handed to clap as the environment variables each option already reads, but only where that
//! variable is not set: so a flag beats the environment, which beats the file.
//!
//! Environment names: the server's options (and the global ones) read `SWARMLOC_<FLAG>`
//! (`SWARMLOC_BIND`, `SWARMLOC_DB`, ...), the deployment-facing names; every other subcommand's
//! options read `SWARMLOC_<SUBCOMMAND>_<FLAG>` (`SWARMLOC_SIMULATE_SIGMA_V_DB`,
//! `SWARMLOC_EVALUATE_SIGMA_V_DB`), so that a variable meant for one command never changes another
//! (the simulator's true σv and the filter's assumed σv are different things).

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

/// Options of every subcommand (declared `global` in `cli::Cli`).
const GLOBAL_FLAGS: &[&str] = &["log-format"];

/// The environment variable the option `flag` of `subcommand` reads (see the module doc).
pub fn env_name(subcommand: Option<&str>, flag: &str) -> String {
    let flag = flag.replace('-', "_").to_ascii_uppercase();
    match subcommand {
        None | Some("serve") => format!("SWARMLOC_{flag}"),
        Some(sub) => format!("SWARMLOC_{}_{flag}", sub.to_ascii_uppercase()),
    }
}

/// Find `--config FILE` (or `SWARMLOC_CONFIG`) in `argv`; load it and export its values.
pub fn apply_config_file(argv: &[OsString]) -> anyhow::Result<()> {
    let Some(path) = config_path(argv) else {
        return Ok(());
    };
    let subcommand = argv.iter().skip(1).filter_map(|a| a.to_str()).find(|a| {
        matches!(
            *a,
            "serve" | "demo" | "simulate" | "evaluate" | "calibrate" | "allan" | "export" | "load" | "healthcheck"
        )
    });
    for (k, v) in read_config(&path, subcommand)? {
        let name = if GLOBAL_FLAGS.contains(&k.as_str()) { env_name(None, &k) } else { env_name(subcommand, &k) };
        if std::env::var_os(&name).is_none() {
            // SAFETY: called first thing in `main`, before any other thread exists.
            unsafe { std::env::set_var(&name, v) };
        }
    }
    Ok(())
}

fn config_path(argv: &[OsString]) -> Option<PathBuf> {
    let mut it = argv.iter().skip(1);
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        if s == "--config" {
            return it.next().map(PathBuf::from);
        }
        if let Some(v) = s.strip_prefix("--config=") {
            return Some(PathBuf::from(v));
        }
    }
    std::env::var_os("SWARMLOC_CONFIG").map(PathBuf::from)
}

/// The (flag, value) pairs of a config file that apply to `subcommand`.
pub fn read_config(path: &Path, subcommand: Option<&str>) -> anyhow::Result<Vec<(String, String)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config file {}", path.display()))?;
    let table: toml::Table = text.parse().with_context(|| format!("parsing config file {}", path.display()))?;
    let mut out = Vec::new();
    for (k, v) in &table {
        match v {
            toml::Value::Table(sub) => {
                if Some(k.as_str()) == subcommand {
                    for (k2, v2) in sub {
                        out.push((k2.clone(), scalar(path, k2, v2)?));
                    }
                }
            }
            _ => out.push((k.clone(), scalar(path, k, v)?)),
        }
    }
    Ok(out)
}

fn scalar(path: &Path, key: &str, v: &toml::Value) -> anyhow::Result<String> {
    Ok(match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) => f.to_string(),
        toml::Value::Boolean(b) => b.to_string(),
        toml::Value::Array(a) => {
            let parts: anyhow::Result<Vec<String>> = a.iter().map(|x| scalar(path, key, x)).collect();
            parts?.join(",")
        }
        _ => bail!("config file {}: key {key:?} must be a string, number, boolean or array", path.display()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_apply_to_their_subcommand_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "db = \"x.db\"\n[serve]\nbind = \"0.0.0.0:1\"\n[demo]\nuavs = 3\n").unwrap();
        let mut kv = read_config(&p, Some("serve")).unwrap();
        kv.sort();
        assert_eq!(kv, vec![("bind".into(), "0.0.0.0:1".into()), ("db".into(), "x.db".into())]);
        assert_eq!(env_name(Some("serve"), "max-body-bytes"), "SWARMLOC_MAX_BODY_BYTES");
        assert_eq!(env_name(Some("evaluate"), "sigma-v-db"), "SWARMLOC_EVALUATE_SIGMA_V_DB");
        assert_eq!(env_name(None, "log-format"), "SWARMLOC_LOG_FORMAT");
    }

    #[test]
    fn bad_config_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, "bind = [").unwrap();
        let e = read_config(&p, None).unwrap_err();
        assert!(format!("{e:#}").contains("bad.toml"), "{e:#}");
    }
}
