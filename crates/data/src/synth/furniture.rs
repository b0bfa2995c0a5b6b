//! Furniture of the rooms: kitchen runs and wall pieces with door fronts, chairs, free-standing
//! pieces, and the fittings on the walls.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Rotation3, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;

use super::clutter::{any_rotation, object, objects_on};
use super::frame::Frame;
use super::indoor_config::IndoorConfig;
use super::raycast::Primitive;
use super::{chance, uniform};

/// Things on a wall: pictures, radiators, pipes, switches, wall shelves, window sills.
pub(super) fn wall_fittings(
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

/// Door fronts with handles on the face `y = depth` of a unit `[-w/2, w/2] x [z0, z1]`; a door
/// stands open at an angle sometimes.
pub(super) fn fronts(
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
pub(super) fn wall_piece(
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
pub(super) fn chair(prims: &mut Vec<Primitive>, rng: &mut StdRng, f: &Frame) {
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
pub(super) fn free_piece(prims: &mut Vec<Primitive>, rng: &mut StdRng, f: &Frame, density: f64) {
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
