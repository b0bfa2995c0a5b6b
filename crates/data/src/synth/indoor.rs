//! Procedural rooms scanned by a Kinect-like depth camera, fused into 3DMatch-like fragments.

use std::f64::consts::{PI, TAU};

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use serde::{Deserialize, Serialize};

use super::raycast::{Primitive, Scene};
use super::{
    OVERLAP_RADIUS_3DMATCH_M, SyntheticScene, THREEDLOMATCH_MIN_OVERLAP, measure_pairs, sub_rng,
};
use crate::error::{DataError, Result};

/// Version of the indoor generator: bumped whenever the same `(config, seed, scene)` gives other
/// fragments, so a model card can name the data it was trained on.
pub const INDOOR_GENERATOR_VERSION: u32 = 1;

/// Settings of the indoor generator. Lengths in metres, angles in degrees where suffixed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IndoorConfig {
    /// Image width in pixels (Kinect: 640).
    pub image_width: usize,
    /// Image height in pixels (480).
    pub image_height: usize,
    /// Focal length in pixels (525).
    pub focal_px: f64,
    /// Cast one ray per `pixel_stride x pixel_stride` block, at a random offset per frame (16);
    /// fusing 50 jittered frames recovers the density a 2.5 cm voxel grid keeps.
    pub pixel_stride: usize,
    /// Nearest valid depth (0.5 m).
    pub min_depth_m: f64,
    /// Farthest valid depth (4.0 m).
    pub max_depth_m: f64,
    /// Depth noise `sigma = noise_base_m + noise_quadratic * (z - 0.4)^2` (0.0012, 0.0019).
    pub noise_base_m: f64,
    /// See `noise_base_m`.
    pub noise_quadratic: f64,
    /// Share of pixels dropped at random (0.03).
    pub dropout: f64,
    /// Pixels whose view ray meets the surface at `|cos| <` this are dropped (0.12).
    pub grazing_cos_min: f64,
    /// Depth frames fused per fragment (50).
    pub frames_per_fragment: usize,
    /// Fragments per scene (10).
    pub num_fragments: usize,
    /// Yaw swept by the camera within one fragment (25 deg).
    pub fragment_sweep_deg: f64,
    /// Yaw between the starts of consecutive fragments (32 deg).
    pub fragment_step_deg: f64,
    /// Voxel size of the fused fragments (0.025 m).
    pub voxel_size_m: f32,
    /// Smallest room side (4.0 m).
    pub room_min_m: f64,
    /// Largest room side (7.0 m).
    pub room_max_m: f64,
}

impl Default for IndoorConfig {
    fn default() -> Self {
        Self {
            image_width: 640,
            image_height: 480,
            focal_px: 525.0,
            pixel_stride: 16,
            min_depth_m: 0.5,
            max_depth_m: 4.0,
            noise_base_m: 0.0012,
            noise_quadratic: 0.0019,
            dropout: 0.03,
            grazing_cos_min: 0.12,
            frames_per_fragment: 50,
            num_fragments: 10,
            fragment_sweep_deg: 25.0,
            fragment_step_deg: 32.0,
            voxel_size_m: 0.025,
            room_min_m: 4.0,
            room_max_m: 7.0,
        }
    }
}

impl IndoorConfig {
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
        if self.image_width == 0 || self.image_height == 0 || self.pixel_stride == 0 {
            return bad(
                "image_width/height/pixel_stride",
                format!(
                    "{}x{}/{}",
                    self.image_width, self.image_height, self.pixel_stride
                ),
                "must be positive",
            );
        }
        if not_positive(self.focal_px) {
            return bad("focal_px", self.focal_px.to_string(), "must be positive");
        }
        if !(self.min_depth_m > 0.0 && self.max_depth_m > self.min_depth_m) {
            return bad(
                "min_depth_m/max_depth_m",
                format!("{}/{}", self.min_depth_m, self.max_depth_m),
                "need 0 < min < max",
            );
        }
        if self.frames_per_fragment == 0 || self.num_fragments < 2 {
            return bad(
                "frames_per_fragment/num_fragments",
                format!("{}/{}", self.frames_per_fragment, self.num_fragments),
                "need >= 1 frame and >= 2 fragments",
            );
        }
        if not_positive(f64::from(self.voxel_size_m)) {
            return bad(
                "voxel_size_m",
                self.voxel_size_m.to_string(),
                "must be positive",
            );
        }
        if !(self.room_min_m >= 3.0 && self.room_max_m >= self.room_min_m) {
            return bad(
                "room_min_m/room_max_m",
                format!("{}/{}", self.room_min_m, self.room_max_m),
                "need 3 <= min <= max",
            );
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout", self.dropout.to_string(), "must be in [0, 1)");
        }
        Ok(())
    }
}

/// A procedural room: its primitives and the camera path's centre.
#[derive(Debug, Clone)]
pub struct Room {
    /// Solids (walls with openings, floor, ceiling, furniture, clutter), prepared for casting.
    pub scene: Scene,
    /// Room size `(x, y, z)`; the room spans `[0, size]`.
    pub size: Vector3<f64>,
    /// Centre of the camera path (horizontal).
    pub path_centre: Point3<f64>,
    /// Radius of the camera path.
    pub path_radius: f64,
}

/// True for zero, negative and NaN values.
pub(crate) fn not_positive(x: f64) -> bool {
    x.is_nan() || x <= 0.0
}

fn uniform(rng: &mut StdRng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn aabb(min: [f64; 3], max: [f64; 3]) -> Primitive {
    Primitive::Box {
        center: Point3::new(
            (min[0] + max[0]) / 2.0,
            (min[1] + max[1]) / 2.0,
            (min[2] + max[2]) / 2.0,
        ),
        half: Vector3::new(
            (max[0] - min[0]) / 2.0,
            (max[1] - min[1]) / 2.0,
            (max[2] - min[2]) / 2.0,
        ),
        yaw: 0.0,
    }
}

/// A yawed box given in a local frame at `origin` with `yaw`.
fn local_box(origin: &Point3<f64>, yaw: f64, min: [f64; 3], max: [f64; 3]) -> Primitive {
    let (s, c) = yaw.sin_cos();
    let cx = (min[0] + max[0]) / 2.0;
    let cy = (min[1] + max[1]) / 2.0;
    Primitive::Box {
        center: Point3::new(
            origin.x + c * cx - s * cy,
            origin.y + s * cx + c * cy,
            origin.z + (min[2] + max[2]) / 2.0,
        ),
        half: Vector3::new(
            (max[0] - min[0]) / 2.0,
            (max[1] - min[1]) / 2.0,
            (max[2] - min[2]) / 2.0,
        ),
        yaw,
    }
}

fn local_cylinder(
    origin: &Point3<f64>,
    yaw: f64,
    x: f64,
    y: f64,
    z: f64,
    radius: f64,
    height: f64,
) -> Primitive {
    let (s, c) = yaw.sin_cos();
    Primitive::Cylinder {
        base: Point3::new(
            origin.x + c * x - s * y,
            origin.y + s * x + c * y,
            origin.z + z,
        ),
        radius,
        height,
    }
}

/// One wall along `u` in `[0, length]` with openings `(u0, u1, z0, z1)`, mapped to world boxes by `place`.
fn wall_with_openings(
    length: f64,
    height: f64,
    openings: &[(f64, f64, f64, f64)],
    place: impl Fn(f64, f64, f64, f64) -> Primitive,
) -> Vec<Primitive> {
    let mut out = Vec::new();
    let mut u = 0.0;
    for &(u0, u1, z0, z1) in openings {
        if u0 > u {
            out.push(place(u, u0, 0.0, height));
        }
        if z0 > 0.0 {
            out.push(place(u0, u1, 0.0, z0));
        }
        if z1 < height {
            out.push(place(u0, u1, z1, height));
        }
        u = u1;
    }
    if u < length {
        out.push(place(u, length, 0.0, height));
    }
    out
}

impl Room {
    /// Builds room `index` of `seed`.
    pub fn generate(config: &IndoorConfig, seed: u64, index: u64) -> Self {
        let mut rng = sub_rng(seed, &[index, 0]);
        let size = Vector3::new(
            uniform(&mut rng, config.room_min_m, config.room_max_m),
            uniform(&mut rng, config.room_min_m, config.room_max_m),
            uniform(&mut rng, 2.5, 3.0),
        );
        let t = 0.1;
        let mut prims = vec![
            aabb([-t, -t, -t], [size.x + t, size.y + t, 0.0]),
            aabb([-t, -t, size.z], [size.x + t, size.y + t, size.z + t]),
        ];
        // Four walls: 0/1 at y = 0 / y = size.y (along x), 2/3 at x = 0 / x = size.x (along y).
        for wall in 0..4 {
            let length = if wall < 2 { size.x } else { size.y };
            let mut openings = Vec::new();
            let num_openings = rng.random_range(0..3usize);
            for _ in 0..num_openings {
                let is_door = rng.random::<f64>() < 0.5;
                let width = if is_door {
                    uniform(&mut rng, 0.8, 1.0)
                } else {
                    uniform(&mut rng, 0.8, 1.6)
                };
                let u0 = uniform(&mut rng, 0.3, (length - width - 0.3).max(0.31));
                let (z0, z1) = if is_door {
                    (0.0, 2.05)
                } else {
                    (uniform(&mut rng, 0.8, 1.0), uniform(&mut rng, 1.8, 2.2))
                };
                let candidate = (u0, u0 + width, z0, z1);
                if openings.iter().all(|o: &(f64, f64, f64, f64)| {
                    candidate.1 + 0.2 < o.0 || candidate.0 > o.1 + 0.2
                }) {
                    openings.push(candidate);
                }
            }
            openings.sort_by(|a, b| a.0.total_cmp(&b.0));
            let place = |u0: f64, u1: f64, z0: f64, z1: f64| match wall {
                0 => aabb([u0, -t, z0], [u1, 0.0, z1]),
                1 => aabb([u0, size.y, z0], [u1, size.y + t, z1]),
                2 => aabb([-t, u0, z0], [0.0, u1, z1]),
                _ => aabb([size.x, u0, z0], [size.x + t, u1, z1]),
            };
            prims.extend(wall_with_openings(length, size.z, &openings, place));
            // Behind a door: the far wall of a corridor, so the opening shows depth.
            for &(u0, u1, z0, _) in &openings {
                if z0 == 0.0 {
                    let d = 1.5;
                    prims.push(match wall {
                        0 => aabb([u0 - 1.0, -d - t, 0.0], [u1 + 1.0, -d, size.z]),
                        1 => aabb(
                            [u0 - 1.0, size.y + d, 0.0],
                            [u1 + 1.0, size.y + d + t, size.z],
                        ),
                        2 => aabb([-d - t, u0 - 1.0, 0.0], [-d, u1 + 1.0, size.z]),
                        _ => aabb(
                            [size.x + d, u0 - 1.0, 0.0],
                            [size.x + d + t, u1 + 1.0, size.z],
                        ),
                    });
                }
            }
        }
        let path_centre = Point3::new(size.x / 2.0, size.y / 2.0, 0.0);
        let path_radius = uniform(&mut rng, 0.3, 0.6);
        let keep_out = path_radius + 0.6;
        let num_furniture = rng.random_range(5..10usize);
        let mut placed = 0;
        let mut tries = 0;
        while placed < num_furniture && tries < 200 {
            tries += 1;
            let against_wall = rng.random::<f64>() < 0.6;
            let (origin, yaw) = if against_wall {
                let wall = rng.random_range(0..4usize);
                let (x, y, yaw) = match wall {
                    0 => (uniform(&mut rng, 0.5, size.x - 0.5), 0.05, 0.0),
                    1 => (uniform(&mut rng, 0.5, size.x - 0.5), size.y - 0.05, PI),
                    2 => (0.05, uniform(&mut rng, 0.5, size.y - 0.5), -PI / 2.0),
                    _ => (
                        size.x - 0.05,
                        uniform(&mut rng, 0.5, size.y - 0.5),
                        PI / 2.0,
                    ),
                };
                (Point3::new(x, y, 0.0), yaw)
            } else {
                let p = Point3::new(
                    uniform(&mut rng, 0.6, size.x - 0.6),
                    uniform(&mut rng, 0.6, size.y - 0.6),
                    0.0,
                );
                (p, uniform(&mut rng, 0.0, TAU))
            };
            if (origin - path_centre).norm() < keep_out + 0.5 {
                continue;
            }
            placed += 1;
            furniture(&mut prims, &mut rng, &origin, yaw, against_wall);
        }
        // Floor clutter.
        for _ in 0..rng.random_range(4..10usize) {
            let p = Point3::new(
                uniform(&mut rng, 0.2, size.x - 0.2),
                uniform(&mut rng, 0.2, size.y - 0.2),
                0.0,
            );
            if (p - path_centre).norm() < keep_out {
                continue;
            }
            clutter(&mut prims, &mut rng, &p);
        }
        Room {
            scene: Scene::new(prims),
            size,
            path_centre,
            path_radius,
        }
    }
}

/// Small objects standing on a surface at `p`.
fn clutter(prims: &mut Vec<Primitive>, rng: &mut StdRng, p: &Point3<f64>) {
    if rng.random::<f64>() < 0.5 {
        let (w, d, h) = (
            uniform(rng, 0.08, 0.4),
            uniform(rng, 0.08, 0.4),
            uniform(rng, 0.05, 0.4),
        );
        prims.push(local_box(
            p,
            uniform(rng, 0.0, TAU),
            [-w / 2.0, -d / 2.0, 0.0],
            [w / 2.0, d / 2.0, h],
        ));
    } else {
        prims.push(Primitive::Cylinder {
            base: *p,
            radius: uniform(rng, 0.03, 0.15),
            height: uniform(rng, 0.08, 0.45),
        });
    }
}

/// One piece of furniture built from boxes and cylinders, local +y pointing into the room.
fn furniture(
    prims: &mut Vec<Primitive>,
    rng: &mut StdRng,
    o: &Point3<f64>,
    yaw: f64,
    against_wall: bool,
) {
    let kind = rng.random_range(0..6usize);
    match kind {
        // Table with legs and things on it.
        0 => {
            let (w, d, h) = (
                uniform(rng, 0.8, 1.6),
                uniform(rng, 0.6, 0.9),
                uniform(rng, 0.70, 0.78),
            );
            let y0 = if against_wall { 0.0 } else { -d / 2.0 };
            prims.push(local_box(
                o,
                yaw,
                [-w / 2.0, y0, h - 0.04],
                [w / 2.0, y0 + d, h],
            ));
            for (sx, sy) in [(-1.0, 0.0), (1.0, 0.0), (-1.0, 1.0), (1.0, 1.0)] {
                let x = sx * (w / 2.0 - 0.05);
                let y = y0 + 0.05 + sy * (d - 0.1);
                prims.push(local_cylinder(o, yaw, x, y, 0.0, 0.025, h - 0.04));
            }
            for _ in 0..rng.random_range(1..4usize) {
                let (s, c) = yaw.sin_cos();
                let (lx, ly) = (
                    uniform(rng, -w / 2.0 + 0.1, w / 2.0 - 0.1),
                    uniform(rng, y0 + 0.1, y0 + d - 0.1),
                );
                let p = Point3::new(o.x + c * lx - s * ly, o.y + s * lx + c * ly, h);
                clutter(prims, rng, &p);
            }
        }
        // Chair.
        1 => {
            let s = uniform(rng, 0.4, 0.5);
            let y0 = if against_wall { 0.05 } else { -s / 2.0 };
            prims.push(local_box(
                o,
                yaw,
                [-s / 2.0, y0, 0.43],
                [s / 2.0, y0 + s, 0.47],
            ));
            prims.push(local_box(
                o,
                yaw,
                [-s / 2.0, y0, 0.47],
                [s / 2.0, y0 + 0.04, 0.47 + uniform(rng, 0.35, 0.5)],
            ));
            for (sx, sy) in [(-1.0, 0.0), (1.0, 0.0), (-1.0, 1.0), (1.0, 1.0)] {
                prims.push(local_cylinder(
                    o,
                    yaw,
                    sx * (s / 2.0 - 0.03),
                    y0 + 0.03 + sy * (s - 0.06),
                    0.0,
                    0.018,
                    0.43,
                ));
            }
        }
        // Cabinet.
        2 => {
            let (w, d, h) = (
                uniform(rng, 0.6, 1.4),
                uniform(rng, 0.35, 0.6),
                uniform(rng, 0.8, 2.0),
            );
            prims.push(local_box(o, yaw, [-w / 2.0, 0.0, 0.0], [w / 2.0, d, h]));
            if rng.random::<f64>() < 0.5 {
                prims.push(local_box(
                    o,
                    yaw,
                    [-0.1, d, h * 0.4],
                    [0.1, d + 0.03, h * 0.4 + 0.03],
                ));
            }
        }
        // Open shelf: two sides, a back and boards with objects.
        3 => {
            let (w, d, h) = (
                uniform(rng, 0.8, 1.5),
                uniform(rng, 0.3, 0.45),
                uniform(rng, 1.2, 2.1),
            );
            prims.push(local_box(
                o,
                yaw,
                [-w / 2.0, 0.0, 0.0],
                [-w / 2.0 + 0.03, d, h],
            ));
            prims.push(local_box(
                o,
                yaw,
                [w / 2.0 - 0.03, 0.0, 0.0],
                [w / 2.0, d, h],
            ));
            prims.push(local_box(o, yaw, [-w / 2.0, 0.0, 0.0], [w / 2.0, 0.02, h]));
            let boards = rng.random_range(3..6usize);
            for b in 0..boards {
                let z = h * b as f64 / (boards - 1) as f64;
                prims.push(local_box(
                    o,
                    yaw,
                    [-w / 2.0, 0.0, (z - 0.02).max(0.0)],
                    [w / 2.0, d, z.max(0.02)],
                ));
                if b + 1 < boards && rng.random::<f64>() < 0.7 {
                    let (s, c) = yaw.sin_cos();
                    let lx = uniform(rng, -w / 2.0 + 0.15, w / 2.0 - 0.15);
                    let ly = d / 2.0;
                    clutter(
                        prims,
                        rng,
                        &Point3::new(o.x + c * lx - s * ly, o.y + s * lx + c * ly, z),
                    );
                }
            }
        }
        // Sofa or bed.
        4 => {
            let (w, d) = (uniform(rng, 1.4, 2.2), uniform(rng, 0.8, 1.6));
            prims.push(local_box(
                o,
                yaw,
                [-w / 2.0, 0.0, 0.0],
                [w / 2.0, d, uniform(rng, 0.35, 0.5)],
            ));
            prims.push(local_box(
                o,
                yaw,
                [-w / 2.0, 0.0, 0.0],
                [w / 2.0, 0.2, uniform(rng, 0.7, 1.0)],
            ));
            if rng.random::<f64>() < 0.6 {
                prims.push(local_box(
                    o,
                    yaw,
                    [-w / 2.0, 0.0, 0.0],
                    [-w / 2.0 + 0.18, d, 0.6],
                ));
                prims.push(local_box(
                    o,
                    yaw,
                    [w / 2.0 - 0.18, 0.0, 0.0],
                    [w / 2.0, d, 0.6],
                ));
            }
        }
        // Floor lamp or plant: pole and a wide top.
        _ => {
            let h = uniform(rng, 1.0, 1.8);
            prims.push(local_cylinder(o, yaw, 0.0, 0.3, 0.0, 0.15, 0.03));
            prims.push(local_cylinder(o, yaw, 0.0, 0.3, 0.0, 0.015, h));
            prims.push(local_cylinder(
                o,
                yaw,
                0.0,
                0.3,
                h,
                uniform(rng, 0.12, 0.3),
                uniform(rng, 0.15, 0.35),
            ));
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
            // The camera walks around the path circle behind its view direction, slowly.
            let walk = yaw + PI + 0.3 * (phase + s).sin();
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

/// Ray-casts one depth frame; points in the camera frame.
fn render_frame(
    config: &IndoorConfig,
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
    let normal01 = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!("unit normal is valid"));
    let mut points = Vec::new();
    for v in (dv..config.image_height).step_by(stride) {
        for u in (du..config.image_width).step_by(stride) {
            if rng.random::<f64>() < config.dropout {
                continue;
            }
            let ray_cam = Vector3::new(
                (u as f64 - cx) / config.focal_px,
                (v as f64 - cy) / config.focal_px,
                1.0,
            );
            let len = ray_cam.norm();
            let dir = rot * (ray_cam / len);
            let Some(hit) = room
                .scene
                .cast(&origin, &dir, 1e-6, config.max_depth_m * len)
            else {
                continue;
            };
            let z = hit.distance / len;
            if z < config.min_depth_m
                || z > config.max_depth_m
                || hit.normal.dot(&dir).abs() < config.grazing_cos_min
            {
                continue;
            }
            let sigma = config.noise_base_m + config.noise_quadratic * (z - 0.4).powi(2);
            let z_noisy = z + sigma * normal01.sample(rng);
            let p = ray_cam * z_noisy;
            points.push([p.x, p.y, p.z]);
        }
    }
    points
}

/// Fuses the frames of one fragment into its first camera's frame and voxelises.
fn render_fragment(
    config: &IndoorConfig,
    room: &Room,
    seed: u64,
    scene: u64,
    fragment: usize,
) -> Result<(Vec<[f32; 3]>, Isometry3<f64>)> {
    let mut rng = sub_rng(seed, &[scene, 1, fragment as u64]);
    let poses = fragment_trajectory(config, room, &mut rng, fragment);
    let world_from_fragment = poses[0];
    let fragment_from_world = world_from_fragment.inverse();
    let frames: Vec<Vec<[f32; 3]>> = poses
        .par_iter()
        .enumerate()
        .map(|(f, pose)| {
            let mut frame_rng = sub_rng(seed, &[scene, 2, fragment as u64, f as u64]);
            let to_fragment = fragment_from_world * pose;
            render_frame(config, room, pose, &mut frame_rng)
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
    Ok((points, world_from_fragment))
}

/// Generates scene `scene` of `seed`: its fragments and all pairs with overlap >= 10 %.
///
/// # Errors
/// [`DataError::InvalidConfig`]; [`DataError::Synthesis`] when a fragment comes out empty.
pub fn generate_scene(config: &IndoorConfig, seed: u64, scene: usize) -> Result<SyntheticScene> {
    config.validate()?;
    let room = Room::generate(config, seed, scene as u64);
    let rendered: Vec<(Vec<[f32; 3]>, Isometry3<f64>)> = (0..config.num_fragments)
        .into_par_iter()
        .map(|k| render_fragment(config, &room, seed, scene as u64, k))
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
        let mut rng = sub_rng(1, &[]);
        let points = render_frame(&config, &room, &pose, &mut rng);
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
    fn invalid_config_is_a_typed_error() {
        let config = IndoorConfig {
            num_fragments: 1,
            ..IndoorConfig::default()
        };
        assert!(matches!(
            generate_scene(&config, 0, 0),
            Err(DataError::InvalidConfig { .. })
        ));
    }
}
