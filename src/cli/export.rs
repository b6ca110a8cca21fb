//! `swarmloc export`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc export`.
#[derive(Debug, Args)]
pub struct ExportArgs {}

pub fn run(_args: ExportArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc export` is not yet available")
}
