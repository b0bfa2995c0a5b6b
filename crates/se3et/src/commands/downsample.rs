//! `se3et downsample`.

/// Arguments of `se3et downsample`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et downsample`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et downsample` is not built yet")
}
