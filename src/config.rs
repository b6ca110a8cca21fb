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

/// The environment variable the option `flag` of `subcommand` reads (see the module doc).
pub(crate) fn env_name(subcommand: Option<&str>, flag: &str) -> String {
    let flag = flag.replace('-', "_").to_ascii_uppercase();
    match subcommand {
        None | Some("serve") => format!("SWARMLOC_{flag}"),
        Some(sub) => format!("SWARMLOC_{}_{flag}", sub.to_ascii_uppercase()),
    }
}

/// The keys a configuration file may hold: each subcommand's long flags (its table's keys) and
/// the global ones (valid everywhere).
#[derive(Debug, Clone, Default)]
pub struct Schema {
    pub subcommands: Vec<(String, Vec<String>)>,
    pub global: Vec<String>,
}

impl Schema {
    fn flags_of(&self, sub: &str) -> Option<&[String]> {
        self.subcommands.iter().find(|(s, _)| s == sub).map(|(_, f)| f.as_slice())
    }

    /// Every key of `table` (parsed from `path`) is a flag of its subcommand, every table a
    /// subcommand, every top-level key a flag of some subcommand; otherwise an error naming the
    /// key and the nearest valid one.
    pub fn check(&self, path: &Path, table: &toml::Table) -> anyhow::Result<()> {
        let all: Vec<&str> =
            self.subcommands.iter().flat_map(|(_, f)| f.iter()).chain(&self.global).map(String::as_str).collect();
        for (k, v) in table {
            if let toml::Value::Table(sub) = v {
                let Some(flags) = self.flags_of(k) else {
                    let names: Vec<&str> = self.subcommands.iter().map(|(s, _)| s.as_str()).collect();
                    bail!("config file {}: unknown table [{k}]{}", path.display(), suggest(k, &names, "tables"));
                };
                for k2 in sub.keys() {
                    if !flags.iter().chain(&self.global).any(|f| f == k2) {
                        let valid: Vec<&str> = flags.iter().chain(&self.global).map(String::as_str).collect();
                        bail!(
                            "config file {}: [{k}] has no option {k2:?}{}",
                            path.display(),
                            suggest(k2, &valid, &format!("options of {k}"))
                        );
                    }
                }
            } else if !all.contains(&k.as_str()) {
                bail!(
                    "config file {}: no subcommand has an option {k:?}{}",
                    path.display(),
                    suggest(k, &all, "options")
                );
            }
        }
        Ok(())
    }
}

/// ": did you mean `x`?" for the valid name nearest to `key` (edit distance, `_` read as `-`),
/// or the list of valid names when none is close.
fn suggest(key: &str, valid: &[&str], what: &str) -> String {
    let norm = key.replace('_', "-").to_ascii_lowercase();
    let best = valid.iter().map(|v| (strsim::levenshtein(&norm, v), *v)).min();
    match best {
        Some((d, v)) if d <= (norm.len() / 3).max(2) => format!(": did you mean `{v}`?"),
        _ => {
            let mut names: Vec<&str> = valid.to_vec();
            names.sort_unstable();
            names.dedup();
            format!(" (valid {what}: {})", names.join(", "))
        }
    }
}

/// Find `--config FILE` (or `SWARMLOC_CONFIG`) in `argv`; check it against `schema`, load it and
/// export its values.
pub(crate) fn apply_config_file(argv: &[OsString], schema: &Schema) -> anyhow::Result<()> {
    let Some(path) = config_path(argv) else {
        return Ok(());
    };
    let subcommand =
        argv.iter().skip(1).filter_map(|a| a.to_str()).find(|a| schema.subcommands.iter().any(|(s, _)| s == a));
    let table = load(&path)?;
    schema.check(&path, &table)?;
    for (k, v) in pairs(&path, &table, subcommand)? {
        let name = if schema.global.contains(&k) { env_name(None, &k) } else { env_name(subcommand, &k) };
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

fn load(path: &Path) -> anyhow::Result<toml::Table> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config file {}", path.display()))?;
    text.parse().with_context(|| format!("parsing config file {}", path.display()))
}

/// The (flag, value) pairs of a config file that apply to `subcommand`.
#[cfg(test)]
fn read_config(path: &Path, subcommand: Option<&str>) -> anyhow::Result<Vec<(String, String)>> {
    pairs(path, &load(path)?, subcommand)
}

fn pairs(path: &Path, table: &toml::Table, subcommand: Option<&str>) -> anyhow::Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for (k, v) in table {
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

    fn schema() -> Schema {
        let flags = |f: &[&str]| f.iter().map(|s| s.to_string()).collect();
        Schema {
            subcommands: vec![
                ("serve".into(), flags(&["bind", "db", "method", "sigma-v-db"])),
                ("evaluate".into(), flags(&["methods", "sigma-v-db"])),
            ],
            global: flags(&["log-format"]),
        }
    }

    fn check(text: &str) -> anyhow::Result<()> {
        schema().check(Path::new("c.toml"), &text.parse().unwrap())
    }

    #[test]
    fn mistyped_keys_and_tables_are_errors_naming_the_nearest_valid_one() {
        check(
            "log-format = \"json\"\n[serve]\nmethod = \"ls\"\nlog-format = \"text\"\n[evaluate]\nmethods = [\"ls\"]\n",
        )
        .unwrap();
        let e = |t: &str| format!("{:#}", check(t).unwrap_err());
        let m = e("[serve]\nmethd = \"ls\"\n");
        assert!(m.contains("c.toml: [serve] has no option \"methd\": did you mean `method`?"), "{m}");
        let m = e("[evaluat]\nmethods = \"ls\"\n");
        assert!(m.contains("unknown table [evaluat]: did you mean `evaluate`?"), "{m}");
        let m = e("sigma_v_db = 9\n");
        assert!(m.contains("no subcommand has an option \"sigma_v_db\": did you mean `sigma-v-db`?"), "{m}");
        // A key of another subcommand's table is not valid in this one.
        let m = e("[evaluate]\nbind = \"x\"\n");
        assert!(
            m.contains(
                "[evaluate] has no option \"bind\" (valid options of evaluate: log-format, methods, sigma-v-db)"
            ),
            "{m}"
        );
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
