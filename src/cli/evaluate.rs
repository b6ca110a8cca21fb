//! `swarmloc evaluate`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {}

pub fn run(_args: EvaluateArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc evaluate` is not yet available")
}
