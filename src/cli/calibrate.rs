//! `swarmloc calibrate`. (Skeleton: to be written.)

use clap::Args;

/// Options of `swarmloc calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {}

pub fn run(_args: CalibrateArgs) -> anyhow::Result<()> {
    anyhow::bail!("`swarmloc calibrate` is not yet available")
}
