//! `se3et info`: what a point cloud file holds.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use se3et_cloud::io::{self, Format};

/// Arguments of `se3et info`.
#[derive(clap::Args)]
pub struct Args {
    /// The point cloud file (.ply, .pcd, .npy, .xyz/.txt/.csv, .bin).
    pub file: PathBuf,
    /// Read as this format whatever the extension: ply, pcd, npy, xyz, bin.
    #[arg(long)]
    pub format: Option<Format>,
}

/// Runs `se3et info`: prints the format, point count, bounds per axis and fields.
pub fn run(args: Args) -> anyhow::Result<()> {
    let file = io::read_file(&args.file, args.format).context("cannot read the point cloud")?;
    let cloud = &file.cloud;
    // A file that reads is non-empty, so it has bounds.
    let (lo, hi) = cloud.bounds().context("the cloud has no points")?;
    let mut attributes = Vec::new();
    if cloud.normals.is_some() {
        attributes.push("normals");
    }
    if cloud.colors.is_some() {
        attributes.push("colors");
    }
    if cloud.intensity.is_some() {
        attributes.push("intensity");
    }
    let mut out = std::io::stdout().lock();
    writeln!(out, "file:       {}", args.file.display())?;
    writeln!(out, "format:     {} ({})", file.format, file.encoding)?;
    writeln!(out, "points:     {}", cloud.len())?;
    writeln!(out, "fields:     {}", file.fields.join(" "))?;
    let kept = if attributes.is_empty() {
        "none".to_string()
    } else {
        attributes.join(", ")
    };
    writeln!(out, "attributes: {kept}")?;
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        writeln!(
            out,
            "{axis}:          min {:.6}  max {:.6}  extent {:.6}",
            lo[k],
            hi[k],
            hi[k] - lo[k]
        )?;
    }
    Ok(())
}
