//! `swarmloc demo`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {}

pub fn run(_args: DemoArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc demo` is not yet available")
}
