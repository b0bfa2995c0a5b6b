//! Procedural rooms for the indoor generator: a footprint polygon (rectangle, L-shape, cut corner,
//! angled wall, alcove) with doors and windows, kitchen runs, furniture, wall fittings and dense
//! clutter at 0.03-1 m scale, standing, lying and tilted at many orientations.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Point2, Point3, Rotation3, Vector2, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;

use super::indoor_config::IndoorConfig;
use super::raycast::{Primitive, Scene};
use super::sub_rng;

/// Wall, floor and ceiling thickness (m).
const WALL_T: f64 = 0.1;

/// A procedural room: its primitives and the camera path's centre.
#[derive(Debug, Clone)]
pub struct Room {
    /// Solids (walls with openings, floor, ceiling, furniture, clutter), prepared for casting.
    pub scene: Scene,
    /// Size `(x, y, z)` of the footprint's bounding box; the room spans `[0, size]`.
    pub size: Vector3<f64>,
    /// The footprint, counter-clockwise (m).
    pub footprint: Vec<Point2<f64>>,
    /// Centre of the camera path (horizontal).
    pub path_centre: Point3<f64>,
    /// Radius of the camera path.
    pub path_radius: f64,
}

fn uniform(rng: &mut StdRng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn chance(rng: &mut StdRng, p: f64) -> bool {
    rng.random::<f64>() < p
}

/// A rotation drawn uniformly enough for clutter (random axis, random angle).
fn any_rotation(rng: &mut StdRng) -> Rotation3<f64> {
    let z = uniform(rng, -1.0, 1.0);
    let phi = uniform(rng, 0.0, TAU);
    let r = (1.0 - z * z).sqrt();
    let axis = Vector3::new(r * phi.cos(), r * phi.sin(), z);
    Rotation3::from_scaled_axis(axis * uniform(rng, 0.0, PI))
}

/// A local frame on the floor plan: `origin`, rotated by `yaw` about +z. Furniture is built in
/// its frame with local +y pointing into the room.
#[derive(Debug, Clone, Copy)]
struct Frame {
    origin: Point3<f64>,
    yaw: f64,
}

impl Frame {
    fn at(&self, x: f64, y: f64, z: f64) -> Point3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Point3::new(
            self.origin.x + c * x - s * y,
            self.origin.y + s * x + c * y,
            self.origin.z + z,
        )
    }

    fn child(&self, x: f64, y: f64, z: f64, yaw: f64) -> Frame {
        Frame {
            origin: self.at(x, y, z),
            yaw: self.yaw + yaw,
        }
    }

    fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw)
    }

    /// The box `[min, max]` of the local frame.
    fn cuboid(&self, min: [f64; 3], max: [f64; 3]) -> Primitive {
        Primitive::Box {
            center: self.at(
                (min[0] + max[0]) / 2.0,
                (min[1] + max[1]) / 2.0,
                (min[2] + max[2]) / 2.0,
            ),
            half: Vector3::new(
                (max[0] - min[0]) / 2.0,
                (max[1] - min[1]) / 2.0,
                (max[2] - min[2]) / 2.0,
            ),
            yaw: self.yaw,
        }
    }

    /// A box of half extents `half` centred at local `(x, y, z)`, tilted by `tilt` (in the
    /// local frame) before the frame's yaw.
    fn tilted(
        &self,
        x: f64,
        y: f64,
        z: f64,
        half: Vector3<f64>,
        tilt: Rotation3<f64>,
    ) -> Primitive {
        Primitive::OrientedBox {
            center: self.at(x, y, z),
            half,
            rotation: self.rotation() * tilt,
        }
    }

    fn cylinder(&self, x: f64, y: f64, z: f64, radius: f64, height: f64) -> Primitive {
        Primitive::Cylinder {
            base: self.at(x, y, z),
            radius,
            height,
        }
    }

    /// A cylinder from local `(x, y, z)` along the local direction `axis`.
    fn rod(
        &self,
        x: f64,
        y: f64,
        z: f64,
        axis: Vector3<f64>,
        radius: f64,
        length: f64,
    ) -> Primitive {
        Primitive::OrientedCylinder {
            base: self.at(x, y, z),
            axis: self.rotation() * axis.normalize(),
            radius,
            height: length,
        }
    }

    fn ellipsoid(&self, x: f64, y: f64, z: f64, radii: Vector3<f64>) -> Primitive {
        Primitive::Ellipsoid {
            center: self.at(x, y, z),
            radii,
            rotation: self.rotation(),
        }
    }
}

/// The footprint polygon (counter-clockwise, starting `(0, 0) -> (w, 0)`) and the camera path
/// centre, before the shift that puts the bounding box at the origin.
fn footprint(rng: &mut StdRng, config: &IndoorConfig) -> (Vec<Point2<f64>>, Point2<f64>) {
    let w = uniform(rng, config.room_min_m, config.room_max_m);
    let d = uniform(rng, config.room_min_m, config.room_max_m);
    let p = Point2::new;
    let shape = if chance(rng, config.rectangular_share) {
        0
    } else {
        rng.random_range(1..4usize)
    };
    let (mut poly, centre) = match shape {
        // L-shape: the (w, d) corner removed; the camera stands where both arms are in view.
        1 => {
            let (a, b) = (uniform(rng, 0.3, 0.5) * w, uniform(rng, 0.3, 0.5) * d);
            (
                vec![
                    p(0.0, 0.0),
                    p(w, 0.0),
                    p(w, d - b),
                    p(w - a, d - b),
                    p(w - a, d),
                    p(0.0, d),
                ],
                p((w - a) / 2.0, (d - b) / 2.0),
            )
        }
        // A corner cut by a diagonal wall.
        2 => {
            let (a, b) = (uniform(rng, 0.8, 0.4 * w), uniform(rng, 0.8, 0.4 * d));
            (
                vec![p(0.0, 0.0), p(w, 0.0), p(w, d - b), p(w - a, d), p(0.0, d)],
                p(w / 2.0, d / 2.0),
            )
        }
        // One wall off square.
        3 => {
            let s = uniform(rng, -1.2, 1.2);
            (
                vec![p(0.0, 0.0), p(w, 0.0), p(w + s, d), p(0.0, d)],
                p((w + s.min(0.0)) / 2.0, d / 2.0),
            )
        }
        _ => (
            vec![p(0.0, 0.0), p(w, 0.0), p(w, d), p(0.0, d)],
            p(w / 2.0, d / 2.0),
        ),
    };
    // An alcove in the first wall.
    if chance(rng, config.alcove_share) {
        let width = uniform(rng, 0.8, 1.8).min(w - 1.0);
        let depth = uniform(rng, 0.4, 1.1);
        let u0 = uniform(rng, 0.4, (w - width - 0.4).max(0.41));
        poly.splice(
            1..1,
            [
                p(u0, 0.0),
                p(u0, -depth),
                p(u0 + width, -depth),
                p(u0 + width, 0.0),
            ],
        );
    }
    (poly, centre)
}

/// Whether `q` lies inside the polygon (even-odd rule).
fn inside(poly: &[Point2<f64>], q: &Point2<f64>) -> bool {
    let mut inside = false;
    for (i, a) in poly.iter().enumerate() {
        let b = poly[(i + 1) % poly.len()];
        if (a.y > q.y) != (b.y > q.y) && q.x < a.x + (q.y - a.y) * (b.x - a.x) / (b.y - a.y) {
            inside = !inside;
        }
    }
    inside
}

/// Distance from `q` to the nearest edge of the polygon.
fn wall_distance(poly: &[Point2<f64>], q: &Point2<f64>) -> f64 {
    (0..poly.len())
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            let ab = b - a;
            let t = ((q - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
            (q - (a + ab * t)).norm()
        })
        .fold(f64::INFINITY, f64::min)
}

/// One wall along `[0, length]` of `frame` (local -y is outside) with openings
/// `(u0, u1, z0, z1)`, extended by `ext0` / `ext1` past its ends to close convex corners.
fn wall(
    prims: &mut Vec<Primitive>,
    frame: &Frame,
    length: f64,
    height: f64,
    openings: &[(f64, f64, f64, f64)],
    ext: (f64, f64),
) {
    let piece = |u0: f64, u1: f64, z0: f64, z1: f64| frame.cuboid([u0, -WALL_T, z0], [u1, 0.0, z1]);
    let mut u = -ext.0;
    for &(u0, u1, z0, z1) in openings {
        if u0 > u {
            prims.push(piece(u, u0, 0.0, height));
        }
        if z0 > 0.0 {
            prims.push(piece(u0, u1, 0.0, z0));
        }
        if z1 < height {
            prims.push(piece(u0, u1, z1, height));
        }
        u = u1;
    }
    if u < length + ext.1 {
        prims.push(piece(u, length + ext.1, 0.0, height));
    }
}

impl Room {
    /// Builds room `index` of `seed`.
    pub fn generate(config: &IndoorConfig, seed: u64, index: u64) -> Self {
        let mut rng = sub_rng(seed, &[index, 0]);
        let rng = &mut rng;
        let (mut poly, centre) = footprint(rng, config);
        let min = poly
            .iter()
            .fold(Point2::new(f64::INFINITY, f64::INFINITY), |m, q| {
                Point2::new(m.x.min(q.x), m.y.min(q.y))
            });
        for q in &mut poly {
            *q -= min.coords;
        }
        let centre = centre - min.coords;
        let max = poly.iter().fold(Point2::origin(), |m: Point2<f64>, q| {
            Point2::new(m.x.max(q.x), m.y.max(q.y))
        });
        let height = uniform(rng, 2.4, 3.2);
        let size = Vector3::new(max.x, max.y, height);
        // Floor and ceiling slabs reach past the walls, under the corridors behind doors.
        let m = 2.0;
        let mut prims = vec![
            Frame {
                origin: Point3::origin(),
                yaw: 0.0,
            }
            .cuboid([-m, -m, -WALL_T], [max.x + m, max.y + m, 0.0]),
            Frame {
                origin: Point3::origin(),
                yaw: 0.0,
            }
            .cuboid([-m, -m, height], [max.x + m, max.y + m, height + WALL_T]),
        ];
        let walls: Vec<(Frame, f64)> = (0..poly.len())
            .map(|i| {
                let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                let d = b - a;
                (
                    Frame {
                        origin: Point3::new(a.x, a.y, 0.0),
                        yaw: d.y.atan2(d.x),
                    },
                    d.norm(),
                )
            })
            .collect();
        for (i, (frame, length)) in walls.iter().enumerate() {
            let n = poly.len();
            let turn = |j: usize| {
                let (a, b, c) = (poly[(j + n - 1) % n], poly[j], poly[(j + 1) % n]);
                let (u, v): (Vector2<f64>, Vector2<f64>) = (b - a, c - b);
                u.x * v.y - u.y * v.x > 0.0
            };
            let ext = (
                if turn(i) { WALL_T } else { 0.0 },
                if turn((i + 1) % n) { WALL_T } else { 0.0 },
            );
            let openings = openings(rng, *length, height);
            wall(&mut prims, frame, *length, height, &openings, ext);
            for &(u0, u1, z0, _) in &openings {
                // Behind a door: the far wall of a corridor, so the opening shows depth.
                if z0 == 0.0 {
                    let dd = uniform(rng, 1.0, 2.0);
                    prims
                        .push(frame.cuboid([u0 - 1.0, -dd - WALL_T, 0.0], [u1 + 1.0, -dd, height]));
                }
            }
            wall_fittings(&mut prims, rng, frame, *length, height, &openings, config);
        }
        let path_centre = Point3::new(centre.x, centre.y, 0.0);
        // The camera walks ahead of its view on this circle, 1.8 m or more from the nearest
        // wall where the room allows, so it sees 1-3 m far.
        let path_radius = uniform(rng, 0.4, 1.0)
            .min(wall_distance(&poly, &centre) - 1.8)
            .max(0.2);
        let keep_out = path_radius + 0.3;
        let free = |q: &Point3<f64>, margin: f64| {
            (q - path_centre).xy().norm() > keep_out + margin
                && inside(&poly, &Point2::new(q.x, q.y))
        };
        let density = config.clutter_density;
        // Kitchen runs and large pieces along the walls, then free-standing furniture.
        let along_walls = (rng.random_range(7..13usize) as f64 * density.sqrt()).round() as usize;
        let total_length: f64 = walls.iter().map(|(_, l)| l).sum();
        for _ in 0..along_walls {
            let mut pick = uniform(rng, 0.0, total_length);
            let (frame, length) = walls
                .iter()
                .find(|(_, l)| {
                    pick -= l;
                    pick <= 0.0
                })
                .copied()
                .unwrap_or(walls[0]);
            if length < 1.0 {
                continue;
            }
            let u = uniform(rng, 0.4, length - 0.4);
            let f = frame.child(u, 0.02, 0.0, 0.0);
            if !free(&f.at(0.0, 0.4, 0.0), 0.0) {
                continue;
            }
            wall_piece(&mut prims, rng, &f, length - u, density);
        }
        let standing = (rng.random_range(2..7usize) as f64 * density.sqrt()).round() as usize;
        for _ in 0..standing * 4 {
            if prims.len() > config.max_primitives {
                break;
            }
            let q = Point3::new(
                uniform(rng, 0.4, max.x - 0.4),
                uniform(rng, 0.4, max.y - 0.4),
                0.0,
            );
            if !free(&q, 0.6) {
                continue;
            }
            let f = Frame {
                origin: q,
                yaw: uniform(rng, 0.0, TAU),
            };
            free_piece(&mut prims, rng, &f, density);
        }
        // Floor clutter: bins, boxes, bags, toys.
        let floor_items = (rng.random_range(6..18usize) as f64 * density).round() as usize;
        for _ in 0..floor_items {
            let q = Point3::new(
                uniform(rng, 0.2, max.x - 0.2),
                uniform(rng, 0.2, max.y - 0.2),
                0.0,
            );
            if free(&q, 0.0) {
                floor_object(&mut prims, rng, &q);
            }
        }
        // Ceiling lights.
        for _ in 0..rng.random_range(0..3usize) {
            let q = Point3::new(
                uniform(rng, 0.5, max.x - 0.5),
                uniform(rng, 0.5, max.y - 0.5),
                height,
            );
            if inside(&poly, &Point2::new(q.x, q.y)) {
                let drop = uniform(rng, 0.0, 0.8);
                prims.push(Primitive::Cylinder {
                    base: q - Vector3::z() * drop,
                    radius: 0.006,
                    height: drop,
                });
                let r = uniform(rng, 0.12, 0.3);
                prims.push(Primitive::Ellipsoid {
                    center: q - Vector3::z() * drop,
                    radii: Vector3::new(r, r, r * uniform(rng, 0.3, 0.8)),
                    rotation: Rotation3::identity(),
                });
            }
        }
        Room {
            scene: Scene::new(prims),
            size,
            footprint: poly,
            path_centre,
            path_radius,
        }
    }
}

/// Doors and windows of one wall, sorted along it.
fn openings(rng: &mut StdRng, length: f64, height: f64) -> Vec<(f64, f64, f64, f64)> {
    let mut openings: Vec<(f64, f64, f64, f64)> = Vec::new();
    if length < 1.8 {
        return openings;
    }
    for _ in 0..rng.random_range(0..3usize) {
        let is_door = chance(rng, 0.5);
        let width = if is_door {
            uniform(rng, 0.8, 1.0)
        } else {
            uniform(rng, 0.6, 1.6)
        };
        let u0 = uniform(rng, 0.3, (length - width - 0.3).max(0.31));
        let (z0, z1) = if is_door {
            (0.0, 2.05f64.min(height - 0.2))
        } else {
            (
                uniform(rng, 0.8, 1.0),
                uniform(rng, 1.8, 2.2).min(height - 0.2),
            )
        };
        let candidate = (u0, u0 + width, z0, z1);
        if candidate.1 < length - 0.2
            && openings
                .iter()
                .all(|o| candidate.1 + 0.2 < o.0 || candidate.0 > o.1 + 0.2)
        {
            openings.push(candidate);
        }
    }
    openings.sort_by(|a, b| a.0.total_cmp(&b.0));
    openings
}

/// Things on a wall: pictures, radiators, pipes, switches, wall shelves, window sills.
fn wall_fittings(
    prims: &mut Vec<Primitive>,
    rng: &mut StdRng,
    wall: &Frame,
    length: f64,
    height: f64,
    openings: &[(f64, f64, f64, f64)],
    config: &IndoorConfig,
) {
    let clear = |u0: f64, u1: f64| openings.iter().all(|o| u1 < o.0 - 0.05 || u0 > o.1 + 0.05);
    for &(u0, u1, z0, _) in openings {
        if z0 > 0.0 && chance(rng, 0.7) {
            // Window sill.
            prims.push(wall.cuboid([u0 - 0.05, 0.0, z0 - 0.03], [u1 + 0.05, 0.08, z0]));
        }
    }
    let count = (rng.random_range(2..7usize) as f64 * config.clutter_density).round() as usize;
    for _ in 0..count {
        if length < 1.0 {
            return;
        }
        let w = uniform(rng, 0.2, 1.0_f64.min(length - 0.4));
        let u0 = uniform(rng, 0.2, length - w - 0.2);
        if !clear(u0, u0 + w) {
            continue;
        }
        let f = wall.child(u0 + w / 2.0, 0.0, 0.0, 0.0);
        match rng.random_range(0..6usize) {
            // Picture or board, a few cm proud.
            0 | 1 => {
                let (h, z) = (uniform(rng, 0.2, 0.8), uniform(rng, 1.2, 1.8));
                let proud = uniform(rng, 0.01, 0.05);
                prims.push(f.cuboid(
                    [-w / 2.0, 0.0, z],
                    [w / 2.0, proud, (z + h).min(height - 0.05)],
                ));
            }
            // Radiator: fins under a window height.
            2 => {
                let fins = (w / 0.06) as usize;
                let h = uniform(rng, 0.4, 0.7);
                for k in 0..fins {
                    let x = -w / 2.0 + k as f64 * 0.06;
                    prims.push(f.cuboid([x, 0.03, 0.12], [x + 0.025, 0.11, 0.12 + h]));
                }
            }
            // Pipe along the wall, at any height, with a drop to the floor sometimes.
            3 => {
                let z = uniform(rng, 0.1, height - 0.2);
                let r = uniform(rng, 0.01, 0.05);
                prims.push(f.rod(-w / 2.0, r + 0.02, z, Vector3::x(), r, w));
                if chance(rng, 0.5) {
                    prims.push(f.cylinder(w / 2.0, r + 0.02, 0.0, r, z));
                }
            }
            // Wall shelf with objects.
            4 => {
                let z = uniform(rng, 1.0, 2.0);
                let d = uniform(rng, 0.15, 0.3);
                prims.push(f.cuboid([-w / 2.0, 0.0, z - 0.025], [w / 2.0, d, z]));
                for _ in 0..rng.random_range(1..5usize) {
                    let p = f.at(uniform(rng, -w / 2.0 + 0.05, w / 2.0 - 0.05), d / 2.0, z);
                    object(prims, rng, &p, d.min(0.25));
                }
            }
            // Switch, socket or clock.
            _ => {
                let z = uniform(rng, 0.3, 2.0);
                let r = uniform(rng, 0.04, 0.18);
                prims.push(f.rod(0.0, 0.0, z, Vector3::y(), r, uniform(rng, 0.01, 0.04)));
            }
        }
    }
}

/// A small object standing (or lying) on a surface at world point `p`; sizes up to `max_size`.
fn object(prims: &mut Vec<Primitive>, rng: &mut StdRng, p: &Point3<f64>, max_size: f64) {
    let s = max_size.max(0.06);
    let f = Frame {
        origin: *p,
        yaw: uniform(rng, 0.0, TAU),
    };
    match rng.random_range(0..9usize) {
        // Upright box.
        0 => {
            let (w, d, h) = (
                uniform(rng, 0.04, s),
                uniform(rng, 0.04, s),
                uniform(rng, 0.03, s),
            );
            prims.push(f.cuboid([-w / 2.0, -d / 2.0, 0.0], [w / 2.0, d / 2.0, h]));
        }
        // A box at any orientation, resting partly sunk in the surface.
        1 => {
            let half = Vector3::new(
                uniform(rng, 0.02, s / 2.0),
                uniform(rng, 0.02, s / 2.0),
                uniform(rng, 0.01, s / 3.0),
            );
            prims.push(f.tilted(0.0, 0.0, half.min(), half, any_rotation(rng)));
        }
        // Bottle: body, shoulder, neck.
        2 => {
            let r = uniform(rng, 0.025, 0.05);
            let h = uniform(rng, 0.12, 0.3);
            prims.push(f.cylinder(0.0, 0.0, 0.0, r, h));
            prims.push(f.ellipsoid(0.0, 0.0, h, Vector3::new(r, r, r * 0.8)));
            prims.push(f.cylinder(0.0, 0.0, h, r * 0.35, uniform(rng, 0.05, 0.1) + r * 0.8));
        }
        // Mug or jar with a handle.
        3 => {
            let r = uniform(rng, 0.03, 0.09);
            let h = uniform(rng, 0.06, 0.2);
            prims.push(f.cylinder(0.0, 0.0, 0.0, r, h));
            if chance(rng, 0.6) {
                prims.push(f.cuboid([r, -0.008, h * 0.2], [r + 0.03, 0.008, h * 0.8]));
            }
        }
        // A cylinder lying on its side (can, rolling pin, tube).
        4 => {
            let r = uniform(rng, 0.02, 0.07);
            let len = uniform(rng, 0.08, s.max(0.1));
            prims.push(f.rod(-len / 2.0, 0.0, r, Vector3::x(), r, len));
        }
        // Fruit or ball.
        5 => {
            let r = uniform(rng, 0.03, 0.09);
            prims.push(f.ellipsoid(0.0, 0.0, r, Vector3::new(r, r, r * uniform(rng, 0.8, 1.1))));
        }
        // Bowl, pot or pan: a flattened dome, maybe on a cylinder.
        6 => {
            let a = uniform(rng, 0.06, 0.16);
            let b = a * uniform(rng, 0.3, 0.7);
            if chance(rng, 0.5) {
                let h = uniform(rng, 0.05, 0.15);
                prims.push(f.cylinder(0.0, 0.0, 0.0, a, h));
                prims.push(f.ellipsoid(0.0, 0.0, h, Vector3::new(a, a, b * 0.4)));
                prims.push(f.rod(
                    a * 0.9,
                    0.0,
                    h * 0.7,
                    Vector3::new(1.0, 0.0, 0.2),
                    0.012,
                    0.15,
                ));
            } else {
                prims.push(f.ellipsoid(0.0, 0.0, 0.0, Vector3::new(a, a, b)));
            }
        }
        // Stack of books or plates, each turned a little.
        7 => {
            let (w, d) = (uniform(rng, 0.12, 0.3), uniform(rng, 0.1, 0.25));
            let mut z = 0.0;
            for _ in 0..rng.random_range(2..6usize) {
                let t = uniform(rng, 0.015, 0.05);
                let g = f.child(0.0, 0.0, z, uniform(rng, -0.3, 0.3));
                prims.push(g.cuboid([-w / 2.0, -d / 2.0, 0.0], [w / 2.0, d / 2.0, t]));
                z += t;
            }
        }
        // Kettle or vase: a body with a tilted spout.
        _ => {
            let r = uniform(rng, 0.05, 0.1);
            let h = uniform(rng, 0.1, 0.3);
            prims.push(f.ellipsoid(0.0, 0.0, h / 2.0, Vector3::new(r, r, h / 2.0)));
            prims.push(f.rod(
                r * 0.6,
                0.0,
                h * 0.3,
                Vector3::new(1.0, 0.0, 1.0),
                0.012,
                r + 0.05,
            ));
        }
    }
}

/// `count` objects spread over the rectangle `[x0, x1] x [y0, y1]` (`area`) at height `z` of `f`.
fn objects_on(
    prims: &mut Vec<Primitive>,
    rng: &mut StdRng,
    f: &Frame,
    [x0, x1, y0, y1]: [f64; 4],
    z: f64,
    count: usize,
    max_size: f64,
) {
    for _ in 0..count {
        let p = f.at(uniform(rng, x0, x1), uniform(rng, y0, y1), z);
        object(prims, rng, &p, max_size);
    }
}

/// Door fronts with handles on the face `y = depth` of a unit `[-w/2, w/2] x [z0, z1]`; a door
/// stands open at an angle sometimes.
fn fronts(
    prims: &mut Vec<Primitive>,
    rng: &mut StdRng,
    f: &Frame,
    w: f64,
    depth: f64,
    (z0, z1): (f64, f64),
) {
    let doors = if w > 0.7 { 2 } else { 1 };
    let dw = w / doors as f64;
    let drawers = chance(rng, 0.3);
    for k in 0..doors {
        let x0 = -w / 2.0 + k as f64 * dw + 0.003;
        let x1 = x0 + dw - 0.006;
        if drawers {
            let n = rng.random_range(2..5usize);
            let dh = (z1 - z0) / n as f64;
            for j in 0..n {
                let (a, b) = (z0 + j as f64 * dh + 0.003, z0 + (j + 1) as f64 * dh - 0.003);
                prims.push(f.cuboid([x0, depth, a], [x1, depth + 0.018, b]));
                let hz = (a + b) / 2.0;
                prims.push(f.rod(
                    (x0 + x1) / 2.0 - 0.06,
                    depth + 0.04,
                    hz,
                    Vector3::x(),
                    0.006,
                    0.12,
                ));
            }
            continue;
        }
        if chance(rng, 0.12) {
            // Open door hinged at its outer edge.
            let (hinge, sign) = if k == 0 { (x0, 1.0) } else { (x1, -1.0) };
            let angle = uniform(rng, 0.4, 1.6);
            let g = f.child(hinge, depth, 0.0, sign * angle);
            let (a, b) = if sign > 0.0 {
                (0.0, x1 - x0)
            } else {
                (x0 - x1, 0.0)
            };
            prims.push(g.cuboid([a, 0.0, z0], [b, 0.018, z1]));
            continue;
        }
        prims.push(f.cuboid([x0, depth, z0], [x1, depth + 0.018, z1]));
        let hx = if k == 0 { x1 - 0.05 } else { x0 + 0.05 };
        let len = uniform(rng, 0.08, 0.25).min(z1 - z0 - 0.04);
        let hz = if z0 > 1.0 { z0 + 0.05 } else { z1 - 0.05 - len };
        prims.push(f.cylinder(hx, depth + 0.04, hz, 0.006, len));
    }
}

/// A piece against a wall; `f` is on the wall, local +y into the room, `room_left` metres of
/// wall to the right of it.
fn wall_piece(
    prims: &mut Vec<Primitive>,
    rng: &mut StdRng,
    f: &Frame,
    room_left: f64,
    density: f64,
) {
    let busy =
        |rng: &mut StdRng, base: f64| (base * density * uniform(rng, 0.5, 1.5)).round() as usize;
    match rng.random_range(0..8usize) {
        // Kitchen run: base units with plinth, worktop and clutter, wall units above.
        0..=2 => {
            let units = rng.random_range(2..7usize);
            let mut x = 0.0;
            let top = uniform(rng, 0.85, 0.95);
            let depth = uniform(rng, 0.5, 0.65);
            // Units of a run share one width, as fitted kitchens do (repeated fronts).
            let w = uniform(rng, 0.4, 0.8);
            for _ in 0..units {
                if x + w > room_left {
                    break;
                }
                let g = f.child(x + w / 2.0, 0.0, 0.0, 0.0);
                prims.push(g.cuboid([-w / 2.0, 0.0, 0.1], [w / 2.0, depth - 0.02, top - 0.04]));
                prims.push(g.cuboid([-w / 2.0, 0.0, 0.0], [w / 2.0, depth - 0.08, 0.1]));
                fronts(prims, rng, &g, w, depth - 0.02, (0.1, top - 0.05));
                prims.push(g.cuboid([-w / 2.0, 0.0, top - 0.04], [w / 2.0, depth + 0.03, top]));
                let n = busy(rng, w / 0.2);
                objects_on(
                    prims,
                    rng,
                    &g,
                    [-w / 2.0 + 0.05, w / 2.0 - 0.05, 0.05, depth - 0.05],
                    top,
                    n,
                    0.3,
                );
                if chance(rng, 0.6) {
                    let z0 = uniform(rng, 1.4, 1.6);
                    let z1 = z0 + uniform(rng, 0.5, 0.8);
                    let d = uniform(rng, 0.3, 0.38);
                    prims.push(g.cuboid([-w / 2.0, 0.0, z0], [w / 2.0, d - 0.02, z1]));
                    if chance(rng, 0.75) {
                        fronts(prims, rng, &g, w, d - 0.02, (z0, z1));
                    } else {
                        // Open shelf unit: boards with objects.
                        prims.push(g.cuboid([-w / 2.0, 0.0, z0], [w / 2.0, d, z0 + 0.02]));
                        let n = busy(rng, 3.0);
                        objects_on(
                            prims,
                            rng,
                            &g,
                            [-w / 2.0 + 0.05, w / 2.0 - 0.05, 0.05, d - 0.05],
                            z1,
                            n,
                            0.2,
                        );
                    }
                }
                x += w;
            }
        }
        // Fridge or tall cupboard.
        3 => {
            let (w, d, h) = (
                uniform(rng, 0.55, 0.9),
                uniform(rng, 0.55, 0.7),
                uniform(rng, 1.6, 2.1),
            );
            prims.push(f.cuboid([-w / 2.0, 0.0, 0.0], [w / 2.0, d, h]));
            let split = h * uniform(rng, 0.55, 0.7);
            prims.push(f.cuboid(
                [-w / 2.0 + 0.005, d, 0.02],
                [w / 2.0 - 0.005, d + 0.03, split - 0.005],
            ));
            prims.push(f.cuboid(
                [-w / 2.0 + 0.005, d, split + 0.005],
                [w / 2.0 - 0.005, d + 0.03, h - 0.01],
            ));
            prims.push(f.cylinder(w / 2.0 - 0.06, d + 0.06, split - 0.45, 0.012, 0.35));
            prims.push(f.cylinder(w / 2.0 - 0.06, d + 0.06, split + 0.08, 0.012, 0.3));
            if chance(rng, 0.5) {
                let n = busy(rng, 2.0);
                objects_on(
                    prims,
                    rng,
                    f,
                    [-w / 2.0 + 0.05, w / 2.0 - 0.05, 0.05, d - 0.05],
                    h,
                    n,
                    0.3,
                );
            }
        }
        // Bookcase or open shelf, boards full of books and objects.
        4 => {
            let (w, d, h) = (
                uniform(rng, 0.6, 1.6),
                uniform(rng, 0.25, 0.45),
                uniform(rng, 0.8, 2.2),
            );
            prims.push(f.cuboid([-w / 2.0, 0.0, 0.0], [-w / 2.0 + 0.02, d, h]));
            prims.push(f.cuboid([w / 2.0 - 0.02, 0.0, 0.0], [w / 2.0, d, h]));
            prims.push(f.cuboid([-w / 2.0, 0.0, 0.0], [w / 2.0, 0.015, h]));
            let boards = rng.random_range(3..7usize);
            for b in 0..boards {
                let z = h * b as f64 / (boards - 1) as f64;
                prims.push(f.cuboid(
                    [-w / 2.0, 0.0, (z - 0.02).max(0.0)],
                    [w / 2.0, d, z.max(0.02)],
                ));
                if b + 1 == boards {
                    break;
                }
                let gap = h / (boards - 1) as f64 - 0.03;
                if chance(rng, 0.5) {
                    // A row of books, some leaning.
                    let mut x = -w / 2.0 + 0.03;
                    while x < w / 2.0 - 0.06 {
                        let t = uniform(rng, 0.015, 0.06);
                        let bh = uniform(rng, 0.5, 0.95) * gap;
                        let bd = uniform(rng, 0.6, 0.95) * d;
                        let lean = if chance(rng, 0.15) {
                            uniform(rng, -0.35, 0.35)
                        } else {
                            0.0
                        };
                        let tilt = Rotation3::from_axis_angle(&Vector3::y_axis(), lean);
                        prims.push(f.tilted(
                            x + t / 2.0,
                            bd / 2.0,
                            z + bh / 2.0,
                            Vector3::new(t / 2.0, bd / 2.0, bh / 2.0),
                            tilt,
                        ));
                        x += t + if chance(rng, 0.1) {
                            uniform(rng, 0.05, 0.2)
                        } else {
                            0.002
                        };
                    }
                } else {
                    let n = busy(rng, w / 0.25);
                    objects_on(
                        prims,
                        rng,
                        f,
                        [-w / 2.0 + 0.06, w / 2.0 - 0.06, 0.05, d - 0.05],
                        z,
                        n,
                        gap.min(0.3),
                    );
                }
            }
        }
        // Sofa or bed with cushions and pillows.
        5 => {
            let (w, d) = (uniform(rng, 1.4, 2.2), uniform(rng, 0.8, 2.0));
            let seat = uniform(rng, 0.35, 0.5);
            prims.push(f.cuboid([-w / 2.0, 0.0, 0.05], [w / 2.0, d, seat]));
            for x in [-w / 2.0 + 0.04, w / 2.0 - 0.04] {
                prims.push(f.cylinder(x, 0.05, 0.0, 0.025, 0.05));
                prims.push(f.cylinder(x, d - 0.05, 0.0, 0.025, 0.05));
            }
            let back = Rotation3::from_axis_angle(&Vector3::x_axis(), -uniform(rng, 0.0, 0.3));
            let bh = uniform(rng, 0.3, 0.55);
            prims.push(f.tilted(
                0.0,
                0.1,
                seat + bh / 2.0 - 0.05,
                Vector3::new(w / 2.0, 0.1, bh / 2.0),
                back,
            ));
            if chance(rng, 0.6) {
                for x in [-w / 2.0 + 0.1, w / 2.0 - 0.1] {
                    prims.push(f.rod(x, 0.0, seat + 0.05, Vector3::y(), 0.1, d));
                }
            }
            for _ in 0..rng.random_range(1..5usize) {
                let r = Vector3::new(
                    uniform(rng, 0.15, 0.3),
                    uniform(rng, 0.06, 0.12),
                    uniform(rng, 0.12, 0.22),
                );
                prims.push(f.ellipsoid(
                    uniform(rng, -w / 2.0 + 0.3, w / 2.0 - 0.3),
                    0.3,
                    seat + r.z * 0.7,
                    r,
                ));
            }
        }
        // Desk with a screen, a keyboard and a tower.
        6 => {
            let (w, d, h) = (
                uniform(rng, 0.9, 1.6),
                uniform(rng, 0.6, 0.8),
                uniform(rng, 0.7, 0.76),
            );
            prims.push(f.cuboid([-w / 2.0, 0.0, h - 0.03], [w / 2.0, d, h]));
            for x in [-w / 2.0 + 0.03, w / 2.0 - 0.03] {
                prims.push(f.cuboid([x - 0.02, 0.03, 0.0], [x + 0.02, d - 0.03, h - 0.03]));
            }
            let sw = uniform(rng, 0.4, 0.7);
            let tilt = Rotation3::from_axis_angle(&Vector3::x_axis(), uniform(rng, -0.25, 0.1));
            prims.push(f.cylinder(0.0, 0.15, h, 0.02, 0.15));
            prims.push(f.tilted(
                0.0,
                0.15,
                h + 0.15 + sw * 0.3,
                Vector3::new(sw / 2.0, 0.02, sw * 0.3),
                tilt,
            ));
            prims.push(f.cuboid([-0.22, d - 0.3, h], [0.22, d - 0.15, h + 0.025]));
            prims.push(f.cuboid(
                [w / 2.0 - 0.3, 0.1, 0.0],
                [w / 2.0 - 0.1, 0.55, uniform(rng, 0.35, 0.5)],
            ));
            let n = busy(rng, 3.0);
            objects_on(
                prims,
                rng,
                f,
                [-w / 2.0 + 0.1, w / 2.0 - 0.1, 0.1, d - 0.1],
                h,
                n,
                0.25,
            );
        }
        // Cabinet or chest of drawers, things on top.
        _ => {
            let (w, d, h) = (
                uniform(rng, 0.5, 1.4),
                uniform(rng, 0.35, 0.6),
                uniform(rng, 0.6, 1.4),
            );
            prims.push(f.cuboid([-w / 2.0, 0.0, 0.05], [w / 2.0, d, h]));
            fronts(prims, rng, f, w, d, (0.07, h - 0.02));
            let n = busy(rng, 3.0);
            objects_on(
                prims,
                rng,
                f,
                [-w / 2.0 + 0.05, w / 2.0 - 0.05, 0.05, d - 0.05],
                h,
                n,
                0.35,
            );
        }
    }
}

/// A chair at `f` facing local +y, pulled out and turned a little.
fn chair(prims: &mut Vec<Primitive>, rng: &mut StdRng, f: &Frame) {
    let s = uniform(rng, 0.4, 0.5);
    let seat = uniform(rng, 0.42, 0.48);
    if chance(rng, 0.4) {
        // Office chair: five-star base, column, seat and a reclined back.
        for k in 0..5 {
            let a = k as f64 * TAU / 5.0;
            prims.push(f.rod(
                0.0,
                0.0,
                0.05,
                Vector3::new(a.cos(), a.sin(), 0.0),
                0.015,
                0.3,
            ));
        }
        prims.push(f.cylinder(0.0, 0.0, 0.05, 0.025, seat - 0.1));
        prims.push(f.cuboid([-s / 2.0, -s / 2.0, seat - 0.07], [s / 2.0, s / 2.0, seat]));
        let back = Rotation3::from_axis_angle(&Vector3::x_axis(), uniform(rng, 0.05, 0.35));
        prims.push(f.tilted(
            0.0,
            -s / 2.0,
            seat + 0.3,
            Vector3::new(s / 2.0 - 0.03, 0.03, 0.22),
            back,
        ));
        return;
    }
    prims.push(f.cuboid([-s / 2.0, -s / 2.0, seat - 0.04], [s / 2.0, s / 2.0, seat]));
    let back = Rotation3::from_axis_angle(&Vector3::x_axis(), uniform(rng, 0.0, 0.25));
    let bh = uniform(rng, 0.3, 0.5);
    prims.push(f.tilted(
        0.0,
        -s / 2.0 + 0.02,
        seat + bh / 2.0,
        Vector3::new(s / 2.0, 0.02, bh / 2.0),
        back,
    ));
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        prims.push(f.cylinder(
            sx * (s / 2.0 - 0.03),
            sy * (s / 2.0 - 0.03),
            0.0,
            0.016,
            seat - 0.04,
        ));
    }
}

/// A free-standing piece at `f`: a table with chairs and things on it, an armchair, a plant, a
/// lamp, an island.
fn free_piece(prims: &mut Vec<Primitive>, rng: &mut StdRng, f: &Frame, density: f64) {
    let busy =
        |rng: &mut StdRng, base: f64| (base * density * uniform(rng, 0.5, 1.5)).round() as usize;
    match rng.random_range(0..6usize) {
        // Rectangular table, legs, chairs around it.
        0 | 1 => {
            let (w, d, h) = (
                uniform(rng, 0.7, 1.8),
                uniform(rng, 0.6, 1.0),
                uniform(rng, 0.7, 0.78),
            );
            prims.push(f.cuboid([-w / 2.0, -d / 2.0, h - 0.04], [w / 2.0, d / 2.0, h]));
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                let (x, y) = (sx * (w / 2.0 - 0.05), sy * (d / 2.0 - 0.05));
                if chance(rng, 0.5) {
                    prims.push(f.cylinder(x, y, 0.0, 0.025, h - 0.04));
                } else {
                    prims.push(f.cuboid(
                        [x - 0.025, y - 0.025, 0.0],
                        [x + 0.025, y + 0.025, h - 0.04],
                    ));
                }
            }
            let n = busy(rng, 4.0 * w);
            objects_on(
                prims,
                rng,
                f,
                [
                    -w / 2.0 + 0.08,
                    w / 2.0 - 0.08,
                    -d / 2.0 + 0.08,
                    d / 2.0 - 0.08,
                ],
                h,
                n,
                0.3,
            );
            for side in [-1.0, 1.0] {
                if chance(rng, 0.7) {
                    let x = uniform(rng, -w / 2.0 + 0.25, w / 2.0 - 0.25);
                    let g = f.child(
                        x,
                        side * (d / 2.0 + uniform(rng, 0.1, 0.4)),
                        0.0,
                        if side > 0.0 { PI } else { 0.0 } + uniform(rng, -0.5, 0.5),
                    );
                    chair(prims, rng, &g);
                }
            }
        }
        // Round table on a pedestal.
        2 => {
            let r = uniform(rng, 0.35, 0.7);
            let h = uniform(rng, 0.55, 0.78);
            prims.push(f.cylinder(0.0, 0.0, h - 0.03, r, 0.03));
            prims.push(f.cylinder(0.0, 0.0, 0.0, 0.04, h - 0.03));
            prims.push(f.ellipsoid(0.0, 0.0, 0.0, Vector3::new(0.25, 0.25, 0.04)));
            for _ in 0..busy(rng, 3.0) {
                let (a, q) = (uniform(rng, 0.0, TAU), uniform(rng, 0.0, r - 0.08));
                object(prims, rng, &f.at(q * a.cos(), q * a.sin(), h), 0.25);
            }
            if chance(rng, 0.6) {
                let a = uniform(rng, 0.0, TAU);
                let g = f.child((r + 0.3) * a.cos(), (r + 0.3) * a.sin(), 0.0, a + FRAC_PI_2);
                chair(prims, rng, &g);
            }
        }
        // Armchair: a soft base, rounded arms, a cushion.
        3 => {
            let w = uniform(rng, 0.7, 1.0);
            prims.push(f.cuboid([-w / 2.0, -0.4, 0.05], [w / 2.0, 0.4, 0.42]));
            prims.push(f.rod(-w / 2.0, -0.4, 0.5, Vector3::y(), 0.1, 0.8));
            prims.push(f.rod(w / 2.0, -0.4, 0.5, Vector3::y(), 0.1, 0.8));
            let back = Rotation3::from_axis_angle(&Vector3::x_axis(), -uniform(rng, 0.1, 0.3));
            prims.push(f.tilted(0.0, -0.33, 0.7, Vector3::new(w / 2.0, 0.08, 0.3), back));
            prims.push(f.ellipsoid(0.0, 0.0, 0.45, Vector3::new(w / 2.0 - 0.1, 0.3, 0.06)));
        }
        // Plant: pot and foliage.
        4 => {
            let r = uniform(rng, 0.1, 0.25);
            let h = uniform(rng, 0.2, 0.5);
            prims.push(f.cylinder(0.0, 0.0, 0.0, r, h));
            for _ in 0..rng.random_range(2..6usize) {
                let q = Vector3::new(
                    uniform(rng, -r, r),
                    uniform(rng, -r, r),
                    h + uniform(rng, 0.1, 0.7),
                );
                let radii = Vector3::new(
                    uniform(rng, 0.08, 0.3),
                    uniform(rng, 0.08, 0.3),
                    uniform(rng, 0.08, 0.3),
                );
                prims.push(Primitive::Ellipsoid {
                    center: f.at(q.x, q.y, q.z),
                    radii,
                    rotation: any_rotation(rng),
                });
            }
        }
        // Floor lamp: base, pole (maybe bent), shade.
        _ => {
            let h = uniform(rng, 1.0, 1.8);
            prims.push(f.cylinder(0.0, 0.0, 0.0, 0.15, 0.03));
            let lean = Vector3::new(uniform(rng, -0.3, 0.3), 0.0, 1.0);
            prims.push(f.rod(0.0, 0.0, 0.0, lean, 0.015, h));
            let top = lean.normalize() * h;
            let r = uniform(rng, 0.12, 0.3);
            prims.push(f.ellipsoid(
                top.x,
                top.y,
                top.z,
                Vector3::new(r, r, uniform(rng, 0.1, 0.25)),
            ));
        }
    }
}

/// Something on the floor at `p`: a bin, a box (maybe tipped over), a bag, a stack.
fn floor_object(prims: &mut Vec<Primitive>, rng: &mut StdRng, p: &Point3<f64>) {
    let f = Frame {
        origin: *p,
        yaw: uniform(rng, 0.0, TAU),
    };
    match rng.random_range(0..4usize) {
        0 => prims.push(f.cylinder(
            0.0,
            0.0,
            0.0,
            uniform(rng, 0.1, 0.2),
            uniform(rng, 0.25, 0.6),
        )),
        1 => {
            let half = Vector3::new(
                uniform(rng, 0.1, 0.3),
                uniform(rng, 0.1, 0.3),
                uniform(rng, 0.08, 0.25),
            );
            let tip = if chance(rng, 0.3) {
                Rotation3::from_axis_angle(&Vector3::x_axis(), uniform(rng, -0.6, 0.6))
            } else {
                Rotation3::identity()
            };
            prims.push(f.tilted(0.0, 0.0, half.z, half, tip));
            if chance(rng, 0.4) {
                object(prims, rng, &f.at(0.0, 0.0, 2.0 * half.z), 0.3);
            }
        }
        2 => {
            let r = Vector3::new(
                uniform(rng, 0.12, 0.3),
                uniform(rng, 0.1, 0.25),
                uniform(rng, 0.1, 0.3),
            );
            prims.push(f.ellipsoid(0.0, 0.0, r.z * 0.8, r));
        }
        _ => object(prims, rng, p, 0.35),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signed_area(poly: &[Point2<f64>]) -> f64 {
        (0..poly.len())
            .map(|i| {
                let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                a.x * b.y - a.y * b.x
            })
            .sum::<f64>()
            / 2.0
    }

    #[test]
    fn footprints_vary_and_contain_the_camera_path() {
        let config = IndoorConfig::default();
        let (mut non_rectangular, mut angled, mut alcoves) = (0, 0, 0);
        for k in 0..40 {
            let room = Room::generate(&config, 1, k);
            let poly = &room.footprint;
            assert!(signed_area(poly) > 6.0, "room {k}: {poly:?}");
            let centre = Point2::new(room.path_centre.x, room.path_centre.y);
            assert!(inside(poly, &centre), "room {k}: camera path outside");
            for a in 0..8 {
                let q = centre
                    + Vector2::new(f64::from(a).cos(), f64::from(a).sin()) * room.path_radius;
                assert!(inside(poly, &q), "room {k}: camera path leaves the room");
            }
            assert!(poly.iter().all(|q| q.x >= -1e-9 && q.y >= -1e-9));
            non_rectangular += usize::from(poly.len() > 4);
            alcoves += usize::from(poly.len() >= 8);
            angled += usize::from((0..poly.len()).any(|i| {
                let d = poly[(i + 1) % poly.len()] - poly[i];
                d.x.abs() > 1e-9 && d.y.abs() > 1e-9
            }));
            assert!(room.scene.primitives().len() > 60, "room {k} is bare");
        }
        assert!(non_rectangular >= 15 && angled >= 5 && alcoves >= 5);
    }

    #[test]
    fn inside_is_the_even_odd_rule() {
        let l = [
            Point2::new(0.0, 0.0),
            Point2::new(4.0, 0.0),
            Point2::new(4.0, 2.0),
            Point2::new(2.0, 2.0),
            Point2::new(2.0, 4.0),
            Point2::new(0.0, 4.0),
        ];
        assert!(inside(&l, &Point2::new(1.0, 3.0)));
        assert!(inside(&l, &Point2::new(3.0, 1.0)));
        assert!(!inside(&l, &Point2::new(3.0, 3.0)));
        assert!(!inside(&l, &Point2::new(-0.1, 1.0)));
    }

    #[test]
    fn rooms_are_deterministic() {
        let config = IndoorConfig::default();
        let a = Room::generate(&config, 4, 2);
        let b = Room::generate(&config, 4, 2);
        assert_eq!(a.scene.primitives(), b.scene.primitives());
        assert_ne!(
            a.scene.primitives(),
            Room::generate(&config, 4, 3).scene.primitives()
        );
    }
}
