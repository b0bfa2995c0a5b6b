//! Procedural rooms scanned by a Kinect-like depth camera, fused into 3DMatch-like fragments.
//!
//! Each scene draws its own sensor ([`SensorDraw`]: noise level and correlation, dropout, grazing
//! cut-off, static depth warp, disparity quantisation) and fusion errors (pose drift across the
//! frames, surface smoothing), so the training data covers more than one camera. The rooms come
//! from `room.rs`; `examples/realism.rs` measures fragments against real 3DMatch ones.

use std::f64::consts::{PI, TAU};

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use serde::{Deserialize, Serialize};

pub use super::indoor_config::IndoorConfig;
use super::realism::local_planes;
pub use super::room::Room;
use super::{
    OVERLAP_RADIUS_3DMATCH_M, SyntheticScene, THREEDLOMATCH_MIN_OVERLAP, measure_pairs, sub_rng,
    uniform,
};
use crate::error::{DataError, Result};

/// Version of the indoor generator: bumped whenever the same `(config, seed, scene)` gives other
/// fragments, so a model card can name the data it was trained on.
pub const INDOOR_GENERATOR_VERSION: u32 = 2;

/// The sensor and fusion settings of one scene, drawn from the ranges of [`IndoorConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorDraw {
    /// Factor on the depth noise model.
    pub noise_scale: f64,
    /// Share of the noise variance that is spatially correlated.
    pub correlated_noise: f64,
    /// Cell size of the correlated noise field (pixels).
    pub correlation_px: f64,
    /// Share of pixels dropped.
    pub dropout: f64,
    /// Grazing cut-off `|cos|`.
    pub grazing_cos_min: f64,
    /// Per-frame fusion drift: rotation std per axis (radians).
    pub drift_rad: f64,
    /// Per-frame fusion drift: translation std per axis (metres).
    pub drift_m: f64,
    /// Share of the way each fused point moves onto its local plane.
    pub smoothing: f64,
    /// Depth distortion modes `(amplitude, u frequency, v frequency, phase)`: depth is scaled
    /// by `1 + sum a cos(fu u + fv v + phase)` (radians per pixel).
    pub distortion: [[f64; 4]; 3],
    /// Disparity quantisation step in pixels (0: none).
    pub disparity_step_px: f64,
}

impl SensorDraw {
    /// The draw of scene `scene` of `seed`.
    pub fn generate(config: &IndoorConfig, seed: u64, scene: u64) -> Self {
        let mut rng = sub_rng(seed, &[scene, 3]);
        let (lo, hi) = (config.noise_scale_min.ln(), config.noise_scale_max.ln());
        Self {
            noise_scale: uniform(&mut rng, lo, hi).exp(),
            dropout: uniform(&mut rng, config.dropout, config.dropout_max),
            grazing_cos_min: uniform(&mut rng, config.grazing_cos_min, config.grazing_cos_max),
            drift_rad: uniform(&mut rng, 0.0, config.drift_deg_max).to_radians(),
            drift_m: uniform(&mut rng, 0.0, config.drift_m_max),
            smoothing: uniform(&mut rng, 0.0, config.smoothing_max),
            distortion: {
                let total = uniform(&mut rng, 0.0, config.distortion_max);
                [0.5, 0.3, 0.2].map(|share| {
                    // Wavelengths of 80-400 px: a warp across the image.
                    let wavelength = uniform(&mut rng, 80.0, 400.0);
                    let angle = uniform(&mut rng, 0.0, TAU);
                    let k = TAU / wavelength;
                    [
                        total * share,
                        k * angle.cos(),
                        k * angle.sin(),
                        uniform(&mut rng, 0.0, TAU),
                    ]
                })
            },
            disparity_step_px: if rng.random::<f64>() < config.quantized_share {
                config.disparity_step_px
            } else {
                0.0
            },
            correlated_noise: uniform(&mut rng, 0.0, config.correlated_noise_max),
            correlation_px: uniform(
                &mut rng,
                config.correlation_min_px,
                config.correlation_max_px,
            ),
        }
    }
}

/// `world_from_camera` for a camera at `position` looking along yaw/pitch (OpenCV axes: x right,
/// y down, z forward).
pub fn camera_pose(position: &Point3<f64>, yaw: f64, pitch: f64) -> Isometry3<f64> {
    let forward = Vector3::new(
        yaw.cos() * pitch.cos(),
        yaw.sin() * pitch.cos(),
        pitch.sin(),
    );
    let right = Vector3::new(yaw.sin(), -yaw.cos(), 0.0);
    let down = forward.cross(&right);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
    Isometry3::from_parts(
        Translation3::from(position.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Camera poses of one fragment: a smooth arc on the room's path circle.
fn fragment_trajectory(
    config: &IndoorConfig,
    room: &Room,
    rng: &mut StdRng,
    fragment: usize,
) -> Vec<Isometry3<f64>> {
    let step = config.fragment_step_deg.to_radians();
    let sweep = config.fragment_sweep_deg.to_radians();
    let yaw0 = fragment as f64 * step + uniform(rng, -0.15, 0.15) * step;
    let pitch0 = uniform(rng, -0.45, -0.1);
    let height0 = uniform(rng, 1.2, 1.7);
    let phase = uniform(rng, 0.0, TAU);
    let n = config.frames_per_fragment;
    (0..n)
        .map(|f| {
            let s = if n > 1 {
                f as f64 / (n - 1) as f64
            } else {
                0.0
            };
            let yaw = yaw0 + s * sweep;
            // The camera walks around the path circle ahead of its view direction, slowly, so it
            // stands 1-3 m from what it sees, as a hand-held scan.
            let walk = yaw + 0.3 * (phase + s).sin();
            let position = Point3::new(
                room.path_centre.x + room.path_radius * walk.cos(),
                room.path_centre.y + room.path_radius * walk.sin(),
                height0 + 0.05 * (TAU * s + phase).sin(),
            );
            let pitch = pitch0 + 0.05 * (PI * s + phase).cos();
            camera_pose(&position, yaw, pitch)
        })
        .collect()
}

/// Standard normal values on a grid of `cell` pixels, interpolated bilinearly (the variance
/// drops to 1/4 mid-cell, so the field's std lies in [0.5, 1]).
struct NoiseField {
    cell: f64,
    columns: usize,
    values: Vec<f64>,
}

impl NoiseField {
    fn new(width: usize, height: usize, cell: f64, rng: &mut StdRng) -> Self {
        let normal01 =
            Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!("unit normal is valid"));
        let columns = (width as f64 / cell) as usize + 2;
        let rows = (height as f64 / cell) as usize + 2;
        let values = (0..columns * rows).map(|_| normal01.sample(rng)).collect();
        Self {
            cell,
            columns,
            values,
        }
    }

    fn at(&self, u: f64, v: f64) -> f64 {
        let (x, y) = (u / self.cell, v / self.cell);
        let (i, j) = (x as usize, y as usize);
        let (fx, fy) = (x - i as f64, y - j as f64);
        let g = |a: usize, b: usize| self.values[b * self.columns + a];
        (1.0 - fy) * ((1.0 - fx) * g(i, j) + fx * g(i + 1, j))
            + fy * ((1.0 - fx) * g(i, j + 1) + fx * g(i + 1, j + 1))
    }
}

/// Ray-casts one depth frame; points in the camera frame.
fn render_frame(
    config: &IndoorConfig,
    sensor: &SensorDraw,
    room: &Room,
    world_from_camera: &Isometry3<f64>,
    rng: &mut StdRng,
) -> Vec<[f64; 3]> {
    let stride = config.pixel_stride;
    let (du, dv) = (rng.random_range(0..stride), rng.random_range(0..stride));
    let cx = (config.image_width as f64 - 1.0) / 2.0;
    let cy = (config.image_height as f64 - 1.0) / 2.0;
    let origin = Point3::from(world_from_camera.translation.vector);
    let rot = world_from_camera.rotation;
    // Only what the view cone (half the image diagonal) can reach is cast against.
    let half_diagonal = (cx.hypot(cy) + 1.0) / config.focal_px;
    let visible = room.scene.cone_subset(
        &origin,
        &(rot * Vector3::z()),
        half_diagonal.atan(),
        config.max_depth_m * (1.0 + half_diagonal * half_diagonal).sqrt(),
    );
    let normal01 = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!("unit normal is valid"));
    let field = NoiseField::new(
        config.image_width,
        config.image_height,
        sensor.correlation_px,
        rng,
    );
    let (iid, correlated) = (
        (1.0 - sensor.correlated_noise).sqrt(),
        sensor.correlated_noise.sqrt(),
    );
    let mut points = Vec::new();
    for v in (dv..config.image_height).step_by(stride) {
        for u in (du..config.image_width).step_by(stride) {
            if rng.random::<f64>() < sensor.dropout {
                continue;
            }
            let ray_cam = Vector3::new(
                (u as f64 - cx) / config.focal_px,
                (v as f64 - cy) / config.focal_px,
                1.0,
            );
            let len = ray_cam.norm();
            let dir = rot * (ray_cam / len);
            let Some(hit) = visible.cast(&origin, &dir, 1e-6, config.max_depth_m * len) else {
                continue;
            };
            let warp: f64 = sensor
                .distortion
                .iter()
                .map(|[a, fu, fv, phase]| a * (fu * u as f64 + fv * v as f64 + phase).cos())
                .sum();
            let mut z = hit.distance / len * (1.0 + warp);
            if sensor.disparity_step_px > 0.0 {
                let focal_baseline = config.focal_px * config.baseline_m;
                let disparity = (focal_baseline / z / sensor.disparity_step_px).round()
                    * sensor.disparity_step_px;
                z = focal_baseline / disparity.max(sensor.disparity_step_px);
            }
            if z < config.min_depth_m
                || z > config.max_depth_m
                || hit.normal.dot(&dir).abs() < sensor.grazing_cos_min
            {
                continue;
            }
            let sigma = sensor.noise_scale
                * (config.noise_base_m + config.noise_quadratic * (z - 0.4).powi(2));
            let unit = iid * normal01.sample(rng) + correlated * field.at(u as f64, v as f64);
            let z_noisy = z + sigma * unit;
            let p = ray_cam * z_noisy;
            points.push([p.x, p.y, p.z]);
        }
    }
    points
}

/// The fusion error of every frame of a fragment: `true_from_fused` poses of a random walk
/// that starts at the identity (the fragment frame is exact).
fn fusion_drift(sensor: &SensorDraw, frames: usize, rng: &mut StdRng) -> Vec<Isometry3<f64>> {
    let normal01 = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!("unit normal is valid"));
    let mut step = || {
        Vector3::new(
            normal01.sample(rng),
            normal01.sample(rng),
            normal01.sample(rng),
        )
    };
    let mut walk = Isometry3::identity();
    (0..frames)
        .map(|f| {
            if f > 0 {
                let (r, t) = (step() * sensor.drift_rad, step() * sensor.drift_m);
                walk = Isometry3::new(t, r) * walk;
            }
            walk
        })
        .collect()
}

/// Moves every point `share` of the way onto the least-squares plane of its neighbours within
/// `radius_m` (at least 5 of them): the surface smoothing of a TSDF fusion.
///
/// # Errors
/// [`DataError::Registration`] for non-finite points.
pub fn smooth_onto_local_planes(
    points: &[[f32; 3]],
    radius_m: f64,
    share: f64,
) -> Result<Vec<[f32; 3]>> {
    if share == 0.0 || points.is_empty() {
        return Ok(points.to_vec());
    }
    let planes = local_planes(points, radius_m)?;
    Ok(points
        .iter()
        .zip(&planes)
        .map(|(p, plane)| {
            let Some(plane) = plane else {
                return *p;
            };
            let q = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let moved = q - share * (q - plane.mean).dot(&plane.normal) * plane.normal;
            [moved.x as f32, moved.y as f32, moved.z as f32]
        })
        .collect())
}

/// Fuses the frames of one fragment into its first camera's frame (each frame at its drifted
/// fusion pose), voxelises and smooths.
fn render_fragment(
    config: &IndoorConfig,
    sensor: &SensorDraw,
    room: &Room,
    seed: u64,
    scene: u64,
    fragment: usize,
) -> Result<(Vec<[f32; 3]>, Isometry3<f64>)> {
    let mut rng = sub_rng(seed, &[scene, 1, fragment as u64]);
    let poses = fragment_trajectory(config, room, &mut rng, fragment);
    let drift = fusion_drift(sensor, poses.len(), &mut rng);
    let world_from_fragment = poses[0];
    let fragment_from_world = world_from_fragment.inverse();
    let frames: Vec<Vec<[f32; 3]>> = poses
        .par_iter()
        .zip(&drift)
        .enumerate()
        .map(|(f, (pose, true_from_fused))| {
            let mut frame_rng = sub_rng(seed, &[scene, 2, fragment as u64, f as u64]);
            let to_fragment = fragment_from_world * pose * true_from_fused;
            render_frame(config, sensor, room, pose, &mut frame_rng)
                .into_iter()
                .map(|p| {
                    let q = to_fragment * Point3::new(p[0], p[1], p[2]);
                    [q.x as f32, q.y as f32, q.z as f32]
                })
                .collect()
        })
        .collect();
    let all: Vec<[f32; 3]> = frames.concat();
    let points = voxel_subsample_points(&all, config.voxel_size_m, VoxelMode::Centroid)?;
    let points = smooth_onto_local_planes(&points, config.smoothing_radius_m, sensor.smoothing)?;
    Ok((points, world_from_fragment))
}

/// Generates scene `scene` of `seed`: its fragments and all pairs with overlap >= 10 %.
///
/// # Errors
/// [`DataError::InvalidConfig`]; [`DataError::Synthesis`] when a fragment comes out empty.
pub fn generate_scene(config: &IndoorConfig, seed: u64, scene: usize) -> Result<SyntheticScene> {
    config.validate()?;
    let room = Room::generate(config, seed, scene as u64);
    let sensor = SensorDraw::generate(config, seed, scene as u64);
    let rendered: Vec<(Vec<[f32; 3]>, Isometry3<f64>)> = (0..config.num_fragments)
        .into_par_iter()
        .map(|k| render_fragment(config, &sensor, &room, seed, scene as u64, k))
        .collect::<Result<_>>()?;
    let (fragments, poses): (Vec<_>, Vec<_>) = rendered.into_iter().unzip();
    if let Some(k) = fragments.iter().position(|f| f.len() < 100) {
        return Err(DataError::Synthesis {
            scene,
            reason: format!("fragment {k} has only {} points", fragments[k].len()),
        });
    }
    let pairs = measure_pairs(
        &fragments,
        &poses,
        OVERLAP_RADIUS_3DMATCH_M,
        THREEDLOMATCH_MIN_OVERLAP,
        None,
    )?;
    Ok(SyntheticScene {
        name: format!("synth-indoor-{scene:04}"),
        fragments,
        world_from_fragment: poses,
        pairs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3et_geometry::se3;

    fn small() -> IndoorConfig {
        IndoorConfig {
            pixel_stride: 32,
            frames_per_fragment: 6,
            num_fragments: 4,
            ..IndoorConfig::default()
        }
    }

    #[test]
    fn camera_pose_is_a_right_handed_rotation_looking_forward() {
        let pose = camera_pose(&Point3::new(1.0, 2.0, 1.5), 0.3, -0.2);
        let r = pose.rotation.to_rotation_matrix().into_inner();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-12);
        let forward = pose.rotation * Vector3::z();
        assert!(
            (forward
                - Vector3::new(
                    0.3f64.cos() * 0.2f64.cos(),
                    0.3f64.sin() * 0.2f64.cos(),
                    -(0.2f64.sin())
                ))
            .norm()
                < 1e-12
        );
        // Image "down" has a negative world z component when the camera is level.
        assert!((camera_pose(&Point3::origin(), 1.0, 0.0).rotation * Vector3::y()).z < -0.99);
    }

    #[test]
    fn depth_frame_points_lie_on_the_room_surfaces_within_the_noise() {
        let config = IndoorConfig {
            noise_base_m: 0.0,
            noise_quadratic: 0.0,
            dropout: 0.0,
            pixel_stride: 20,
            ..IndoorConfig::default()
        };
        let room = Room::generate(&config, 5, 0);
        let pose = camera_pose(
            &Point3::new(room.size.x / 2.0, room.size.y / 2.0, 1.5),
            0.7,
            -0.2,
        );
        let sensor = SensorDraw {
            noise_scale: 0.0,
            correlated_noise: 0.0,
            correlation_px: 8.0,
            dropout: 0.0,
            grazing_cos_min: 0.1,
            drift_rad: 0.0,
            drift_m: 0.0,
            smoothing: 0.0,
            distortion: [[0.0; 4]; 3],
            disparity_step_px: 0.0,
        };
        let mut rng = sub_rng(1, &[]);
        let points = render_frame(&config, &sensor, &room, &pose, &mut rng);
        assert!(points.len() > 200);
        for p in &points {
            assert!(p[2] >= config.min_depth_m - 1e-9 && p[2] <= config.max_depth_m + 1e-9);
            // Noise-free points are exactly on some primitive: a ray back from the camera hits at |p|.
            let w = pose * Point3::new(p[0], p[1], p[2]);
            let dir = (w - Point3::from(pose.translation.vector)).normalize();
            let hit = super::super::raycast::cast(
                room.scene.primitives(),
                &Point3::from(pose.translation.vector),
                &dir,
                1e-6,
            )
            .unwrap();
            let expected = Vector3::new(p[0], p[1], p[2]).norm();
            assert!((hit.distance - expected).abs() < 1e-6);
        }
    }

    #[test]
    fn scene_pairs_have_exact_gt_and_the_measured_overlap() {
        let config = small();
        let scene = generate_scene(&config, 42, 0).unwrap();
        assert_eq!(scene.fragments.len(), 4);
        assert!(
            !scene.pairs.is_empty(),
            "neighbouring fragments must overlap"
        );
        for pair in &scene.pairs {
            let expected = scene.world_from_fragment[pair.ref_id].inverse()
                * scene.world_from_fragment[pair.src_id];
            assert!(
                (se3::matrix_from_isometry(&expected)
                    - se3::matrix_from_isometry(&pair.ref_from_src))
                .amax()
                    < 1e-12
            );
            // Brute-force overlap: share of src points within the radius of any ref point.
            let (r, s) = (&scene.fragments[pair.ref_id], &scene.fragments[pair.src_id]);
            let moved = se3::transform_points(&pair.ref_from_src, s);
            let r2 = OVERLAP_RADIUS_3DMATCH_M * OVERLAP_RADIUS_3DMATCH_M;
            let brute = moved
                .iter()
                .filter(|p| {
                    r.iter()
                        .any(|q| se3et_cloud::neighbors::squared_distance(p, q) < r2)
                })
                .count() as f64
                / s.len() as f64;
            assert!((brute - pair.overlap).abs() < 1e-12);
        }
        // Every dropped pair is below the 3DLoMatch bound.
        for i in 0..scene.fragments.len() {
            for j in i + 1..scene.fragments.len() {
                if scene.pairs.iter().any(|p| (p.ref_id, p.src_id) == (i, j)) {
                    continue;
                }
                let gt = scene.world_from_fragment[i].inverse() * scene.world_from_fragment[j];
                let share = crate::synth::overlap_ratio(
                    &scene.fragments[i],
                    &scene.fragments[j],
                    &gt,
                    OVERLAP_RADIUS_3DMATCH_M,
                )
                .unwrap();
                assert!(
                    share < THREEDLOMATCH_MIN_OVERLAP,
                    "({i}, {j}) dropped with overlap {share}"
                );
            }
        }
    }

    #[test]
    fn generation_is_deterministic_across_thread_counts() {
        let config = small();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| generate_scene(&config, 7, 3).unwrap());
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
            .install(|| generate_scene(&config, 7, 3).unwrap());
        assert_eq!(one, two);
        let other = generate_scene(&config, 8, 3).unwrap();
        assert_ne!(one.fragments, other.fragments);
    }

    #[test]
    fn sensor_draws_stay_in_their_ranges_and_vary_by_scene() {
        let config = IndoorConfig::default();
        let draws: Vec<SensorDraw> = (0..50)
            .map(|k| SensorDraw::generate(&config, 3, k))
            .collect();
        for d in &draws {
            assert!((config.noise_scale_min..=config.noise_scale_max).contains(&d.noise_scale));
            assert!((config.dropout..=config.dropout_max).contains(&d.dropout));
            assert!((config.grazing_cos_min..=config.grazing_cos_max).contains(&d.grazing_cos_min));
            assert!(
                d.drift_rad <= config.drift_deg_max.to_radians() && d.drift_m <= config.drift_m_max
            );
            assert!((0.0..=config.smoothing_max).contains(&d.smoothing));
            assert!((0.0..=config.correlated_noise_max).contains(&d.correlated_noise));
            assert!(
                (config.correlation_min_px..=config.correlation_max_px).contains(&d.correlation_px)
            );
        }
        assert_eq!(draws[7], SensorDraw::generate(&config, 3, 7));
        let (lo, hi) = draws.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), d| {
            (lo.min(d.noise_scale), hi.max(d.noise_scale))
        });
        assert!(lo < 0.9 && hi > 1.8, "noise scales {lo}..{hi}");
    }

    #[test]
    fn the_correlated_noise_field_is_smooth_and_unit_at_its_nodes() {
        let field = NoiseField::new(640, 480, 20.0, &mut sub_rng(4, &[]));
        // At grid nodes the field is the drawn value; the node values are standard normal.
        let nodes: Vec<f64> = (0..30).map(|k| field.at(20.0 * k as f64, 40.0)).collect();
        assert_eq!(nodes[3], field.values[2 * field.columns + 3]);
        let all = &field.values;
        let var = all.iter().map(|x| x * x).sum::<f64>() / all.len() as f64;
        assert!((var - 1.0).abs() < 0.15, "{var}");
        // Neighbouring pixels differ by far less than the field's spread.
        let steps: f64 = (0..600)
            .map(|u| (field.at(u as f64 + 1.0, 100.0) - field.at(u as f64, 100.0)).abs())
            .sum::<f64>()
            / 600.0;
        assert!(steps < 0.15, "{steps}");
    }

    #[test]
    fn fusion_drift_starts_exact_and_walks_away() {
        let sensor = SensorDraw {
            noise_scale: 1.0,
            correlated_noise: 0.0,
            correlation_px: 8.0,
            dropout: 0.0,
            grazing_cos_min: 0.1,
            drift_rad: 0.001,
            drift_m: 0.001,
            smoothing: 0.0,
            distortion: [[0.0; 4]; 3],
            disparity_step_px: 0.0,
        };
        let walk = fusion_drift(&sensor, 50, &mut sub_rng(2, &[]));
        assert_eq!(walk[0], Isometry3::identity());
        let last = walk[49].translation.vector.norm();
        // A 49-step walk of std 1 mm per axis: about 12 mm, far from 0 and from 49 * 1.7 mm.
        assert!(last > 0.002 && last < 0.05, "{last}");
        let still = SensorDraw {
            drift_rad: 0.0,
            drift_m: 0.0,
            ..sensor
        };
        assert!(
            fusion_drift(&still, 10, &mut sub_rng(2, &[]))
                .iter()
                .all(|t| *t == Isometry3::identity())
        );
    }

    #[test]
    fn smoothing_pulls_noisy_points_onto_their_plane() {
        let normal01 = Normal::new(0.0, 0.004).unwrap();
        let mut rng = sub_rng(9, &[]);
        let points: Vec<[f32; 3]> = (0..40)
            .flat_map(|i| (0..40).map(move |j| (i, j)))
            .map(|(i, j)| {
                [
                    i as f32 * 0.025,
                    j as f32 * 0.025,
                    1.0 + normal01.sample(&mut rng) as f32,
                ]
            })
            .collect();
        let rms = |p: &[[f32; 3]]| {
            (p.iter().map(|q| f64::from(q[2] - 1.0).powi(2)).sum::<f64>() / p.len() as f64).sqrt()
        };
        let full = smooth_onto_local_planes(&points, 0.05, 1.0).unwrap();
        assert!(
            rms(&full) < 0.4 * rms(&points),
            "{} vs {}",
            rms(&full),
            rms(&points)
        );
        let half = smooth_onto_local_planes(&points, 0.05, 0.5).unwrap();
        assert!(rms(&half) < rms(&points) && rms(&half) > rms(&full));
        assert_eq!(
            smooth_onto_local_planes(&points, 0.05, 0.0).unwrap(),
            points
        );
        // Points move along the plane's normal (z), up to the fit's tilt.
        let (mut across, mut along) = (0.0, 0.0);
        for (a, b) in points.iter().zip(&full) {
            across += f64::from((a[0] - b[0]).abs() + (a[1] - b[1]).abs());
            along += f64::from((a[2] - b[2]).abs());
        }
        assert!(across < 0.2 * along, "{across} vs {along}");
    }

    #[test]
    fn invalid_config_is_a_typed_error() {
        let config = IndoorConfig {
            num_fragments: 1,
            ..IndoorConfig::default()
        };
        assert!(matches!(
            generate_scene(&config, 0, 0),
            Err(DataError::InvalidConfig { .. })
        ));
        for config in [
            IndoorConfig {
                dropout_max: 0.01,
                ..IndoorConfig::default()
            },
            IndoorConfig {
                noise_scale_min: 0.0,
                ..IndoorConfig::default()
            },
            IndoorConfig {
                smoothing_max: 1.5,
                ..IndoorConfig::default()
            },
        ] {
            assert!(matches!(
                config.validate(),
                Err(DataError::InvalidConfig { .. })
            ));
        }
        // Configs written before the sensor and room variation still load (defaults fill in).
        let old: IndoorConfig =
            serde_json::from_str(r#"{"pixel_stride": 16, "dropout": 0.03, "room_max_m": 6.0}"#)
                .unwrap();
        assert_eq!(old.dropout_max, IndoorConfig::default().dropout_max);
        assert!(old.validate().is_ok());
    }
}
