//! The pairs of a run: the training pair of every (step, micro-batch) drawn deterministically from
//! the seed, so a resumed run sees exactly the pairs an uninterrupted one would; the fixed
//! held-out synthetic set; real validation pairs.

use std::path::Path;

use rand::RngExt;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et_data::stream::{Augmentation, PairStream, StreamConfig, TrainingPair};
use se3et_data::synth::sub_rng;
use se3et_data::threedmatch::{apply_point_limit, read_fragment};

use crate::config::{DataConfig, RealPairsConfig, TrainConfig};
use crate::error::{Result, TrainError};

/// RNG stream of the per-draw point limit and augmentation (other streams: the coarse target).
const DRAW_STREAM: u64 = 1;

/// Applies a point limit drawn from `point_limit` and `augmentation` to `pair`, all from `rng`.
fn subsample_and_augment<R: rand::Rng>(
    mut pair: TrainingPair,
    point_limit: Option<[usize; 2]>,
    augmentation: &Augmentation,
    rng: &mut R,
) -> TrainingPair {
    let limit = point_limit.map(|[lo, hi]| rng.random_range(lo..=hi));
    pair.ref_points = apply_point_limit(pair.ref_points, limit, rng);
    pair.src_points = apply_point_limit(pair.src_points, limit, rng);
    pair.ref_from_src = match augmentation {
        Augmentation::None => pair.ref_from_src,
        Augmentation::ThreeDMatch(a) => a.apply(
            &mut pair.ref_points,
            &mut pair.src_points,
            &pair.ref_from_src,
            rng,
        ),
        Augmentation::Kitti(a) => a.apply(
            &mut pair.ref_points,
            &mut pair.src_points,
            &pair.ref_from_src,
            rng,
        ),
    };
    pair
}

/// The training pairs, addressed by draw index (`step * accumulation + micro`).
pub struct TrainingData {
    stream: PairStream,
    config: DataConfig,
    seed: u64,
}

impl TrainingData {
    /// Opens the source of `config` (disk sources read their pair lists here).
    ///
    /// # Errors
    /// The stream's errors (missing metadata, empty pool, bad generator settings).
    pub fn new(config: &TrainConfig) -> Result<Self> {
        let stream = PairStream::new(
            config.data.source.clone(),
            StreamConfig {
                seed: config.seed,
                shuffle: config.data.shuffle,
                point_limit: None,
                augmentation: Augmentation::None,
                epochs: None,
            },
        )?;
        Ok(Self {
            stream,
            config: config.data.clone(),
            seed: config.seed,
        })
    }

    /// Distinct pairs per epoch.
    pub fn pairs_per_epoch(&self) -> usize {
        self.stream.pairs_per_epoch()
    }

    /// Draw `index` of the run: the stream's pair at that position (epochs repeat, reshuffled),
    /// with a point limit drawn from the configured range and the augmentation, seeded by
    /// `(seed, index)`.
    ///
    /// # Errors
    /// Fragment read errors.
    pub fn draw(&mut self, index: usize) -> Result<TrainingPair> {
        self.stream.seek(index)?;
        let pair = self
            .stream
            .next()
            .unwrap_or_else(|| unreachable!("an endless stream always has a next pair"))?;
        let mut rng = sub_rng(self.seed, &[DRAW_STREAM, index as u64]);
        Ok(subsample_and_augment(
            pair,
            self.config.point_limit,
            &self.config.augmentation,
            &mut rng,
        ))
    }
}

/// The fixed held-out synthetic set of `config`: the first `num_pairs` pairs of a shuffled
/// stream over the validation generator, each with its subset and augmentation drawn from the
/// validation seed.
///
/// # Errors
/// Generator errors; [`TrainError::Config`] if the generator yields fewer pairs than asked.
pub fn validation_pairs(config: &TrainConfig) -> Result<Vec<TrainingPair>> {
    let v = &config.validation;
    if v.num_pairs == 0 {
        return Ok(Vec::new());
    }
    let stream = PairStream::new(
        config.validation_source(),
        StreamConfig {
            seed: v.seed,
            shuffle: true,
            point_limit: v.point_limit,
            augmentation: v.augmentation,
            epochs: Some(1),
        },
    )?;
    let pairs: Vec<TrainingPair> = stream
        .take(v.num_pairs)
        .collect::<std::result::Result<_, _>>()?;
    if pairs.len() < v.num_pairs {
        return Err(TrainError::Config(format!(
            "validation: {} scenes hold only {} pairs, {} asked (raise validation.num_scenes)",
            v.num_scenes,
            pairs.len(),
            v.num_pairs
        )));
    }
    Ok(pairs)
}

/// One real validation pair, voxelised at the model's input voxel size.
fn load_fragment(root: &Path, scene: &str, id: usize) -> Result<Vec<[f32; 3]>> {
    let dir = root.join(scene);
    for ext in ["npy", "ply", "pcd", "pth"] {
        let path = dir.join(format!("cloud_bin_{id}.{ext}"));
        if path.is_file() {
            return Ok(read_fragment(&path)?);
        }
    }
    Err(TrainError::Io {
        path: dir.join(format!("cloud_bin_{id}.npy")),
        source: std::io::Error::new(
            std::io::ErrorKind::NotFound,
            "no cloud_bin_<id>.{npy,ply,pcd,pth}",
        ),
    })
}

/// The real validation pairs of `real` (the layout `se3et eval --pairs/--fragments` reads),
/// voxelised at `voxel_size_m` (as `se3et register` does) and optionally subsampled.
///
/// # Errors
/// Unreadable pair list or fragments.
pub fn real_pairs(
    real: &RealPairsConfig,
    voxel_size_m: f32,
    seed: u64,
) -> Result<Vec<TrainingPair>> {
    let list = se3et_registration::benchmark::read_pairs_csv(&real.pairs)?;
    list.iter()
        .enumerate()
        .map(|(k, p)| {
            let mut rng = sub_rng(seed, &[k as u64]);
            let mut cloud = |id: usize| -> Result<Vec<[f32; 3]>> {
                let points = voxel_subsample_points(
                    &load_fragment(&real.fragments, &p.scene, id)?,
                    voxel_size_m,
                    VoxelMode::NearestToCentroid,
                )?;
                Ok(apply_point_limit(points, real.point_limit, &mut rng))
            };
            Ok(TrainingPair {
                ref_points: cloud(p.ref_id)?,
                src_points: cloud(p.src_id)?,
                ref_from_src: p.ref_from_src,
                overlap: p.overlap,
                label: format!("{}/{}-{}", p.scene, p.ref_id, p.src_id),
            })
        })
        .collect()
}
