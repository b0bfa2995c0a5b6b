//! `se3et info`.

/// Arguments of `se3et info`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et info`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et info` is not built yet")
}
