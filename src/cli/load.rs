//! `swarmloc load`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc load`.
#[derive(Debug, Args)]
pub struct LoadArgs {}

pub fn run(_args: LoadArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc load` is not yet available")
}
