//! `se3et refine`: ICP alone from a guess (Open3D's `registration_icp`), printed and written as
//! `register` does.

use std::path::PathBuf;

use anyhow::Context;
use se3et::VoxelSize;
use se3et::registration::refine::{RefineConfig, refine_icp};

use super::register::{Outputs, read_cloud, read_matrix_file, report};

/// Arguments of `se3et refine`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Reference cloud (PLY, PCD, NPY, XYZ or KITTI .bin, by extension).
    pub ref_path: PathBuf,
    /// Source cloud, moved onto the reference.
    pub src_path: PathBuf,
    /// The guess of `ref_from_src`: a 4x4 text file (4 rows of 4 numbers). ICP converges to the
    /// nearest fit, so the answer is only as good as the guess (a few centimetres and degrees).
    #[arg(long, value_name = "FILE")]
    pub init: PathBuf,
    /// Voxel size the clouds are subsampled to: `auto` (from the clouds) or metres; the ICP
    /// distances are multiples of it.
    #[arg(long, default_value = "auto")]
    pub voxel_size: VoxelSize,
    /// ICP correspondence distances, coarse to fine, in voxels.
    #[arg(long, value_delimiter = ',', default_value = "1.5,0.4")]
    pub distances: Vec<f64>,
    /// ICP iteration cap per distance.
    #[arg(long, default_value_t = 30)]
    pub max_iterations: usize,
    /// What to write and print.
    #[command(flatten)]
    pub outputs: Outputs,
}

/// Runs `se3et refine`.
///
/// # Errors
/// On unreadable inputs or guess, bad settings, or unwritable outputs.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ref_cloud = read_cloud(&args.ref_path)?;
    let src_cloud = read_cloud(&args.src_path)?;
    let init = read_matrix_file(&args.init)?;
    let gt = args
        .outputs
        .gt
        .as_deref()
        .map(read_matrix_file)
        .transpose()?;
    let config = RefineConfig {
        voxel_size: args.voxel_size,
        icp_distance_factors: args.distances.clone(),
        icp_max_iterations: args.max_iterations,
        ..RefineConfig::default()
    };
    let result = refine_icp(&ref_cloud, &src_cloud, &init, &config).with_context(|| {
        format!(
            "refining {} onto {} from {}",
            args.src_path.display(),
            args.ref_path.display(),
            args.init.display()
        )
    })?;
    let clouds = [(&args.ref_path, &ref_cloud), (&args.src_path, &src_cloud)];
    report(&result, clouds, gt.as_ref(), &args.outputs)
}
