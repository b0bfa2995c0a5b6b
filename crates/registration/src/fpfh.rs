//! FPFH features (Rusu et al. 2009) exactly as Open3D's `compute_fpfh_feature` defines them.
//!
//! 1. SPFH of every point: for each neighbour (the point itself skipped), the Darboux-frame pair
//!    features (alpha, phi, theta) are binned into 11 bins each, every neighbour adding
//!    `100 / (num_neighbours - 1)`; 33 values.
//! 2. FPFH of a point: the sum over its neighbours of their SPFH weighted by `1 / d²` (squared
//!    distance, as Open3D), each 11-bin block rescaled to sum to 100, plus the point's own SPFH.
//!
//! Computed in f64 (as Open3D) and stored in f32.

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::RegistrationError;
use crate::normals::{NeighborSearch, PointIndex, check_points, validate_search};

/// Length of an FPFH descriptor: 3 angle features x 11 bins.
pub const FPFH_DIM: usize = 33;

/// Bins per angle feature.
const NUM_BINS: usize = 11;

/// One FPFH descriptor.
pub type FpfhFeature = [f32; FPFH_DIM];

/// Configuration of [`compute_fpfh`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FpfhConfig {
    /// Neighbourhood of each point. Default: hybrid, radius 0.25 m, at most 100 neighbours (the
    /// Open3D global-registration tutorial at a 5 cm voxel: 5 voxels, 100).
    pub search: NeighborSearch,
}

impl Default for FpfhConfig {
    fn default() -> Self {
        Self {
            search: NeighborSearch::Hybrid {
                radius_m: 0.25,
                max_nn: 100,
            },
        }
    }
}

/// The pair features of Open3D's `ComputePairFeatures`: `[alpha, phi, theta, distance]`.
///
/// The source of the Darboux frame is the point whose normal makes the smaller angle with the
/// line joining the two. Returns all zeros for coincident points or when the frame is undefined
/// (normal parallel to the joining line), as Open3D does.
pub fn pair_features(
    p1: &Vector3<f64>,
    n1: &Vector3<f64>,
    p2: &Vector3<f64>,
    n2: &Vector3<f64>,
) -> [f64; 4] {
    let mut dp2p1 = p2 - p1;
    let distance = dp2p1.norm();
    if distance == 0.0 {
        return [0.0; 4];
    }
    let angle1 = n1.dot(&dp2p1) / distance;
    let angle2 = n2.dot(&dp2p1) / distance;
    let (source_normal, target_normal, theta) = if angle1.abs().acos() > angle2.abs().acos() {
        dp2p1 = -dp2p1;
        (n2, n1, -angle2)
    } else {
        (n1, n2, angle1)
    };
    let v = dp2p1.cross(source_normal);
    let v_norm = v.norm();
    if v_norm == 0.0 {
        return [0.0; 4];
    }
    let v = v / v_norm;
    let w = source_normal.cross(&v);
    let phi = v.dot(target_normal);
    let alpha = w.dot(target_normal).atan2(source_normal.dot(target_normal));
    [alpha, phi, theta, distance]
}

/// The bin of `value` in `[lo, lo + width)` split into 11, clamped as Open3D.
fn bin(value: f64, lo: f64, width: f64) -> usize {
    let index = (NUM_BINS as f64 * (value - lo) / width).floor();
    // The float -> usize cast saturates negatives (and NaN) to 0, Open3D's lower clamp.
    (index as usize).min(NUM_BINS - 1)
}

/// Computes one FPFH descriptor per point.
///
/// Points with no neighbour besides themselves get an all-zero descriptor (as Open3D).
///
/// # Errors
/// [`RegistrationError::EmptyInput`] / [`RegistrationError::NonFinite`] for bad points or
/// normals, [`RegistrationError::LengthMismatch`] when `normals` does not have one entry per
/// point, [`RegistrationError::InvalidConfig`] for a bad search.
pub fn compute_fpfh(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    config: &FpfhConfig,
) -> Result<Vec<FpfhFeature>, RegistrationError> {
    validate_search(&config.search, "fpfh.search")?;
    if normals.len() != points.len() {
        return Err(RegistrationError::LengthMismatch {
            what: "fpfh points vs normals",
            left: points.len(),
            right: normals.len(),
        });
    }
    check_points(normals, "fpfh normals")?;
    let index = PointIndex::new(points)?;
    let pts: Vec<Vector3<f64>> = index.points().iter().map(|p| Vector3::from(*p)).collect();
    let nrm: Vec<Vector3<f64>> = normals
        .iter()
        .map(|n| Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2])))
        .collect();
    // Both passes use the same neighbourhoods; Open3D searches twice with the same result.
    let neighbors: Vec<Vec<(u32, f64)>> = index
        .points()
        .par_iter()
        .map(|p| {
            let mut out = Vec::new();
            index.search(p, &config.search, &mut out);
            out
        })
        .collect();
    let spfh: Vec<[f64; FPFH_DIM]> = (0..pts.len())
        .into_par_iter()
        .map(|i| spfh_of(i, &pts, &nrm, &neighbors[i]))
        .collect();
    let features = (0..pts.len())
        .into_par_iter()
        .map(|i| fpfh_of(i, &spfh, &neighbors[i]))
        .collect();
    Ok(features)
}

/// SPFH of point `i` (Open3D `ComputeSPFHFeature`); `neighbors[0]` is the point itself.
fn spfh_of(
    i: usize,
    pts: &[Vector3<f64>],
    nrm: &[Vector3<f64>],
    neighbors: &[(u32, f64)],
) -> [f64; FPFH_DIM] {
    let mut hist = [0.0; FPFH_DIM];
    if neighbors.len() <= 1 {
        return hist;
    }
    let increment = 100.0 / (neighbors.len() - 1) as f64;
    for &(j, _) in &neighbors[1..] {
        let j = j as usize;
        let pf = pair_features(&pts[i], &nrm[i], &pts[j], &nrm[j]);
        hist[bin(pf[0], -std::f64::consts::PI, 2.0 * std::f64::consts::PI)] += increment;
        hist[NUM_BINS + bin(pf[1], -1.0, 2.0)] += increment;
        hist[2 * NUM_BINS + bin(pf[2], -1.0, 2.0)] += increment;
    }
    hist
}

/// FPFH of point `i` from the SPFH of its neighbours (Open3D `ComputeFPFHFeature`).
fn fpfh_of(i: usize, spfh: &[[f64; FPFH_DIM]], neighbors: &[(u32, f64)]) -> FpfhFeature {
    let mut feature = [0.0f64; FPFH_DIM];
    if neighbors.len() <= 1 {
        return [0.0; FPFH_DIM];
    }
    let mut sums = [0.0f64; 3];
    for &(j, d2) in &neighbors[1..] {
        if d2 == 0.0 {
            continue;
        }
        for (k, value) in spfh[j as usize].iter().enumerate() {
            let weighted = value / d2;
            sums[k / NUM_BINS] += weighted;
            feature[k] += weighted;
        }
    }
    for sum in &mut sums {
        if *sum != 0.0 {
            *sum = 100.0 / *sum;
        }
    }
    let mut out = [0.0f32; FPFH_DIM];
    for k in 0..FPFH_DIM {
        out[k] = (feature[k] * sums[k / NUM_BINS] + spfh[i][k]) as f32;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::normals::{NormalConfig, estimate_normals};
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    /// A straight transcription of Open3D's two loops with brute-force neighbour search.
    fn naive_fpfh(
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
        radius: f64,
        max_nn: usize,
    ) -> Vec<Vec<f64>> {
        let p: Vec<Vector3<f64>> = points
            .iter()
            .map(|q| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64))
            .collect();
        let n: Vec<Vector3<f64>> = normals
            .iter()
            .map(|q| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64))
            .collect();
        let neighbors = |i: usize| -> Vec<(usize, f64)> {
            let mut all: Vec<(usize, f64)> = (0..p.len())
                .map(|j| (j, (p[j] - p[i]).norm_squared()))
                .collect();
            all.sort_by(|a, b| a.1.partial_cmp(&b.1).unwrap().then(a.0.cmp(&b.0)));
            all.truncate(max_nn);
            all.retain(|a| a.1 < radius * radius);
            all
        };
        let to_bin = |v: f64, lo: f64, w: f64| -> usize {
            let mut h = (11.0 * (v - lo) / w).floor() as i64;
            if h < 0 {
                h = 0;
            }
            if h >= 11 {
                h = 10;
            }
            h as usize
        };
        let spfh: Vec<Vec<f64>> = (0..p.len())
            .map(|i| {
                let nb = neighbors(i);
                let mut h = vec![0.0; 33];
                if nb.len() > 1 {
                    let inc = 100.0 / (nb.len() - 1) as f64;
                    for &(j, _) in &nb[1..] {
                        let f = pair_features(&p[i], &n[i], &p[j], &n[j]);
                        h[to_bin(f[0], -std::f64::consts::PI, 2.0 * std::f64::consts::PI)] += inc;
                        h[11 + to_bin(f[1], -1.0, 2.0)] += inc;
                        h[22 + to_bin(f[2], -1.0, 2.0)] += inc;
                    }
                }
                h
            })
            .collect();
        (0..p.len())
            .map(|i| {
                let nb = neighbors(i);
                let mut f = vec![0.0; 33];
                if nb.len() > 1 {
                    let mut sum = [0.0; 3];
                    for &(j, d2) in &nb[1..] {
                        if d2 == 0.0 {
                            continue;
                        }
                        for k in 0..33 {
                            sum[k / 11] += spfh[j][k] / d2;
                            f[k] += spfh[j][k] / d2;
                        }
                    }
                    for k in 0..33 {
                        let s = if sum[k / 11] != 0.0 {
                            100.0 / sum[k / 11]
                        } else {
                            0.0
                        };
                        f[k] = f[k] * s + spfh[i][k];
                    }
                }
                f
            })
            .collect()
    }

    fn wavy_surface(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let x = rng.random::<f32>();
                let y = rng.random::<f32>();
                [x, y, 0.1 * (6.0 * x).sin() * (4.0 * y).cos() + 1.5]
            })
            .collect()
    }

    #[test]
    fn fpfh_matches_a_naive_per_point_loop_with_brute_force_neighbours() {
        let points = wavy_surface(600, 1);
        let normals = estimate_normals(&points, &NormalConfig::default()).unwrap();
        let config = FpfhConfig {
            search: NeighborSearch::Hybrid {
                radius_m: 0.15,
                max_nn: 40,
            },
        };
        let ours = compute_fpfh(&points, &normals, &config).unwrap();
        let naive = naive_fpfh(&points, &normals, 0.15, 40);
        for (a, b) in ours.iter().zip(&naive) {
            for k in 0..FPFH_DIM {
                assert!((a[k] as f64 - b[k]).abs() < 1e-3, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn fpfh_blocks_sum_to_two_hundred_for_points_with_neighbours() {
        let points = wavy_surface(500, 2);
        let normals = estimate_normals(&points, &NormalConfig::default()).unwrap();
        let feats = compute_fpfh(&points, &normals, &FpfhConfig::default()).unwrap();
        for f in feats {
            for block in f.chunks(NUM_BINS) {
                // 100 from the normalised neighbour sum + 100 from the point's own SPFH.
                let s: f32 = block.iter().sum();
                assert!((s - 200.0).abs() < 1e-2, "{s}");
            }
        }
    }

    #[test]
    fn fpfh_is_invariant_to_a_rigid_motion_of_cloud_and_normals() {
        let points = wavy_surface(400, 3);
        let normals = estimate_normals(&points, &NormalConfig::default()).unwrap();
        let rotation = nalgebra::Rotation3::from_euler_angles(0.3, -1.1, 2.0);
        let shift = Vector3::new(0.5, -2.0, 0.25);
        let moved = |v: &[f32; 3], with_shift: bool| {
            let r = rotation * Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
                + if with_shift { shift } else { Vector3::zeros() };
            [r.x as f32, r.y as f32, r.z as f32]
        };
        let points2: Vec<_> = points.iter().map(|p| moved(p, true)).collect();
        let normals2: Vec<_> = normals.iter().map(|n| moved(n, false)).collect();
        let a = compute_fpfh(&points, &normals, &FpfhConfig::default()).unwrap();
        let b = compute_fpfh(&points2, &normals2, &FpfhConfig::default()).unwrap();
        let mut max_diff = 0.0f32;
        let mut num_far = 0;
        for (x, y) in a.iter().zip(&b) {
            let d = x
                .iter()
                .zip(y)
                .map(|(u, v)| (u - v).abs())
                .fold(0.0, f32::max);
            max_diff = max_diff.max(d);
            // A value on a bin edge can move one bin after f32 rounding of the moved cloud.
            if d > 1e-2 {
                num_far += 1;
            }
        }
        assert!(
            num_far * 50 < a.len(),
            "{num_far} of {} differ (max {max_diff})",
            a.len()
        );
    }

    #[test]
    fn pair_features_of_a_known_configuration_match_hand_computation() {
        // p1 at the origin with normal z, p2 on the x axis with a normal tilted in the x-z plane.
        let p1 = Vector3::new(0.0, 0.0, 0.0);
        let n1 = Vector3::new(0.0, 0.0, 1.0);
        let p2 = Vector3::new(1.0, 0.0, 0.0);
        let t = 0.4f64;
        let n2 = Vector3::new(t.sin(), 0.0, t.cos());
        let f = pair_features(&p1, &n1, &p2, &n2);
        // angle1 = 0, angle2 = sin t: n2 is closer to the joining line, so p2 is the source.
        // u = n2, d = p1 - p2 = -x, v = d x u / |.| = y, w = u x v = (-cos t, 0, sin t).
        assert!((f[2] + t.sin()).abs() < 1e-12);
        assert!(f[1].abs() < 1e-12);
        assert!((f[0] - t).abs() < 1e-12);
        assert!((f[3] - 1.0).abs() < 1e-12);
        assert_eq!(pair_features(&p1, &n1, &p1, &n2), [0.0; 4]);
        // Normal along the joining line: the frame is undefined.
        assert_eq!(
            pair_features(&p1, &Vector3::x(), &p2, &Vector3::x()),
            [0.0; 4]
        );
    }

    #[test]
    fn isolated_points_get_zero_descriptors_and_bad_input_is_rejected() {
        let points = vec![[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let normals = vec![[0.0, 0.0, 1.0]; 2];
        let f = compute_fpfh(&points, &normals, &FpfhConfig::default()).unwrap();
        assert!(f.iter().all(|d| d.iter().all(|&v| v == 0.0)));
        assert!(matches!(
            compute_fpfh(&points, &normals[..1], &FpfhConfig::default()),
            Err(RegistrationError::LengthMismatch { .. })
        ));
        assert!(matches!(
            compute_fpfh(
                &points,
                &[[0.0, f32::INFINITY, 0.0]; 2],
                &FpfhConfig::default()
            ),
            Err(RegistrationError::NonFinite { index: 0, .. })
        ));
        assert!(matches!(
            compute_fpfh(&[], &[], &FpfhConfig::default()),
            Err(RegistrationError::EmptyInput { .. })
        ));
    }
}
