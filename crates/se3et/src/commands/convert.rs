//! `se3et convert`.

/// Arguments of `se3et convert`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et convert`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et convert` is not built yet")
}
