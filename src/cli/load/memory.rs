//! The server's resident memory: `process_resident_memory_bytes` from its `/metrics`
//! (Prometheus text), or `VmRSS` / `VmHWM` from `/proc/PID/status` when the PID is given.

use std::path::Path;

/// The value of the unlabelled sample `name` in a Prometheus text exposition.
pub fn prometheus_value(text: &str, name: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let mut parts = l.split_whitespace();
        let key = parts.next()?;
        (key == name).then(|| parts.next()?.parse::<f64>().ok()).flatten()
    })
}

/// `(VmRSS, VmHWM)` in bytes from a `/proc/PID/status` text.
pub fn proc_status_rss(text: &str) -> Option<(u64, u64)> {
    let kib = |field: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(field))?;
        line[field.len()..].trim().trim_end_matches("kB").trim().parse::<u64>().ok()
    };
    let rss = kib("VmRSS:")?;
    Some((rss * 1024, kib("VmHWM:").unwrap_or(rss) * 1024))
}

/// Read `(rss, peak)` of process `pid`.
pub fn read_proc(pid: u32) -> anyhow::Result<(u64, u64)> {
    let path = Path::new("/proc").join(pid.to_string()).join("status");
    let text = std::fs::read_to_string(&path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    proc_status_rss(&text).ok_or_else(|| anyhow::anyhow!("{} has no VmRSS line", path.display()))
}

/// Scrape `process_resident_memory_bytes` from `metrics_url`; `None` if absent or unreachable.
pub async fn scrape(client: &reqwest::Client, metrics_url: &str, token: Option<&str>) -> Option<u64> {
    let mut req = client.get(metrics_url);
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    let res = req.send().await.ok()?;
    if !res.status().is_success() {
        return None;
    }
    let text = res.text().await.ok()?;
    prometheus_value(&text, "process_resident_memory_bytes").map(|v| v as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_prometheus_and_proc_status() {
        let text = "# HELP process_resident_memory_bytes RSS\n# TYPE process_resident_memory_bytes gauge\n\
                    process_resident_memory_bytes_total 1\nprocess_resident_memory_bytes 4.2e7\n";
        assert_eq!(prometheus_value(text, "process_resident_memory_bytes"), Some(4.2e7));
        assert_eq!(prometheus_value(text, "missing"), None);
        let status = "Name:\tswarmloc\nVmHWM:\t   20480 kB\nVmRSS:\t   10240 kB\n";
        assert_eq!(proc_status_rss(status), Some((10240 * 1024, 20480 * 1024)));
        assert_eq!(proc_status_rss("Name: x\n"), None);
    }
}
