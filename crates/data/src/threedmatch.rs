//! 3DMatch / 3DLoMatch: the official metadata pickles, fragments, splits, point limit,
//! training augmentation (reference §1.2, §2.3) and the rotated benchmark protocol.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Matrix4, Vector3};
use rand::{Rng, RngExt};
use se3et_geometry::{se3, so3};
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::pickle::{self, Value};
use crate::torch;

/// The four test scenes this project may tune, validate and adapt on (unlabeled): the ADAPT
/// half of the 3DMatch test split.
pub const ADAPT_SCENES: [&str; 4] = [
    "7-scenes-redkitchen",
    "sun3d-home_at-home_at_scan1_2013_jan_1",
    "sun3d-hotel_umd-maryland_hotel1",
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika",
];

/// The four test scenes kept for measurement only (no threshold, weight or checkpoint is chosen
/// on them): the EVAL half of the 3DMatch test split.
pub const EVAL_SCENES: [&str; 4] = [
    "sun3d-home_md-home_md_scan9_2012_sep_30",
    "sun3d-hotel_uc-scan3",
    "sun3d-hotel_umd-maryland_hotel3",
    "sun3d-mit_76_studyroom-76-1studyroom2",
];

/// One pair of a 3DMatch metadata pickle (`ref = pcd0`, `src = pcd1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThreeDMatchPair {
    /// Scene, e.g. `7-scenes-redkitchen`.
    pub scene_name: String,
    /// `frag_id0`: the reference fragment.
    pub ref_frag_id: usize,
    /// `frag_id1`: the source fragment.
    pub src_frag_id: usize,
    /// Overlap ratio stored in the pickle.
    pub overlap: f64,
    /// `[R t; 0 1]` mapping src into ref, as stored (not re-orthonormalised).
    pub ref_from_src_matrix: Matrix4<f64>,
    /// `pcd0`, relative to the data root (e.g. `test/7-scenes-redkitchen/cloud_bin_0.pth`).
    pub ref_path: String,
    /// `pcd1`.
    pub src_path: String,
}

impl ThreeDMatchPair {
    /// The GT as an isometry (rotation projected onto SO(3)).
    ///
    /// # Errors
    /// [`DataError::Geometry`] when the stored matrix is not a rigid motion.
    pub fn ref_from_src(&self) -> Result<Isometry3<f64>> {
        Ok(se3::isometry_from_matrix(&self.ref_from_src_matrix)?)
    }
}

pub(crate) fn field<'a>(
    record: &'a Value,
    key: &str,
    path: &Path,
    index: usize,
) -> Result<&'a Value> {
    record.get(key).ok_or_else(|| DataError::BadRecord {
        path: path.to_path_buf(),
        index,
        reason: format!("missing key `{key}`"),
    })
}

pub(crate) fn as_int(v: &Value, key: &str, path: &Path, index: usize) -> Result<usize> {
    match v {
        Value::Int(n) if *n >= 0 => Ok(*n as usize),
        other => Err(DataError::BadRecord {
            path: path.to_path_buf(),
            index,
            reason: format!("`{key}` is {other:?}, not a non-negative int"),
        }),
    }
}

pub(crate) fn as_str(v: &Value, key: &str, path: &Path, index: usize) -> Result<String> {
    match v {
        Value::Str(s) => Ok(s.clone()),
        other => Err(DataError::BadRecord {
            path: path.to_path_buf(),
            index,
            reason: format!("`{key}` is a {}, not a str", other.type_name()),
        }),
    }
}

pub(crate) fn as_f64_array(
    v: &Value,
    key: &str,
    shape: &[usize],
    path: &Path,
    index: usize,
) -> Result<Vec<f64>> {
    match v {
        Value::Array(a) if a.shape == shape && a.data.iter().all(|x| x.is_finite()) => {
            Ok(a.data.clone())
        }
        Value::Array(a) => Err(DataError::BadRecord {
            path: path.to_path_buf(),
            index,
            reason: format!(
                "`{key}` has shape {:?} (expected {shape:?}) or non-finite values",
                a.shape
            ),
        }),
        other => Err(DataError::BadRecord {
            path: path.to_path_buf(),
            index,
            reason: format!("`{key}` is a {}, not an ndarray", other.type_name()),
        }),
    }
}

pub(crate) fn records(value: Value, path: &Path) -> Result<Vec<Value>> {
    match value {
        Value::List(items) => Ok(items),
        other => Err(DataError::BadRecord {
            path: path.to_path_buf(),
            index: 0,
            reason: format!("top level is a {}, not a list", other.type_name()),
        }),
    }
}

/// Reads a 3DMatch metadata pickle (`3DMatch.pkl`, `3DLoMatch.pkl`, `val.pkl`, `train.pkl`).
///
/// # Errors
/// Pickle errors of [`pickle::read`]; [`DataError::BadRecord`] naming the record and key when a
/// dict lacks a key or holds the wrong type/shape.
pub fn read_metadata(path: &Path) -> Result<Vec<ThreeDMatchPair>> {
    let items = records(pickle::read(path)?, path)?;
    items
        .iter()
        .enumerate()
        .map(|(i, rec)| {
            let overlap = match field(rec, "overlap", path, i)? {
                Value::Float(x) if x.is_finite() => *x,
                other => {
                    return Err(DataError::BadRecord {
                        path: path.to_path_buf(),
                        index: i,
                        reason: format!("`overlap` is {other:?}, not a finite float"),
                    });
                }
            };
            let r = as_f64_array(
                field(rec, "rotation", path, i)?,
                "rotation",
                &[3, 3],
                path,
                i,
            )?;
            let t = as_f64_array(
                field(rec, "translation", path, i)?,
                "translation",
                &[3],
                path,
                i,
            )?;
            let mut m = Matrix4::identity();
            m.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&Matrix3::from_row_slice(&r));
            m.fixed_view_mut::<3, 1>(0, 3)
                .copy_from(&Vector3::from_column_slice(&t));
            Ok(ThreeDMatchPair {
                scene_name: as_str(field(rec, "scene_name", path, i)?, "scene_name", path, i)?,
                ref_frag_id: as_int(field(rec, "frag_id0", path, i)?, "frag_id0", path, i)?,
                src_frag_id: as_int(field(rec, "frag_id1", path, i)?, "frag_id1", path, i)?,
                overlap,
                ref_from_src_matrix: m,
                ref_path: as_str(field(rec, "pcd0", path, i)?, "pcd0", path, i)?,
                src_path: as_str(field(rec, "pcd1", path, i)?, "pcd1", path, i)?,
            })
        })
        .collect()
}

/// Reads a split file (`train_3dmatch.txt`, `val_3dmatch.txt`): one scene name per line.
///
/// # Errors
/// [`DataError::Io`]; [`DataError::Parse`] for a line with inner whitespace.
pub fn read_split(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut scenes = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if line.split_whitespace().count() != 1 {
            return Err(DataError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                reason: format!("`{line}` is not a single scene name"),
            });
        }
        scenes.push(line.to_owned());
    }
    Ok(scenes)
}

/// Whether `path` names a `.pth` fragment (a torch-saved array, the benchmark's distribution
/// format), which [`read_fragment`] reads and the cloud crate's readers do not.
pub fn is_pth(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("pth"))
}

/// Reads a fragment: legacy `.pth` (torch-saved numpy array) or any format of
/// [`se3et_cloud::io`] (`.npy`, `.ply`, ...).
///
/// # Errors
/// The reader's typed errors; every result is non-empty with finite coordinates.
pub fn read_fragment(path: &Path) -> Result<Vec<[f32; 3]>> {
    let points = if is_pth(path) {
        torch::read_pth_points(path)?
    } else {
        se3et_cloud::io::read(path)?.points
    };
    if points.is_empty() {
        return Err(DataError::TooFewPoints {
            what: path.display().to_string(),
            required: 1,
            actual: 0,
        });
    }
    Ok(points)
}

/// The ground-truth pose of a fragment from its `.info.txt` (the test set's files beside each
/// `cloud_bin_N.pth`): a header line (scene, sequence, first and last frame), then the 4×4
/// `world_from_fragment` matrix, row by row.
///
/// # Errors
/// [`DataError::Io`] for an unreadable file; [`DataError::Parse`] naming the line when it holds
/// fewer than 16 numbers after the header or a non-number; [`DataError::Geometry`] when the
/// matrix is not a rigid motion.
pub fn read_info_pose(path: &Path) -> Result<Isometry3<f64>> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut values = Vec::with_capacity(16);
    for (index, line) in text.lines().enumerate().skip(1) {
        for word in line.split_whitespace() {
            let value: f64 = word.parse().map_err(|_| DataError::Parse {
                path: path.to_path_buf(),
                line: index + 1,
                reason: format!("`{word}` is not a number"),
            })?;
            values.push(value);
        }
    }
    if values.len() != 16 {
        return Err(DataError::Parse {
            path: path.to_path_buf(),
            line: text.lines().count(),
            reason: format!(
                "expected a header line and a 4x4 matrix (16 numbers), got {} numbers",
                values.len()
            ),
        });
    }
    Ok(se3::isometry_from_matrix(&Matrix4::from_row_slice(
        &values,
    ))?)
}

/// Resolves a metadata path (`test/<scene>/cloud_bin_k.pth`) under `root`, falling back to the
/// same stem with `.npy` and then to `<root>/<scene>/cloud_bin_k.*` (the layout without the
/// subset folder), so pre-converted fragments are found.
pub fn resolve_fragment(root: &Path, relative: &str) -> PathBuf {
    let direct = root.join(relative);
    let rel = Path::new(relative);
    let mut candidates = vec![direct.clone(), direct.with_extension("npy")];
    let parts: Vec<_> = rel.components().collect();
    if parts.len() >= 2 {
        let tail: PathBuf = parts[parts.len() - 2..].iter().collect();
        let flat = root.join(tail);
        candidates.push(flat.with_extension("npy"));
        candidates.push(flat.clone());
        candidates.push(flat.with_extension("ply"));
    }
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .unwrap_or(direct)
}

/// Keeps at most `limit` points, a random subset in random order (the reference's
/// `np.random.permutation(N)[:limit]`, reference §1.2); unchanged when `N <= limit`.
pub fn apply_point_limit<R: Rng + ?Sized>(
    points: Vec<[f32; 3]>,
    limit: Option<usize>,
    rng: &mut R,
) -> Vec<[f32; 3]> {
    match limit {
        Some(limit) if points.len() > limit => {
            let mut order: Vec<usize> = (0..points.len()).collect();
            // Partial Fisher-Yates: the first `limit` entries are a uniform random subset.
            for i in 0..limit {
                let j = rng.random_range(i..order.len());
                order.swap(i, j);
            }
            order[..limit].iter().map(|&i| points[i]).collect()
        }
        _ => points,
    }
}

/// The 3DMatch training augmentation (reference §2.3 `_augment_point_cloud`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ThreeDMatchAugmentation {
    /// Scale of the Euler angles: `U[0, 2pi * rotation_scale)^3` (reference: 1.0).
    pub rotation_scale: f64,
    /// Uniform noise amplitude in metres: `(rand - 0.5) * noise_m` (reference: 0.005).
    pub noise_m: f64,
}

impl Default for ThreeDMatchAugmentation {
    fn default() -> Self {
        Self {
            rotation_scale: 1.0,
            noise_m: 0.005,
        }
    }
}

/// Adds `(rand - 0.5) * amplitude` to every coordinate.
pub fn add_uniform_noise<R: Rng + ?Sized>(points: &mut [[f32; 3]], amplitude: f64, rng: &mut R) {
    if amplitude == 0.0 {
        return;
    }
    for p in points {
        for c in p.iter_mut() {
            *c += ((rng.random::<f64>() - 0.5) * amplitude) as f32;
        }
    }
}

/// Applies `transform` to points in place (f64 arithmetic).
pub fn transform_in_place(points: &mut [[f32; 3]], transform: &Isometry3<f64>) {
    for p in points {
        *p = se3::transform_point(transform, p);
    }
}

impl ThreeDMatchAugmentation {
    /// Augments one pair in place and returns the updated `ref_from_src`.
    ///
    /// Euler zyx angles `U[0, 2pi)^3`; with p = 0.5 the ref cloud is rotated (`T <- aug * T`),
    /// otherwise the src (`T <- T * aug^-1`); then uniform noise on both (reference §2.3).
    pub fn apply<R: Rng + ?Sized>(
        &self,
        ref_points: &mut [[f32; 3]],
        src_points: &mut [[f32; 3]],
        ref_from_src: &Isometry3<f64>,
        rng: &mut R,
    ) -> Isometry3<f64> {
        let tau = std::f64::consts::TAU * self.rotation_scale;
        let angles = [
            rng.random::<f64>() * tau,
            rng.random::<f64>() * tau,
            rng.random::<f64>() * tau,
        ];
        let aug = Isometry3::from_parts(
            nalgebra::Translation3::identity(),
            so3::euler_zyx_to_rotation(&angles).into(),
        );
        let gt = if rng.random::<f64>() > 0.5 {
            transform_in_place(ref_points, &aug);
            aug * ref_from_src
        } else {
            transform_in_place(src_points, &aug);
            ref_from_src * aug.inverse()
        };
        add_uniform_noise(ref_points, self.noise_m, rng);
        add_uniform_noise(src_points, self.noise_m, rng);
        gt
    }
}

/// The rotated benchmark (reference §2.3, `rotated=True`): ref and src each rotated by the
/// reference's `random_sample_rotation_v2` (not uniform on SO(3)); returns the updated GT.
pub fn rotate_for_benchmark<R: Rng + ?Sized>(
    ref_points: &mut [[f32; 3]],
    src_points: &mut [[f32; 3]],
    ref_from_src: &Isometry3<f64>,
    rng: &mut R,
) -> Isometry3<f64> {
    let ref_rot = Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        so3::reference_random_rotation_v2(rng).into(),
    );
    let src_rot = Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        so3::reference_random_rotation_v2(rng).into(),
    );
    transform_in_place(ref_points, &ref_rot);
    transform_in_place(src_points, &src_rot);
    ref_rot * ref_from_src * src_rot.inverse()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect()
    }

    fn max_residual(a: &[[f32; 3]], b: &[[f32; 3]], t: &Isometry3<f64>) -> f64 {
        a.iter()
            .zip(b)
            .map(|(p, q)| {
                let tp = se3::transform_point(t, q);
                (0..3)
                    .map(|k| f64::from(tp[k] - p[k]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn augmentation_keeps_corresponding_points_aligned_under_the_updated_gt() {
        let mut rng = StdRng::seed_from_u64(3);
        let src = cloud(200, 1);
        let gt = Isometry3::new(Vector3::new(0.3, -0.2, 1.0), Vector3::new(0.1, 0.5, -0.3));
        let reference = se3::transform_points(&gt, &src);
        let aug = ThreeDMatchAugmentation::default();
        let mut rotated_ref = 0;
        for _ in 0..20 {
            let (mut r, mut s) = (reference.clone(), src.clone());
            let new_gt = aug.apply(&mut r, &mut s, &gt, &mut rng);
            let (mut r0, mut s0) = (reference.clone(), src.clone());
            let noiseless = ThreeDMatchAugmentation {
                noise_m: 0.0,
                ..aug
            };
            noiseless.apply(&mut r0, &mut s0, &gt, &mut rng);
            // Exactly one of the two clouds is rotated.
            assert!((r0 == reference) != (s0 == src));
            if r0 != reference {
                rotated_ref += 1;
            }
            // Noise in a +-2.5 mm cube on each side: residual at most 2 * 2.5 * sqrt(3) mm.
            assert!(max_residual(&r, &s, &new_gt) < 0.0087);
        }
        assert!(
            rotated_ref > 3 && rotated_ref < 17,
            "ref rotated {rotated_ref}/20 times"
        );
    }

    #[test]
    fn rotated_benchmark_gt_aligns_the_rotated_clouds() {
        let mut rng = StdRng::seed_from_u64(9);
        let src = cloud(100, 2);
        let gt = Isometry3::new(Vector3::new(1.0, 0.0, 0.5), Vector3::new(0.0, 0.2, 0.0));
        let mut r = se3::transform_points(&gt, &src);
        let mut s = src.clone();
        let new_gt = rotate_for_benchmark(&mut r, &mut s, &gt, &mut rng);
        assert!(s != src);
        assert!(max_residual(&r, &s, &new_gt) < 1e-5);
    }

    #[test]
    fn fragment_paths_fall_back_to_converted_npy_files() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dir.path().join("7-scenes-x");
        std::fs::create_dir_all(&scene).unwrap();
        let cloud = se3et_cloud::PointCloud {
            points: cloud(10, 1),
            ..Default::default()
        };
        se3et_cloud::io::write(scene.join("cloud_bin_3.npy"), &cloud).unwrap();
        let found = resolve_fragment(dir.path(), "test/7-scenes-x/cloud_bin_3.pth");
        assert_eq!(found, scene.join("cloud_bin_3.npy"));
        assert_eq!(read_fragment(&found).unwrap(), cloud.points);
        let missing = resolve_fragment(dir.path(), "test/7-scenes-x/cloud_bin_4.pth");
        assert!(matches!(read_fragment(&missing), Err(DataError::Io { .. })));
    }

    #[test]
    fn point_limit_keeps_a_seeded_subset_of_distinct_input_points() {
        let points = cloud(1000, 4);
        let a = apply_point_limit(points.clone(), Some(100), &mut StdRng::seed_from_u64(5));
        let b = apply_point_limit(points.clone(), Some(100), &mut StdRng::seed_from_u64(5));
        assert_eq!(a, b);
        assert_eq!(a.len(), 100);
        let mut sorted: Vec<_> = a
            .iter()
            .map(|p| points.iter().position(|q| q == p).unwrap())
            .collect();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 100);
        assert_eq!(
            apply_point_limit(points.clone(), Some(5000), &mut StdRng::seed_from_u64(5)),
            points
        );
    }

    #[test]
    fn info_poses_are_read_as_written_and_bad_files_name_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cloud_bin_0.info.txt");
        // The layout of the test set's files: a tab-separated header, then the matrix.
        std::fs::write(
            &path,
            "7-scenes-redkitchen\t seq-01\t 0\t 49\t\n\
             0.0 -1.0 0.0 1.5\n1.0 0.0 0.0 -2.0\n0.0 0.0 1.0 0.25\n0.0 0.0 0.0 1.0\n",
        )
        .unwrap();
        let pose = read_info_pose(&path).unwrap();
        let moved = se3::transform_point(&pose, &[1.0, 0.0, 0.0]);
        assert_eq!(moved, [1.5, -1.0, 0.25]);
        std::fs::write(&path, "header\n1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
        let err = read_info_pose(&path).unwrap_err().to_string();
        assert!(
            err.contains("cloud_bin_0.info.txt") && err.contains("12 numbers"),
            "{err}"
        );
        std::fs::write(&path, "header\n1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n").unwrap();
        let err = read_info_pose(&path).unwrap_err().to_string();
        assert!(err.contains(":3:") && err.contains("`x`"), "{err}");
        assert!(matches!(
            read_info_pose(&dir.path().join("missing.info.txt")),
            Err(DataError::Io { .. })
        ));
    }
}
