//! Synthetic low-overlap scan pairs with exact ground truth: procedural indoor rooms seen by a
//! Kinect-like depth camera ([`indoor`]) and streets seen by a 64-beam LiDAR ([`outdoor`]).
//!
//! Every random draw comes from an RNG seeded by `(seed, scene, fragment, frame)`, and parallel
//! work is collected in index order, so the output is identical for any thread count.

mod clutter;
mod frame;
mod furniture;
pub mod indoor;
mod indoor_config;
pub mod outdoor;
pub mod raycast;
pub mod realism;
mod room;

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use se3et_cloud::neighbors::squared_distance;
use se3et_geometry::se3;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// Radius for the overlap measure (3DMatch: 3.75 cm = 1.5 voxels of 2.5 cm).
pub const OVERLAP_RADIUS_3DMATCH_M: f32 = 0.0375;
/// Lower overlap bound of the 3DMatch bin (exclusive).
pub const THREEDMATCH_MIN_OVERLAP: f64 = 0.3;
/// Lower overlap bound of the 3DLoMatch bin (inclusive); pairs below are dropped.
pub const THREEDLOMATCH_MIN_OVERLAP: f64 = 0.1;

/// Subsampling step of the overlap pre-filter in [`measure_pairs`].
const PREFILTER_STEP: usize = 16;

/// A generated pair of fragments of one scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SyntheticPair {
    /// Index of the reference fragment in its scene.
    pub ref_id: usize,
    /// Index of the source fragment.
    pub src_id: usize,
    /// Exact `ref_from_src`.
    pub ref_from_src: Isometry3<f64>,
    /// Share of src points within the overlap radius of a ref point under the GT.
    pub overlap: f64,
}

impl SyntheticPair {
    /// `3DMatch` (overlap > 30 %), `3DLoMatch` (10-30 %), or `None` below 10 %.
    pub fn benchmark(&self) -> Option<&'static str> {
        bin_of(self.overlap)
    }
}

/// The benchmark bin of an overlap ratio (see [`SyntheticPair::benchmark`]).
pub fn bin_of(overlap: f64) -> Option<&'static str> {
    if overlap > THREEDMATCH_MIN_OVERLAP {
        Some("3DMatch")
    } else if overlap >= THREEDLOMATCH_MIN_OVERLAP {
        Some("3DLoMatch")
    } else {
        None
    }
}

/// One generated scene: fragments in their own frames and the pairs among them.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticScene {
    /// Scene name (`synth-indoor-0007`).
    pub name: String,
    /// Fragment points, each in its own sensor frame.
    pub fragments: Vec<Vec<[f32; 3]>>,
    /// `world_from_fragment` of each fragment.
    pub world_from_fragment: Vec<Isometry3<f64>>,
    /// Pairs with overlap at least [`THREEDLOMATCH_MIN_OVERLAP`] (or the outdoor rule).
    pub pairs: Vec<SyntheticPair>,
}

/// A uniform grid over reference points for fixed-radius "any neighbour within r" queries.
#[derive(Debug, Clone)]
pub struct OverlapIndex {
    radius_m: f32,
    cells: HashMap<[i64; 3], Vec<[f32; 3]>>,
}

impl OverlapIndex {
    /// Indexes `ref_points` for queries of radius `radius_m`.
    ///
    /// # Errors
    /// [`DataError::InvalidConfig`] for a non-positive radius; [`DataError::Cloud`] for NaN/inf.
    pub fn new(ref_points: &[[f32; 3]], radius_m: f32) -> Result<Self> {
        if !(radius_m > 0.0 && radius_m.is_finite()) {
            return Err(DataError::InvalidConfig {
                name: "radius_m",
                value: radius_m.to_string(),
                reason: "must be positive and finite",
            });
        }
        let mut cells: HashMap<[i64; 3], Vec<[f32; 3]>> = HashMap::new();
        for (index, p) in ref_points.iter().enumerate() {
            if !p.iter().all(|c| c.is_finite()) {
                return Err(se3et_cloud::CloudError::NonFinitePoint {
                    what: "overlap reference".into(),
                    index,
                    point: *p,
                }
                .into());
            }
            cells
                .entry(se3et_cloud::voxel::voxel_cell(p, radius_m))
                .or_default()
                .push(*p);
        }
        Ok(Self { radius_m, cells })
    }

    /// Whether some indexed point is strictly closer than the radius to `query`.
    pub fn has_neighbor(&self, query: &[f32; 3]) -> bool {
        let r2 = self.radius_m * self.radius_m;
        let [cx, cy, cz] = se3et_cloud::voxel::voxel_cell(query, self.radius_m);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(points) = self.cells.get(&[cx + dx, cy + dy, cz + dz])
                        && points.iter().any(|q| squared_distance(query, q) < r2)
                    {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Share of `src_points`, moved by `ref_from_src`, with a neighbour (every `step`-th point).
    pub fn share(
        &self,
        src_points: &[[f32; 3]],
        ref_from_src: &Isometry3<f64>,
        step: usize,
    ) -> f64 {
        let sampled: Vec<&[f32; 3]> = src_points.iter().step_by(step.max(1)).collect();
        if sampled.is_empty() {
            return 0.0;
        }
        let hits = sampled
            .par_iter()
            .filter(|p| self.has_neighbor(&se3::transform_point(ref_from_src, p)))
            .count();
        hits as f64 / sampled.len() as f64
    }
}

/// Share of `src_points` within `radius_m` of some ref point after `ref_from_src`.
///
/// # Errors
/// [`DataError::Cloud`] for non-finite points; [`DataError::InvalidConfig`] for a bad radius.
pub fn overlap_ratio(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    ref_from_src: &Isometry3<f64>,
    radius_m: f32,
) -> Result<f64> {
    Ok(OverlapIndex::new(ref_points, radius_m)?.share(src_points, ref_from_src, 1))
}

/// A draw uniform on `[lo, hi)`.
pub(crate) fn uniform(rng: &mut StdRng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// True with probability `p`.
pub(crate) fn chance(rng: &mut StdRng, p: f64) -> bool {
    rng.random::<f64>() < p
}

/// True for zero, negative and NaN values.
pub(crate) fn not_positive(x: f64) -> bool {
    x.is_nan() || x <= 0.0
}

/// A deterministic RNG for one `(seed, stream...)` address (SplitMix64 mixing of the parts).
pub fn sub_rng(seed: u64, parts: &[u64]) -> StdRng {
    let mut h = seed ^ 0x9e37_79b9_7f4a_7c15;
    for &p in parts {
        h = splitmix(h ^ splitmix(p.wrapping_add(0x632b_e59b_d9b4_e019)));
    }
    StdRng::seed_from_u64(h)
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// All fragment pairs `(i < j)` of a scene (ref = `i`, src = `j`) whose overlap, the share of
/// src points within `radius_m` of a ref point under the GT, is at least `min_overlap`.
///
/// # Errors
/// [`DataError::Cloud`] for non-finite points.
pub fn measure_pairs(
    fragments: &[Vec<[f32; 3]>],
    world_from_fragment: &[Isometry3<f64>],
    radius_m: f32,
    min_overlap: f64,
    max_centre_distance_m: Option<f64>,
) -> Result<Vec<SyntheticPair>> {
    let candidates: Vec<(usize, usize)> = (0..fragments.len())
        .flat_map(|i| (i + 1..fragments.len()).map(move |j| (i, j)))
        .filter(|&(i, j)| {
            max_centre_distance_m.is_none_or(|d| {
                (world_from_fragment[i].translation.vector
                    - world_from_fragment[j].translation.vector)
                    .norm()
                    <= d
            })
        })
        .collect();
    let indexes = fragments
        .par_iter()
        .map(|f| OverlapIndex::new(f, radius_m))
        .collect::<Result<Vec<_>>>()?;
    let measured: Vec<Option<SyntheticPair>> = candidates
        .par_iter()
        .map(|&(i, j)| {
            let ref_from_src = world_from_fragment[i].inverse() * world_from_fragment[j];
            // Cheap rejection on every 16th point (thousands of samples: the estimate is within
            // a few 0.01 of the exact share), then the exact share on all points.
            if indexes[i].share(&fragments[j], &ref_from_src, PREFILTER_STEP) < 0.5 * min_overlap {
                return None;
            }
            let overlap = indexes[i].share(&fragments[j], &ref_from_src, 1);
            (overlap >= min_overlap).then_some(SyntheticPair {
                ref_id: i,
                src_id: j,
                ref_from_src,
                overlap,
            })
        })
        .collect();
    Ok(measured.into_iter().flatten().collect())
}

/// Writes scenes in the layout `se3et eval` reads: `<out>/fragments/<scene>/cloud_bin_<k>.npy`
/// and `<out>/pairs.csv` (columns of `3dmatch_test_samples/pairs.csv`). Returns the CSV path.
///
/// # Errors
/// [`DataError::Io`] / [`DataError::Cloud`] when a file cannot be written.
pub fn write_layout(out: &Path, scenes: &[SyntheticScene], gt_source: &str) -> Result<PathBuf> {
    let io_err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DataError::Io { path, source }
    };
    let mut csv = String::from(
        "scene,ref_id,src_id,benchmark,overlap_benchmark,overlap_measured_3.75cm,gt_source,t00,t01,t02,t03,t10,t11,t12,t13,t20,t21,t22,t23,t30,t31,t32,t33\n",
    );
    for scene in scenes {
        let dir = out.join("fragments").join(&scene.name);
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        for (k, points) in scene.fragments.iter().enumerate() {
            let cloud = se3et_cloud::PointCloud {
                points: points.clone(),
                ..Default::default()
            };
            se3et_cloud::io::write(dir.join(format!("cloud_bin_{k}.npy")), &cloud)?;
        }
        for pair in &scene.pairs {
            let bench = pair.benchmark().unwrap_or("none");
            let m = se3::matrix_from_isometry(&pair.ref_from_src);
            // writeln! to a String cannot fail.
            let _ = write!(
                csv,
                "{},{},{},{bench},{:.4},{:.4},{gt_source}",
                scene.name, pair.ref_id, pair.src_id, pair.overlap, pair.overlap
            );
            for r in 0..4 {
                for c in 0..4 {
                    let _ = write!(csv, ",{:.9}", m[(r, c)]);
                }
            }
            csv.push('\n');
        }
    }
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let path = out.join("pairs.csv");
    std::fs::write(&path, csv).map_err(io_err(&path))?;
    Ok(path)
}
