//! `se3et synth`.

/// Arguments of `se3et synth`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et synth`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et synth` is not built yet")
}
