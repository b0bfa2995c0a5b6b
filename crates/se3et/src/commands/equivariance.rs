//! `se3et equivariance`.

/// Arguments of `se3et equivariance`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et equivariance`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et equivariance` is not built yet")
}
