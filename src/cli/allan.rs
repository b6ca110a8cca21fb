//! `swarmloc allan`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc allan`.
#[derive(Debug, Args)]
pub struct AllanArgs {}

pub fn run(_args: AllanArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc allan` is not yet available")
}
