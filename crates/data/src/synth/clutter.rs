//! Clutter of the rooms: small objects standing, lying and tilted on surfaces and on the floor,
//! at 0.03-1 m scale.

use std::f64::consts::{PI, TAU};

use nalgebra::{Point3, Rotation3, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;

use super::frame::Frame;
use super::raycast::Primitive;
use super::{chance, uniform};

/// A rotation drawn uniformly enough for clutter (random axis, random angle).
pub(super) fn any_rotation(rng: &mut StdRng) -> Rotation3<f64> {
    let z = uniform(rng, -1.0, 1.0);
    let phi = uniform(rng, 0.0, TAU);
    let r = (1.0 - z * z).sqrt();
    let axis = Vector3::new(r * phi.cos(), r * phi.sin(), z);
    Rotation3::from_scaled_axis(axis * uniform(rng, 0.0, PI))
}

/// A small object standing (or lying) on a surface at world point `p`; sizes up to `max_size`.
pub(super) fn object(prims: &mut Vec<Primitive>, rng: &mut StdRng, p: &Point3<f64>, max_size: f64) {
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
pub(super) fn objects_on(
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

/// Something on the floor at `p`: a bin, a box (maybe tipped over), a bag, a stack.
pub(super) fn floor_object(prims: &mut Vec<Primitive>, rng: &mut StdRng, p: &Point3<f64>) {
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
