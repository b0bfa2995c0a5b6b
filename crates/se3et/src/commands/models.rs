//! `se3et models`: the shipped models, one line each (`--model NAME` picks one).

/// Arguments of `se3et models`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs `se3et models`: each name, what it is, and which is the default.
#[cfg(feature = "network")]
pub fn run(_args: Args) -> anyhow::Result<()> {
    use se3et::models::{DEFAULT_MODEL, SHIPPED_MODELS};
    use std::io::Write as _;
    let width = SHIPPED_MODELS
        .iter()
        .map(|m| m.name.len())
        .max()
        .unwrap_or(0);
    let mut out = std::io::stdout().lock();
    for model in &SHIPPED_MODELS {
        let default = if model.name == DEFAULT_MODEL {
            " (default)"
        } else {
            ""
        };
        writeln!(
            out,
            "{:width$}  {}{default}",
            model.name,
            model
                .summary
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" ")
        )?;
    }
    writeln!(
        out,
        "\nEach has a model card: models/<name>/MODEL_CARD.md in the source tree."
    )?;
    Ok(())
}

/// Without the network there is no model to list.
#[cfg(not(feature = "network"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("this build of se3et has no network: rebuild with the default `network` feature")
}
