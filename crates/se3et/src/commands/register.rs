//! `se3et register`.

/// Arguments of `se3et register`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et register`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`se3et register` is not built yet")
}
