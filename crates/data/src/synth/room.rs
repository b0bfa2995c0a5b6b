//! Procedural rooms for the indoor generator: a footprint polygon (rectangle, L-shape, cut corner,
//! angled wall, alcove) with doors and windows, kitchen runs, furniture, wall fittings and dense
//! clutter at 0.03-1 m scale, standing, lying and tilted at many orientations.

use std::f64::consts::TAU;

use nalgebra::{Point2, Point3, Rotation3, Vector2, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;

use super::clutter::floor_object;
use super::frame::Frame;
use super::furniture::{free_piece, wall_fittings, wall_piece};
use super::indoor_config::IndoorConfig;
use super::raycast::{Primitive, Scene};
use super::{chance, sub_rng, uniform};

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
