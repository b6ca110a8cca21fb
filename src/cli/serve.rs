//! `swarmloc serve`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {}

pub fn run(_args: ServeArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc serve` is not yet available")
}
