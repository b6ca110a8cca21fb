//! Pieces of the Prometheus text exposition format 0.0.4: `HELP`/`TYPE` lines, label-value
//! escaping, number formatting, and the process's resident memory.

use std::fmt::Write;

/// Writes `# HELP name help` and `# TYPE name kind`.
pub(super) fn header(out: &mut String, name: &str, help: &str, kind: &str) {
    let help = help.replace('\\', "\\\\").replace('\n', "\\n");
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// A label value escaped as the text format wants: `\` → `\\`, `"` → `\"`, newline → `\n`.
pub(super) fn escape_label(value: &str) -> String {
    let mut s = String::with_capacity(value.len());
    for c in value.chars() {
        match c {
            '\\' => s.push_str("\\\\"),
            '"' => s.push_str("\\\""),
            '\n' => s.push_str("\\n"),
            c => s.push(c),
        }
    }
    s
}

/// A sample value: Rust's shortest round-trip decimal (never an exponent), `+Inf`, `-Inf`, `NaN`.
pub(super) fn fmt_f64(v: f64) -> String {
    if v.is_nan() {
        "NaN".to_string()
    } else if v == f64::INFINITY {
        "+Inf".to_string()
    } else if v == f64::NEG_INFINITY {
        "-Inf".to_string()
    } else {
        format!("{v}")
    }
}

/// A metric family with one unlabelled sample.
pub(super) fn single(out: &mut String, name: &str, help: &str, kind: &str, value: impl std::fmt::Display) {
    header(out, name, help, kind);
    let _ = writeln!(out, "{name} {value}");
}

/// `VmRSS` of `/proc/self/status` in bytes, or `None` where there is no such file.
pub(super) fn resident_memory_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_rss(&status)
}

fn parse_vm_rss(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let mut words = line["VmRSS:".len()..].split_whitespace();
    let kb: u64 = words.next()?.parse().ok()?;
    match words.next() {
        Some("kB") | None => Some(kb * 1024),
        Some(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(escape_label(r#"gs "a"\b"#), r#"gs \"a\"\\b"#);
        assert_eq!(escape_label("two\nlines"), "two\\nlines");
        assert_eq!(escape_label("plain-Ä"), "plain-Ä");
    }

    #[test]
    fn numbers() {
        assert_eq!(fmt_f64(0.0005), "0.0005");
        assert_eq!(fmt_f64(2.0), "2");
        assert_eq!(fmt_f64(1e-9), "0.000000001");
        assert_eq!(fmt_f64(f64::INFINITY), "+Inf");
        assert_eq!(fmt_f64(f64::NAN), "NaN");
    }

    #[test]
    fn vm_rss_is_read_in_bytes() {
        assert_eq!(parse_vm_rss("Name:\tx\nVmRSS:\t   12345 kB\nVmData: 1 kB\n"), Some(12345 * 1024));
        assert_eq!(parse_vm_rss("Name:\tx\n"), None);
        let rss = resident_memory_bytes().expect("this test runs on Linux");
        assert!(rss > 1024 * 1024, "a test process holds more than 1 MiB: {rss}");
    }
}
