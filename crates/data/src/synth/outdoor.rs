//! Procedural streets scanned by a rotating 64-beam LiDAR (KITTI-like), pairs at least 10 m apart.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use serde::{Deserialize, Serialize};

use super::not_positive;
use super::raycast::{Primitive, Scene};
use super::{SyntheticPair, SyntheticScene, overlap_ratio, sub_rng, uniform};
use crate::error::{DataError, Result};

/// Settings of the outdoor generator (metres, degrees where suffixed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OutdoorConfig {
    /// Number of laser beams (64).
    pub num_beams: usize,
    /// Highest beam elevation (+2.0 deg).
    pub elevation_max_deg: f64,
    /// Lowest beam elevation (-24.8 deg).
    pub elevation_min_deg: f64,
    /// Azimuth step (0.5 deg; the HDL-64E's 0.17 deg costs 3x more rays for the same 0.3 m voxels).
    pub azimuth_step_deg: f64,
    /// Maximum range (120 m).
    pub max_range_m: f64,
    /// Minimum range (2.5 m: the car body).
    pub min_range_m: f64,
    /// Range noise sigma (0.02 m).
    pub noise_m: f64,
    /// Sensor height above the ground (1.73 m).
    pub sensor_height_m: f64,
    /// Scans along the street (12).
    pub num_scans: usize,
    /// Distance driven between scans (2.5 m).
    pub scan_spacing_m: f64,
    /// Pairs need their sensors at least this far apart (10 m, the KITTI protocol).
    pub min_pair_distance_m: f64,
    /// ... and at most this far (14 m).
    pub max_pair_distance_m: f64,
    /// Voxel size of the scans (0.3 m).
    pub voxel_size_m: f32,
    /// Radius for the overlap measure (0.45 m = 1.5 voxels).
    pub overlap_radius_m: f32,
}

impl Default for OutdoorConfig {
    fn default() -> Self {
        Self {
            num_beams: 64,
            elevation_max_deg: 2.0,
            elevation_min_deg: -24.8,
            azimuth_step_deg: 0.5,
            max_range_m: 120.0,
            min_range_m: 2.5,
            noise_m: 0.02,
            sensor_height_m: 1.73,
            num_scans: 12,
            scan_spacing_m: 2.5,
            min_pair_distance_m: 10.0,
            max_pair_distance_m: 14.0,
            voxel_size_m: 0.3,
            overlap_radius_m: 0.45,
        }
    }
}

impl OutdoorConfig {
    /// Checks the ranges.
    ///
    /// # Errors
    /// [`DataError::InvalidConfig`] naming the first bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, value: String, reason: &'static str| {
            Err(DataError::InvalidConfig {
                name,
                value,
                reason,
            })
        };
        if self.num_beams < 2 || not_positive(self.azimuth_step_deg) {
            return bad(
                "num_beams/azimuth_step_deg",
                format!("{}/{}", self.num_beams, self.azimuth_step_deg),
                "need >= 2 beams and a positive step",
            );
        }
        if not_positive(self.elevation_max_deg - self.elevation_min_deg) {
            return bad(
                "elevation_max_deg",
                self.elevation_max_deg.to_string(),
                "must exceed elevation_min_deg",
            );
        }
        if !(self.max_range_m > self.min_range_m && self.min_range_m >= 0.0) {
            return bad(
                "max_range_m",
                self.max_range_m.to_string(),
                "need 0 <= min_range < max_range",
            );
        }
        if self.num_scans < 2
            || not_positive(self.scan_spacing_m)
            || not_positive(f64::from(self.voxel_size_m))
        {
            return bad(
                "num_scans/scan_spacing_m/voxel_size_m",
                format!(
                    "{}/{}/{}",
                    self.num_scans, self.scan_spacing_m, self.voxel_size_m
                ),
                "need >= 2 scans, positive spacing and voxel",
            );
        }
        Ok(())
    }
}

/// Builds the street: ground, facades on both sides, parked cars, poles, vegetation clumps.
pub fn street(config: &OutdoorConfig, seed: u64, scene: u64) -> Vec<Primitive> {
    let mut rng = sub_rng(seed, &[scene, 100]);
    let length = config.num_scans as f64 * config.scan_spacing_m + 160.0;
    let x0 = -80.0;
    let half_width = uniform(&mut rng, 6.0, 10.0);
    let mut prims = vec![Primitive::Ground { height: 0.0 }];
    for side in [-1.0, 1.0] {
        let mut x = x0;
        while x < x0 + length {
            let w = uniform(&mut rng, 6.0, 25.0);
            let setback = uniform(&mut rng, 0.0, 4.0);
            let depth = uniform(&mut rng, 8.0, 15.0);
            let h = uniform(&mut rng, 4.0, 20.0);
            let y = side * (half_width + 2.0 + setback + depth / 2.0);
            if rng.random::<f64>() < 0.85 {
                prims.push(Primitive::Box {
                    center: Point3::new(x + w / 2.0, y, h / 2.0),
                    half: Vector3::new(w / 2.0 - 0.3, depth / 2.0, h / 2.0),
                    yaw: 0.0,
                });
            }
            x += w;
        }
        // Parked cars along the kerb.
        let mut x = x0 + uniform(&mut rng, 0.0, 8.0);
        while x < x0 + length {
            if rng.random::<f64>() < 0.6 {
                let (l, wd, h) = (
                    uniform(&mut rng, 3.8, 4.8),
                    uniform(&mut rng, 1.7, 1.9),
                    uniform(&mut rng, 1.4, 1.6),
                );
                let y = side * (half_width - 1.2);
                prims.push(Primitive::Box {
                    center: Point3::new(x, y, 0.2 + h * 0.3),
                    half: Vector3::new(l / 2.0, wd / 2.0, h * 0.3),
                    yaw: uniform(&mut rng, -0.05, 0.05),
                });
                prims.push(Primitive::Box {
                    center: Point3::new(x, y, 0.2 + h * 0.8),
                    half: Vector3::new(l / 3.5, wd / 2.0 - 0.1, h * 0.2),
                    yaw: 0.0,
                });
            }
            x += uniform(&mut rng, 5.5, 9.0);
        }
        // Poles and trees on the pavement.
        let mut x = x0 + uniform(&mut rng, 0.0, 10.0);
        while x < x0 + length {
            let y = side * (half_width + 1.0);
            if rng.random::<f64>() < 0.5 {
                prims.push(Primitive::Cylinder {
                    base: Point3::new(x, y, 0.0),
                    radius: uniform(&mut rng, 0.08, 0.2),
                    height: uniform(&mut rng, 3.0, 8.0),
                });
            } else {
                let trunk_h = uniform(&mut rng, 1.5, 3.0);
                prims.push(Primitive::Cylinder {
                    base: Point3::new(x, y, 0.0),
                    radius: uniform(&mut rng, 0.12, 0.3),
                    height: trunk_h,
                });
                // Canopy: a clump of small yawed boxes.
                for _ in 0..rng.random_range(6..14usize) {
                    let s = uniform(&mut rng, 0.4, 1.2);
                    prims.push(Primitive::Box {
                        center: Point3::new(
                            x + uniform(&mut rng, -1.5, 1.5),
                            y + uniform(&mut rng, -1.5, 1.5),
                            trunk_h + uniform(&mut rng, 0.2, 2.5),
                        ),
                        half: Vector3::new(s / 2.0, s / 2.0, s / 2.0),
                        yaw: uniform(&mut rng, 0.0, TAU),
                    });
                }
            }
            x += uniform(&mut rng, 8.0, 20.0);
        }
    }
    prims
}

/// One LiDAR sweep from `world_from_sensor`; points in the sensor frame (x forward, z up).
fn scan(
    config: &OutdoorConfig,
    prims: &Scene,
    world_from_sensor: &Isometry3<f64>,
    rng: &mut StdRng,
) -> Vec<[f32; 3]> {
    let normal =
        Normal::new(0.0, config.noise_m.max(0.0)).unwrap_or_else(|_| unreachable!("sigma >= 0"));
    let origin = Point3::from(world_from_sensor.translation.vector);
    let num_azimuth = (360.0 / config.azimuth_step_deg).round() as usize;
    let mut points = Vec::new();
    for b in 0..config.num_beams {
        let elev = (config.elevation_max_deg
            - (config.elevation_max_deg - config.elevation_min_deg) * b as f64
                / (config.num_beams - 1) as f64)
            .to_radians();
        for a in 0..num_azimuth {
            let az = (a as f64 + rng.random::<f64>() * 0.5) * config.azimuth_step_deg.to_radians();
            let local = Vector3::new(elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin());
            let dir = world_from_sensor.rotation * local;
            let Some(hit) = prims.cast(&origin, &dir, 1e-6, config.max_range_m + 1.0) else {
                continue;
            };
            if hit.distance < config.min_range_m || hit.distance > config.max_range_m {
                continue;
            }
            let r = hit.distance + normal.sample(rng);
            let p = local * r;
            points.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    points
}

/// Generates street `scene` of `seed`: scans along the street and the pairs 10-14 m apart.
///
/// # Errors
/// [`DataError::InvalidConfig`]; [`DataError::Synthesis`] when a scan is empty.
pub fn generate_scene(config: &OutdoorConfig, seed: u64, scene: usize) -> Result<SyntheticScene> {
    config.validate()?;
    let prims = Scene::new(street(config, seed, scene as u64));
    let mut rng = sub_rng(seed, &[scene as u64, 101]);
    let poses: Vec<Isometry3<f64>> = (0..config.num_scans)
        .map(|k| {
            let x = k as f64 * config.scan_spacing_m + uniform(&mut rng, -0.3, 0.3);
            let y = uniform(&mut rng, -1.0, 1.0);
            let yaw = uniform(&mut rng, -0.08, 0.08);
            Isometry3::from_parts(
                Translation3::new(x, y, config.sensor_height_m),
                UnitQuaternion::from_euler_angles(
                    uniform(&mut rng, -0.01, 0.01),
                    uniform(&mut rng, -0.01, 0.01),
                    yaw,
                ),
            )
        })
        .collect();
    let scans: Vec<Vec<[f32; 3]>> = poses
        .par_iter()
        .enumerate()
        .map(|(k, pose)| {
            let mut scan_rng = sub_rng(seed, &[scene as u64, 102, k as u64]);
            voxel_subsample_points(
                &scan(config, &prims, pose, &mut scan_rng),
                config.voxel_size_m,
                VoxelMode::Centroid,
            )
        })
        .collect::<Result<_, _>>()?;
    if let Some(k) = scans.iter().position(|s| s.len() < 100) {
        return Err(DataError::Synthesis {
            scene,
            reason: format!("scan {k} has only {} points", scans[k].len()),
        });
    }
    let mut pairs = Vec::new();
    for i in 0..poses.len() {
        for j in i + 1..poses.len() {
            let d = (poses[i].translation.vector - poses[j].translation.vector).norm();
            if d >= config.min_pair_distance_m && d <= config.max_pair_distance_m {
                let ref_from_src = poses[i].inverse() * poses[j];
                let overlap =
                    overlap_ratio(&scans[i], &scans[j], &ref_from_src, config.overlap_radius_m)?;
                pairs.push(SyntheticPair {
                    ref_id: i,
                    src_id: j,
                    ref_from_src,
                    overlap,
                });
            }
        }
    }
    Ok(SyntheticScene {
        name: format!("synth-outdoor-{scene:04}"),
        fragments: scans,
        world_from_fragment: poses,
        pairs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outdoor_pairs_are_at_least_ten_metres_apart_with_consistent_gt() {
        let config = OutdoorConfig {
            azimuth_step_deg: 2.0,
            num_beams: 32,
            num_scans: 6,
            ..OutdoorConfig::default()
        };
        let scene = generate_scene(&config, 1, 0).unwrap();
        assert!(!scene.pairs.is_empty());
        for p in &scene.pairs {
            let t = p.ref_from_src.translation.vector.norm();
            assert!((10.0..=14.0).contains(&t), "{t}");
            assert!(
                p.overlap > 0.2,
                "street scans 10 m apart share most of the street: {}",
                p.overlap
            );
        }
        // Ground points of a scan lie at z = -sensor height (up to tilt and noise) in the sensor frame.
        let low = scene.fragments[0]
            .iter()
            .filter(|p| (p[2] + 1.73).abs() < 0.3)
            .count();
        assert!(low > scene.fragments[0].len() / 5);
        let elev_max = scene.fragments[0]
            .iter()
            .map(|p| f64::from(p[2]) / f64::from(p[0].hypot(p[1])))
            .fold(f64::MIN, f64::max);
        assert!(
            elev_max < (2.5f64).to_radians().tan(),
            "no return above the top beam"
        );
    }
}
