//! `se3et eval`.

/// Arguments of `se3et eval`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et eval`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et eval` is not built yet")
}
