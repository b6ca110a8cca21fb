//! `swarmloc simulate`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {}

pub fn run(_args: SimulateArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc simulate` is not yet available")
}
