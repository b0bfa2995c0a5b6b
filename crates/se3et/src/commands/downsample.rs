//! `se3et downsample`: voxel-grid subsampling of a point cloud file.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use se3et_cloud::io;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample};

use super::convert::{OutputArgs, dropped_attributes};

/// Which point represents a voxel.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ModeArg {
    /// The real input point nearest the voxel centroid (the SE3ET reference rule).
    Nearest,
    /// The centroid, attributes averaged.
    Centroid,
}

impl From<ModeArg> for VoxelMode {
    fn from(mode: ModeArg) -> Self {
        match mode {
            ModeArg::Nearest => VoxelMode::NearestToCentroid,
            ModeArg::Centroid => VoxelMode::Centroid,
        }
    }
}

/// Arguments of `se3et downsample`.
#[derive(clap::Args)]
pub struct Args {
    /// The input point cloud.
    pub input: PathBuf,
    /// The output file; its extension picks the format unless --out-format is given.
    pub output: PathBuf,
    /// Voxel edge length in metres.
    #[arg(long)]
    pub voxel_size: f32,
    /// Which point represents each voxel.
    #[arg(long, value_enum, default_value_t = ModeArg::Nearest)]
    pub mode: ModeArg,
    /// Formats and encoding.
    #[command(flatten)]
    pub output_args: OutputArgs,
}

/// Runs `se3et downsample`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (format, encoding) = args.output_args.target(&args.output)?;
    let cloud = super::convert::read_input(&args.input, args.output_args.in_format)?;
    let kept =
        voxel_subsample(&cloud, args.voxel_size, args.mode.into()).context("cannot subsample")?;
    let dropped = dropped_attributes(&kept, format);
    if !dropped.is_empty() {
        tracing::warn!(
            "{format} cannot store {}; they are dropped",
            dropped.join(" and ")
        );
    }
    io::write_as(&args.output, &kept, format, encoding).context("cannot write the output")?;
    writeln!(
        std::io::stdout().lock(),
        "{} -> {} points (voxel {} m, {:?}); wrote {} ({format}, {encoding})",
        cloud.len(),
        kept.len(),
        args.voxel_size,
        args.mode,
        args.output.display()
    )?;
    Ok(())
}
