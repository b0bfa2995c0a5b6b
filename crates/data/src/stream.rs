//! The training-pair stream: seeded shuffling, point limit and augmentation over synthetic pairs
//! generated on the fly or pairs read from disk (3DMatch metadata, KITTI metadata, synth layout).

use std::path::PathBuf;

use nalgebra::Isometry3;
use rand::RngExt;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::kitti::{self, KittiAugmentation};
use crate::pair_list;
use crate::synth::{SyntheticScene, indoor, outdoor, sub_rng};
use crate::threedmatch::{self, ThreeDMatchAugmentation, apply_point_limit};

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingPair {
    /// Reference points.
    pub ref_points: Vec<[f32; 3]>,
    /// Source points.
    pub src_points: Vec<[f32; 3]>,
    /// `ref_from_src` after augmentation.
    pub ref_from_src: Isometry3<f64>,
    /// Overlap ratio when known.
    pub overlap: Option<f64>,
    /// Where the pair came from (`scene/ref-src`).
    pub label: String,
}

/// Where pairs come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairSource {
    /// Indoor scenes generated on the fly (scene indices `0..num_scenes` of `seed`).
    SyntheticIndoor {
        /// Generator settings.
        config: indoor::IndoorConfig,
        /// Generator seed.
        seed: u64,
        /// Scenes in the pool.
        num_scenes: usize,
    },
    /// Outdoor streets generated on the fly.
    SyntheticOutdoor {
        /// Generator settings.
        config: outdoor::OutdoorConfig,
        /// Generator seed.
        seed: u64,
        /// Scenes in the pool.
        num_scenes: usize,
    },
    /// A 3DMatch metadata pickle with fragments under `data_root` (see
    /// [`threedmatch::resolve_fragment`]).
    ThreeDMatch {
        /// `train.pkl`, `val.pkl`, ...
        metadata: PathBuf,
        /// Folder the pickle's `pcd0`/`pcd1` paths are relative to.
        data_root: PathBuf,
    },
    /// A KITTI metadata pickle with scans under `data_root`.
    Kitti {
        /// `train.pkl`, ...
        metadata: PathBuf,
        /// Folder the `pcd0`/`pcd1` paths are relative to.
        data_root: PathBuf,
    },
    /// The `se3et synth` layout (`pairs.csv` + `fragments/<scene>/cloud_bin_<k>.npy`).
    SynthDir {
        /// The output directory of `se3et synth`.
        dir: PathBuf,
    },
    /// A pair list ([`crate::pair_list`]): scans in any format with a pose each, such as the
    /// pseudo-labelled pairs of `se3et adapt`.
    PairList {
        /// The CSV.
        pairs: PathBuf,
        /// Voxel-subsample each scan to this size, metres, as registration does (`None`: the
        /// scans are used as read).
        #[serde(default)]
        voxel_size_m: Option<f32>,
    },
}

/// Which augmentation the stream applies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Augmentation {
    /// None.
    None,
    /// Rotation of ref or src, uniform noise (reference §2.3, 3DMatch).
    ThreeDMatch(ThreeDMatchAugmentation),
    /// Noise, rotation, scale, shifts (reference §2.3, KITTI).
    Kitti(KittiAugmentation),
}

/// Settings of [`PairStream`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamConfig {
    /// Seeds shuffling, point limit and augmentation.
    pub seed: u64,
    /// Shuffle the pairs each epoch (synthetic sources: scenes, then pairs within a scene).
    pub shuffle: bool,
    /// Random subset of at most this many points per cloud (reference §1.2).
    pub point_limit: Option<usize>,
    /// Augmentation.
    pub augmentation: Augmentation,
    /// Stop after this many epochs (`None`: endless).
    pub epochs: Option<usize>,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            seed: 7351,
            shuffle: true,
            point_limit: None,
            augmentation: Augmentation::None,
            epochs: Some(1),
        }
    }
}

#[derive(Debug, Clone)]
struct DiskPair {
    ref_path: PathBuf,
    src_path: PathBuf,
    ref_from_src: Isometry3<f64>,
    overlap: Option<f64>,
    label: String,
    voxel_size_m: Option<f32>,
}

enum Items {
    Disk(Vec<DiskPair>),
    Synthetic {
        num_scenes: usize,
        cached: Option<(usize, SyntheticScene)>,
    },
}

/// An iterator of [`TrainingPair`]s.
pub struct PairStream {
    source: PairSource,
    config: StreamConfig,
    items: Items,
    /// The current epoch's order: (scene or item index, pair index within the scene).
    order: Vec<(usize, usize)>,
    position: usize,
    epoch: usize,
}

impl PairStream {
    /// Opens a stream; disk sources read their pair lists here (fragments are read lazily).
    ///
    /// # Errors
    /// The reader errors of the pair list; [`DataError::InvalidConfig`] for an empty pool.
    pub fn new(source: PairSource, config: StreamConfig) -> Result<Self> {
        let items = match &source {
            PairSource::SyntheticIndoor {
                num_scenes,
                config: c,
                ..
            } => {
                c.validate()?;
                Items::Synthetic {
                    num_scenes: *num_scenes,
                    cached: None,
                }
            }
            PairSource::SyntheticOutdoor {
                num_scenes,
                config: c,
                ..
            } => {
                c.validate()?;
                Items::Synthetic {
                    num_scenes: *num_scenes,
                    cached: None,
                }
            }
            PairSource::ThreeDMatch {
                metadata,
                data_root,
            } => Items::Disk(
                threedmatch::read_metadata(metadata)?
                    .into_iter()
                    .map(|p| {
                        Ok(DiskPair {
                            ref_path: threedmatch::resolve_fragment(data_root, &p.ref_path),
                            src_path: threedmatch::resolve_fragment(data_root, &p.src_path),
                            ref_from_src: p.ref_from_src()?,
                            overlap: Some(p.overlap),
                            label: format!("{}/{}-{}", p.scene_name, p.ref_frag_id, p.src_frag_id),
                            voxel_size_m: None,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
            PairSource::Kitti {
                metadata,
                data_root,
            } => Items::Disk(
                kitti::read_metadata(metadata)?
                    .into_iter()
                    .map(|p| {
                        Ok(DiskPair {
                            ref_path: data_root.join(&p.ref_path),
                            src_path: data_root.join(&p.src_path),
                            ref_from_src: p.ref_from_src()?,
                            overlap: None,
                            label: format!("{:02}/{}-{}", p.seq_id, p.ref_frame, p.src_frame),
                            voxel_size_m: None,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
            PairSource::SynthDir { dir } => Items::Disk(
                se3et_registration::benchmark::read_pairs_csv(&dir.join("pairs.csv"))?
                    .into_iter()
                    .map(|p| {
                        let frag = |id: usize| {
                            dir.join("fragments")
                                .join(&p.scene)
                                .join(format!("cloud_bin_{id}.npy"))
                        };
                        DiskPair {
                            ref_path: frag(p.ref_id),
                            src_path: frag(p.src_id),
                            ref_from_src: p.ref_from_src,
                            overlap: p.overlap,
                            label: format!("{}/{}-{}", p.scene, p.ref_id, p.src_id),
                            voxel_size_m: None,
                        }
                    })
                    .collect(),
            ),
            PairSource::PairList {
                pairs,
                voxel_size_m,
            } => Items::Disk(
                pair_list::read_pair_list(pairs)?
                    .into_iter()
                    .map(|p| {
                        let name = |path: &std::path::Path| {
                            path.file_stem()
                                .map_or_else(String::new, |s| s.to_string_lossy().into_owned())
                        };
                        DiskPair {
                            label: format!(
                                "{}/{}-{}",
                                p.scene,
                                name(&p.ref_path),
                                name(&p.src_path)
                            ),
                            ref_path: p.ref_path,
                            src_path: p.src_path,
                            ref_from_src: p.ref_from_src,
                            overlap: p.overlap,
                            voxel_size_m: *voxel_size_m,
                        }
                    })
                    .collect(),
            ),
        };
        let empty = match &items {
            Items::Disk(v) => v.is_empty(),
            Items::Synthetic { num_scenes, .. } => *num_scenes == 0,
        };
        if empty {
            return Err(DataError::InvalidConfig {
                name: "source",
                value: format!("{source:?}"),
                reason: "holds no pairs",
            });
        }
        let mut stream = Self {
            source,
            config,
            items,
            order: Vec::new(),
            position: 0,
            epoch: 0,
        };
        stream.plan_epoch()?;
        Ok(stream)
    }

    /// The epoch being served (0-based).
    pub fn epoch(&self) -> usize {
        self.epoch
    }

    /// Pairs served per epoch.
    pub fn pairs_per_epoch(&self) -> usize {
        self.order.len()
    }

    /// Moves the stream so that the next pair is the one `index` calls of `next` from the start
    /// would reach (epoch `index / pairs_per_epoch`), with the same point limit and augmentation:
    /// every draw is addressed by (seed, epoch, position), so nothing is replayed. Re-plans the
    /// epoch only when it changes. The `epochs` limit still ends the stream after a seek past it.
    ///
    /// # Errors
    /// [`DataError::InvalidConfig`] if an epoch holds no pairs; generator errors of a re-plan.
    pub fn seek(&mut self, index: usize) -> Result<()> {
        let per_epoch = self.order.len();
        if per_epoch == 0 {
            return Err(DataError::InvalidConfig {
                name: "source",
                value: format!("{:?}", self.source),
                reason: "holds no pairs to seek in",
            });
        }
        let epoch = index / per_epoch;
        if epoch != self.epoch {
            self.epoch = epoch;
            self.plan_epoch()?;
        }
        self.position = index % per_epoch;
        Ok(())
    }

    fn shuffled(&self, n: usize, stream: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..n).collect();
        if self.config.shuffle {
            let mut rng = sub_rng(self.config.seed, &[stream, self.epoch as u64]);
            for i in (1..n).rev() {
                order.swap(i, rng.random_range(0..=i));
            }
        }
        order
    }

    fn scene(&mut self, index: usize) -> Result<&SyntheticScene> {
        let Items::Synthetic { cached, .. } = &mut self.items else {
            unreachable!("scene() is only called for synthetic sources")
        };
        if cached.as_ref().is_none_or(|(k, _)| *k != index) {
            let scene = match &self.source {
                PairSource::SyntheticIndoor { config, seed, .. } => {
                    indoor::generate_scene(config, *seed, index)?
                }
                PairSource::SyntheticOutdoor { config, seed, .. } => {
                    outdoor::generate_scene(config, *seed, index)?
                }
                _ => unreachable!("synthetic items come from synthetic sources"),
            };
            *cached = Some((index, scene));
        }
        Ok(cached
            .as_ref()
            .map(|(_, s)| s)
            .unwrap_or_else(|| unreachable!("just cached")))
    }

    fn plan_epoch(&mut self) -> Result<()> {
        self.position = 0;
        self.order = match &self.items {
            Items::Disk(v) => self
                .shuffled(v.len(), 1)
                .into_iter()
                .map(|i| (i, 0))
                .collect(),
            Items::Synthetic { num_scenes, .. } => {
                let scenes = self.shuffled(*num_scenes, 2);
                let mut order = Vec::new();
                for s in scenes {
                    let num_pairs = self.scene(s)?.pairs.len();
                    order.extend(
                        self.shuffled(num_pairs, 3 + s as u64)
                            .into_iter()
                            .map(|p| (s, p)),
                    );
                }
                order
            }
        };
        Ok(())
    }

    fn load(&mut self, (a, b): (usize, usize)) -> Result<TrainingPair> {
        match &self.items {
            Items::Disk(v) => {
                let item = v[a].clone();
                let read = |path: &std::path::Path| -> Result<Vec<[f32; 3]>> {
                    let points = threedmatch::read_fragment(path)?;
                    Ok(match item.voxel_size_m {
                        Some(voxel) => {
                            voxel_subsample_points(&points, voxel, VoxelMode::NearestToCentroid)?
                        }
                        None => points,
                    })
                };
                Ok(TrainingPair {
                    ref_points: read(&item.ref_path)?,
                    src_points: read(&item.src_path)?,
                    ref_from_src: item.ref_from_src,
                    overlap: item.overlap,
                    label: item.label,
                })
            }
            Items::Synthetic { .. } => {
                let scene = self.scene(a)?;
                let pair = &scene.pairs[b];
                Ok(TrainingPair {
                    ref_points: scene.fragments[pair.ref_id].clone(),
                    src_points: scene.fragments[pair.src_id].clone(),
                    ref_from_src: pair.ref_from_src,
                    overlap: Some(pair.overlap),
                    label: format!("{}/{}-{}", scene.name, pair.ref_id, pair.src_id),
                })
            }
        }
    }
}

impl Iterator for PairStream {
    type Item = Result<TrainingPair>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.position >= self.order.len() {
            self.epoch += 1;
            if self.config.epochs.is_some_and(|n| self.epoch >= n) {
                return None;
            }
            if let Err(e) = self.plan_epoch() {
                return Some(Err(e));
            }
            if self.order.is_empty() {
                return None;
            }
        } else if self.config.epochs.is_some_and(|n| self.epoch >= n) {
            // Only after a seek past the last epoch.
            return None;
        }
        let key = self.order[self.position];
        let mut rng = sub_rng(
            self.config.seed,
            &[4, self.epoch as u64, self.position as u64],
        );
        self.position += 1;
        Some(self.load(key).map(|mut pair| {
            pair.ref_points = apply_point_limit(pair.ref_points, self.config.point_limit, &mut rng);
            pair.src_points = apply_point_limit(pair.src_points, self.config.point_limit, &mut rng);
            pair.ref_from_src = match &self.config.augmentation {
                Augmentation::None => pair.ref_from_src,
                Augmentation::ThreeDMatch(a) => a.apply(
                    &mut pair.ref_points,
                    &mut pair.src_points,
                    &pair.ref_from_src,
                    &mut rng,
                ),
                Augmentation::Kitti(a) => a.apply(
                    &mut pair.ref_points,
                    &mut pair.src_points,
                    &pair.ref_from_src,
                    &mut rng,
                ),
            };
            pair
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3et_geometry::se3;

    fn small_source() -> PairSource {
        PairSource::SyntheticIndoor {
            config: indoor::IndoorConfig {
                pixel_stride: 32,
                frames_per_fragment: 5,
                num_fragments: 3,
                ..indoor::IndoorConfig::default()
            },
            seed: 4,
            num_scenes: 2,
        }
    }

    #[test]
    fn synthetic_stream_is_seeded_and_augmented_pairs_stay_aligned() {
        let config = StreamConfig {
            augmentation: Augmentation::ThreeDMatch(ThreeDMatchAugmentation {
                noise_m: 0.0,
                ..Default::default()
            }),
            point_limit: Some(3000),
            ..StreamConfig::default()
        };
        let a: Vec<TrainingPair> = PairStream::new(small_source(), config.clone())
            .unwrap()
            .map(Result::unwrap)
            .collect();
        let b: Vec<TrainingPair> = PairStream::new(small_source(), config.clone())
            .unwrap()
            .map(Result::unwrap)
            .collect();
        assert!(!a.is_empty());
        assert_eq!(a, b);
        let plain: Vec<TrainingPair> = PairStream::new(
            small_source(),
            StreamConfig {
                augmentation: Augmentation::None,
                point_limit: None,
                ..config
            },
        )
        .unwrap()
        .map(Result::unwrap)
        .collect();
        assert_eq!(plain.len(), a.len());
        for (aug, p) in a.iter().zip(&plain) {
            assert_eq!(aug.label, p.label);
            assert!(aug.ref_points.len() <= 3000 && aug.src_points.len() <= 3000);
            // Overlap under the augmented GT equals the share measured on the subset.
            let measured = crate::synth::overlap_ratio(
                &aug.ref_points,
                &aug.src_points,
                &aug.ref_from_src,
                0.0375,
            )
            .unwrap();
            let unaligned = crate::synth::overlap_ratio(
                &aug.ref_points,
                &aug.src_points,
                &se3::isometry_from_rotation_translation(
                    &nalgebra::Rotation3::identity(),
                    &nalgebra::Vector3::zeros(),
                ),
                0.0375,
            )
            .unwrap();
            assert!(measured > 0.05, "{}: {measured}", aug.label);
            assert!(measured > unaligned);
        }
    }

    #[test]
    fn seek_serves_the_pair_sequential_iteration_reaches() {
        let config = StreamConfig {
            epochs: Some(3),
            point_limit: Some(500),
            augmentation: Augmentation::ThreeDMatch(ThreeDMatchAugmentation::default()),
            ..StreamConfig::default()
        };
        let sequential: Vec<TrainingPair> = PairStream::new(small_source(), config.clone())
            .unwrap()
            .map(Result::unwrap)
            .collect();
        let mut stream = PairStream::new(small_source(), config).unwrap();
        let per_epoch = stream.pairs_per_epoch();
        assert_eq!(sequential.len(), 3 * per_epoch);
        // Forwards across epochs, then back into epoch 0.
        for index in [per_epoch + 1, 2 * per_epoch, 1, 3 * per_epoch - 1, 0] {
            stream.seek(index).unwrap();
            assert_eq!(
                stream.next().unwrap().unwrap(),
                sequential[index],
                "index {index}"
            );
        }
        stream.seek(3 * per_epoch).unwrap();
        assert!(stream.next().is_none());
    }

    #[test]
    fn two_epochs_serve_every_pair_twice_in_different_orders() {
        let config = StreamConfig {
            epochs: Some(2),
            ..StreamConfig::default()
        };
        let labels: Vec<String> = PairStream::new(small_source(), config)
            .unwrap()
            .map(|p| p.unwrap().label)
            .collect();
        let half = labels.len() / 2;
        let (mut first, mut second) = (labels[..half].to_vec(), labels[half..].to_vec());
        first.sort();
        second.sort();
        assert_eq!(first, second);
    }

    #[test]
    fn synth_dir_source_reads_what_write_layout_wrote() {
        let PairSource::SyntheticIndoor { config, seed, .. } = small_source() else {
            unreachable!()
        };
        let scene = indoor::generate_scene(&config, seed, 0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        crate::synth::write_layout(dir.path(), std::slice::from_ref(&scene), "test").unwrap();
        let pairs: Vec<TrainingPair> = PairStream::new(
            PairSource::SynthDir {
                dir: dir.path().into(),
            },
            StreamConfig {
                shuffle: false,
                ..StreamConfig::default()
            },
        )
        .unwrap()
        .map(Result::unwrap)
        .collect();
        assert_eq!(pairs.len(), scene.pairs.len());
        for (p, s) in pairs.iter().zip(&scene.pairs) {
            assert_eq!(p.ref_points, scene.fragments[s.ref_id]);
            assert!(
                (se3::matrix_from_isometry(&p.ref_from_src)
                    - se3::matrix_from_isometry(&s.ref_from_src))
                .amax()
                    < 1e-8
            );
        }
        assert!(matches!(
            PairStream::new(
                PairSource::SynthDir {
                    dir: dir.path().join("missing")
                },
                StreamConfig::default()
            ),
            Err(DataError::Registration(_))
        ));
    }

    #[test]
    fn pair_list_source_reads_scans_of_any_format_and_voxelises_them() {
        use se3et_cloud::PointCloud;
        let PairSource::SyntheticIndoor { config, seed, .. } = small_source() else {
            unreachable!()
        };
        let scene = indoor::generate_scene(&config, seed, 0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let s = &scene.pairs[0];
        for (id, ext) in [(s.ref_id, "ply"), (s.src_id, "npy")] {
            let cloud = PointCloud::from_points(scene.fragments[id].clone());
            se3et_cloud::io::write(dir.path().join(format!("{id}.{ext}")), &cloud).unwrap();
        }
        let listed = pair_list::ListedPair {
            scene: scene.name.clone(),
            ref_path: format!("{}.ply", s.ref_id).into(),
            src_path: format!("{}.npy", s.src_id).into(),
            source: "gt".into(),
            score: None,
            overlap: Some(s.overlap),
            ref_from_src: s.ref_from_src,
        };
        let list = dir.path().join("pairs.csv");
        pair_list::write_pair_list(&list, &[listed]).unwrap();
        let read = |voxel_size_m| -> TrainingPair {
            PairStream::new(
                PairSource::PairList {
                    pairs: list.clone(),
                    voxel_size_m,
                },
                StreamConfig::default(),
            )
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
        };
        let raw = read(None);
        assert_eq!(raw.ref_points, scene.fragments[s.ref_id]);
        assert_eq!(raw.src_points, scene.fragments[s.src_id]);
        let voxel = 0.1;
        let coarse = read(Some(voxel));
        let expected =
            voxel_subsample_points(&raw.src_points, voxel, VoxelMode::NearestToCentroid).unwrap();
        assert_eq!(coarse.src_points, expected);
        assert!(coarse.src_points.len() < raw.src_points.len());
        let d = se3::matrix_from_isometry(&coarse.ref_from_src)
            - se3::matrix_from_isometry(&s.ref_from_src);
        assert!(d.amax() < 1e-12, "{d}");
    }
}
