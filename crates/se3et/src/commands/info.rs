//! `se3et info`: what a point cloud file holds.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use se3et_cloud::io::{self, Format};

/// Arguments of `se3et info`.
#[derive(clap::Args)]
pub struct Args {
    /// The point cloud file (.ply, .pcd, .npy, .xyz/.txt/.csv, .bin, 3DMatch .pth).
    pub file: PathBuf,
    /// Read as this format whatever the extension: ply, pcd, npy, xyz, bin.
    #[arg(long)]
    pub format: Option<Format>,
}

/// Runs `se3et info`: prints the format, point count, bounds per axis and fields.
pub fn run(args: Args) -> anyhow::Result<()> {
    let file = if args.format.is_none() && se3et::data::threedmatch::is_pth(&args.file) {
        let cloud = se3et::read_cloud(&args.file).context("cannot read the point cloud")?;
        (
            cloud,
            "pth (3DMatch fragment, a torch-saved array)".to_string(),
            "binary".to_string(),
            vec!["x".into(), "y".into(), "z".into()],
        )
    } else {
        let file = io::read_file(&args.file, args.format).context("cannot read the point cloud")?;
        (
            file.cloud,
            file.format.to_string(),
            file.encoding.to_string(),
            file.fields,
        )
    };
    let (cloud, format, encoding, fields) = (&file.0, &file.1, &file.2, &file.3);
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
    writeln!(out, "format:     {format} ({encoding})")?;
    writeln!(out, "points:     {}", cloud.len())?;
    writeln!(out, "fields:     {}", fields.join(" "))?;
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
