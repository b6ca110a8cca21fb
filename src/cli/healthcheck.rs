//! `swarmloc healthcheck`: exit 0 when a server's `/healthz` answers 200 — for container
//! `HEALTHCHECK`s on images that carry no curl.

use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;

/// Options of `swarmloc healthcheck`.
#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// URL of the server's health endpoint.
    #[arg(long, env = "SWARMLOC_HEALTHCHECK_URL", default_value = "http://127.0.0.1:8080/healthz")]
    pub url: String,
    /// Give up after this many seconds.
    #[arg(long, env = "SWARMLOC_HEALTHCHECK_TIMEOUT_S", default_value_t = 3.0)]
    pub timeout_s: f64,
}

pub(crate) fn run(args: HealthcheckArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let client = reqwest::Client::builder().timeout(Duration::from_secs_f64(args.timeout_s.max(0.1))).build()?;
        let resp = client.get(&args.url).send().await.with_context(|| format!("GET {}", args.url))?;
        if !resp.status().is_success() {
            bail!("GET {} answered {}", args.url, resp.status());
        }
        Ok(())
    })
}
