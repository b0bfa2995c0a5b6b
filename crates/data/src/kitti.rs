//! KITTI odometry: velodyne scans, the metadata pair lists with refined GT, the 10 m pair rule,
//! the training augmentation and the cross-dataset protocol (reference §2.3).

use std::path::Path;

use nalgebra::{Isometry3, Matrix4, Translation3, Vector3};
use rand::{Rng, RngExt};
use se3et_geometry::{se3, so3};
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::pickle;
use crate::threedmatch::{
    add_uniform_noise, as_f64_array, as_int, as_str, field, records, transform_in_place,
};

/// One pair of a KITTI metadata pickle (`ref = pcd0` = frame0, `src = pcd1` = frame1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KittiPair {
    /// Sequence number.
    pub seq_id: usize,
    /// Reference frame.
    pub ref_frame: usize,
    /// Source frame.
    pub src_frame: usize,
    /// Refined GT mapping src into ref, as stored.
    pub ref_from_src_matrix: Matrix4<f64>,
    /// `pcd0`, relative to the KITTI root (e.g. `downsampled/08/000014.npy`).
    pub ref_path: String,
    /// `pcd1`.
    pub src_path: String,
}

impl KittiPair {
    /// The GT as an isometry.
    ///
    /// # Errors
    /// [`DataError::Geometry`] when the stored matrix is not a rigid motion.
    pub fn ref_from_src(&self) -> Result<Isometry3<f64>> {
        Ok(se3::isometry_from_matrix(&self.ref_from_src_matrix)?)
    }
}

/// Reads `Kitti/{train,val,test}.pkl`.
///
/// # Errors
/// Pickle errors; [`DataError::BadRecord`] naming the record and key.
pub fn read_metadata(path: &Path) -> Result<Vec<KittiPair>> {
    let items = records(pickle::read(path)?, path)?;
    items
        .iter()
        .enumerate()
        .map(|(i, rec)| {
            let m = as_f64_array(
                field(rec, "transform", path, i)?,
                "transform",
                &[4, 4],
                path,
                i,
            )?;
            Ok(KittiPair {
                seq_id: as_int(field(rec, "seq_id", path, i)?, "seq_id", path, i)?,
                ref_frame: as_int(field(rec, "frame0", path, i)?, "frame0", path, i)?,
                src_frame: as_int(field(rec, "frame1", path, i)?, "frame1", path, i)?,
                ref_from_src_matrix: Matrix4::from_row_slice(&m),
                ref_path: as_str(field(rec, "pcd0", path, i)?, "pcd0", path, i)?,
                src_path: as_str(field(rec, "pcd1", path, i)?, "pcd1", path, i)?,
            })
        })
        .collect()
}

/// Reads a velodyne `.bin` scan (float32 x y z intensity), or a pre-downsampled `.npy`.
///
/// # Errors
/// The cloud reader's typed errors (length not a multiple of 16 bytes, NaN, ...).
pub fn read_scan(path: &Path) -> Result<Vec<[f32; 3]>> {
    Ok(se3et_cloud::io::read(path)?.points)
}

/// Reads a KITTI odometry `poses/XX.txt` (12 numbers per line: the top 3x4 of `world_from_cam0`).
///
/// # Errors
/// [`DataError::Io`]; [`DataError::Parse`] naming the line.
pub fn read_poses(path: &Path) -> Result<Vec<Isometry3<f64>>> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut poses = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let parse_err = |reason: String| DataError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            reason,
        };
        let values = line
            .split_whitespace()
            .map(|t| {
                t.parse::<f64>()
                    .map_err(|_| parse_err(format!("`{t}` is not a number")))
            })
            .collect::<Result<Vec<f64>>>()?;
        if values.len() != 12 {
            return Err(parse_err(format!("{} numbers, expected 12", values.len())));
        }
        let mut m = Matrix4::identity();
        for r in 0..3 {
            for c in 0..4 {
                m[(r, c)] = values[4 * r + c];
            }
        }
        poses.push(se3::isometry_from_matrix(&m).map_err(|e| parse_err(e.to_string()))?);
    }
    Ok(poses)
}

/// The FCGF/GeoTransformer pair rule: from frame `i`, look at the next 100 frames, take the
/// first `j` more than `min_distance_m` (10 m) away, pair `(i, j - 1)`, continue at `j`.
/// Returns `(ref_frame, src_frame)` indices into `positions`.
pub fn distance_pairs(positions: &[Vector3<f64>], min_distance_m: f64) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    let mut current = 0;
    while current < positions.len() {
        let window = current..(current + 100).min(positions.len());
        match window
            .clone()
            .find(|&j| (positions[j] - positions[current]).norm() > min_distance_m)
        {
            None => current += 1,
            Some(j) => {
                // The official code subtracts one: the last frame within the distance.
                let next = j - 1;
                pairs.push((current, next));
                current = next + 1;
            }
        }
    }
    pairs
}

/// The KITTI training augmentation (reference §2.3), applied in the reference's order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct KittiAugmentation {
    /// Uniform noise amplitude in metres (reference: 0.01).
    pub noise_m: f64,
    /// Euler zyx angle scale, `U[0, 2pi * rotation_scale)^3` (reference: 1.0).
    pub rotation_scale: f64,
    /// Common scale range `U[min, max]` (reference: [0.8, 1.2]).
    pub scale_range: [f64; 2],
    /// Per-cloud shift `U[-shift_m, shift_m]^3` (reference: 2.0).
    pub shift_m: f64,
}

impl Default for KittiAugmentation {
    fn default() -> Self {
        Self {
            noise_m: 0.01,
            rotation_scale: 1.0,
            scale_range: [0.8, 1.2],
            shift_m: 2.0,
        }
    }
}

impl KittiAugmentation {
    /// Augments a pair in place and returns the updated `ref_from_src`: noise, rotation of ref
    /// or src (p = 0.5), common scale of both clouds and of `t`, independent shifts
    /// (`t <- -R src_shift + t + ref_shift`).
    pub fn apply<R: Rng + ?Sized>(
        &self,
        ref_points: &mut [[f32; 3]],
        src_points: &mut [[f32; 3]],
        ref_from_src: &Isometry3<f64>,
        rng: &mut R,
    ) -> Isometry3<f64> {
        add_uniform_noise(ref_points, self.noise_m, rng);
        add_uniform_noise(src_points, self.noise_m, rng);
        let tau = std::f64::consts::TAU * self.rotation_scale;
        let angles = [
            rng.random::<f64>() * tau,
            rng.random::<f64>() * tau,
            rng.random::<f64>() * tau,
        ];
        let aug = Isometry3::from_parts(
            Translation3::identity(),
            so3::euler_zyx_to_rotation(&angles).into(),
        );
        let mut gt = if rng.random::<f64>() > 0.5 {
            transform_in_place(ref_points, &aug);
            aug * ref_from_src
        } else {
            transform_in_place(src_points, &aug);
            ref_from_src * aug.inverse()
        };
        let [lo, hi] = self.scale_range;
        let scale = lo + (hi - lo) * rng.random::<f64>();
        scale_points(ref_points, scale);
        scale_points(src_points, scale);
        gt.translation.vector *= scale;
        let mut shift = || {
            Vector3::new(
                (rng.random::<f64>() * 2.0 - 1.0) * self.shift_m,
                (rng.random::<f64>() * 2.0 - 1.0) * self.shift_m,
                (rng.random::<f64>() * 2.0 - 1.0) * self.shift_m,
            )
        };
        let ref_shift = shift();
        let src_shift = shift();
        shift_points(ref_points, &ref_shift);
        shift_points(src_points, &src_shift);
        gt.translation.vector = -(gt.rotation * src_shift) + gt.translation.vector + ref_shift;
        gt
    }
}

fn scale_points(points: &mut [[f32; 3]], scale: f64) {
    for p in points {
        for c in p.iter_mut() {
            *c = (f64::from(*c) * scale) as f32;
        }
    }
}

fn shift_points(points: &mut [[f32; 3]], shift: &Vector3<f64>) {
    for p in points {
        for k in 0..3 {
            p[k] = (f64::from(p[k]) + shift[k]) as f32;
        }
    }
}

/// The cross-dataset (`kitti_test`) protocol: keep points within `crop_radius_m` (30 m) of the
/// sensor, subsample to `point_limit`, scale points AND the GT translation by `scale` (0.1).
///
/// The reference (§2.3) crops and scales the points only when `N > point_limit` but always
/// scales the translation, which misaligns small clouds; here the crop and the scale are always
/// applied, so the returned GT is consistent with the returned points.
pub fn cross_dataset_protocol<R: Rng + ?Sized>(
    points: Vec<[f32; 3]>,
    crop_radius_m: f32,
    point_limit: Option<usize>,
    scale: f64,
    rng: &mut R,
) -> Vec<[f32; 3]> {
    let r2 = crop_radius_m * crop_radius_m;
    let cropped: Vec<_> = points
        .into_iter()
        .filter(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < r2)
        .collect();
    let mut kept = crate::threedmatch::apply_point_limit(cropped, point_limit, rng);
    scale_points(&mut kept, scale);
    kept
}

/// The GT that goes with [`cross_dataset_protocol`] applied to both clouds.
pub fn cross_dataset_gt(ref_from_src: &Isometry3<f64>, scale: f64) -> Isometry3<f64> {
    let mut gt = *ref_from_src;
    gt.translation.vector *= scale;
    gt
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    #[test]
    fn kitti_augmentation_keeps_pairs_aligned_under_the_updated_gt() {
        let mut rng = StdRng::seed_from_u64(11);
        let src: Vec<[f32; 3]> = (0..200)
            .map(|_| {
                [
                    rng.random::<f32>() * 20.0,
                    rng.random::<f32>() * 20.0,
                    rng.random::<f32>(),
                ]
            })
            .collect();
        let gt = Isometry3::new(Vector3::new(9.0, 1.0, 0.2), Vector3::new(0.0, 0.0, 0.3));
        let aug = KittiAugmentation {
            noise_m: 0.0,
            ..KittiAugmentation::default()
        };
        for _ in 0..10 {
            let mut r = se3::transform_points(&gt, &src);
            let mut s = src.clone();
            let new_gt = aug.apply(&mut r, &mut s, &gt, &mut rng);
            for (p, q) in r.iter().zip(&s) {
                let tq = se3::transform_point(&new_gt, q);
                assert!(
                    (0..3).all(|k| (tq[k] - p[k]).abs() < 1e-4),
                    "{tq:?} vs {p:?}"
                );
            }
        }
    }

    #[test]
    fn cross_dataset_protocol_scales_points_and_translation_consistently() {
        let mut rng = StdRng::seed_from_u64(1);
        let src: Vec<[f32; 3]> = (0..300)
            .map(|i| [(i as f32) * 0.2 - 30.0, 1.0, 0.5])
            .collect();
        let gt = Isometry3::new(Vector3::new(5.0, 0.0, 0.0), Vector3::zeros());
        let reference = se3::transform_points(&gt, &src);
        let s = cross_dataset_protocol(src.clone(), 1000.0, None, 0.1, &mut rng);
        let r = cross_dataset_protocol(reference, 1000.0, None, 0.1, &mut rng);
        let g = cross_dataset_gt(&gt, 0.1);
        for (p, q) in r.iter().zip(&s) {
            let tq = se3::transform_point(&g, q);
            assert!((0..3).all(|k| (tq[k] - p[k]).abs() < 1e-5));
        }
        let cropped = cross_dataset_protocol(src, 30.0, None, 1.0, &mut rng);
        assert!(cropped.iter().all(|p| p[0].hypot(p[1]).hypot(p[2]) < 30.0));
        assert!(cropped.len() < 300 && cropped.len() > 200);
    }

    #[test]
    fn scans_and_poses_read_back_and_bad_lines_are_typed_errors() {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("000000.bin");
        let cloud = se3et_cloud::PointCloud {
            points: vec![[1.0, 2.0, 3.0], [-4.0, 5.5, 0.25]],
            intensity: Some(vec![0.1, 0.9]),
            ..Default::default()
        };
        se3et_cloud::io::write(&bin, &cloud).unwrap();
        assert_eq!(read_scan(&bin).unwrap(), cloud.points);
        std::fs::write(&bin, [0u8; 15]).unwrap();
        assert!(matches!(read_scan(&bin), Err(DataError::Cloud(_))));
        let poses = dir.path().join("00.txt");
        std::fs::write(
            &poses,
            "1 0 0 0.5 0 1 0 -1 0 0 1 2\n1 0 0 1.5 0 1 0 0 0 0 1 2\n",
        )
        .unwrap();
        let read = read_poses(&poses).unwrap();
        assert_eq!(read.len(), 2);
        assert!((read[1].translation.vector - Vector3::new(1.5, 0.0, 2.0)).norm() < 1e-12);
        std::fs::write(
            &poses,
            "1 0 0 0.5 0 1 0 -1 0 0 1 2\n1 0 0 x 0 1 0 0 0 0 1 2\n",
        )
        .unwrap();
        assert!(matches!(
            read_poses(&poses),
            Err(DataError::Parse { line: 2, .. })
        ));
    }

    #[test]
    fn distance_pairs_follow_the_fcgf_rule_on_a_straight_track() {
        // One metre per frame: from 0 the first frame > 10 m is 11, so the pair is (0, 10).
        let positions: Vec<_> = (0..35)
            .map(|i| Vector3::new(f64::from(i), 0.0, 0.0))
            .collect();
        assert_eq!(
            distance_pairs(&positions, 10.0),
            vec![(0, 10), (11, 21), (22, 32)]
        );
    }
}
