//! Scene primitives and ray casting against them (f64, analytic intersections).

use std::f64::consts::PI;

use nalgebra::{Point3, Rotation3, Vector3};

/// A solid the virtual sensors can see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Primitive {
    /// A box rotated by `yaw` radians about +z around its centre.
    Box {
        /// Centre (metres).
        center: Point3<f64>,
        /// Half extents along the box's own axes (metres).
        half: Vector3<f64>,
        /// Rotation about +z (radians).
        yaw: f64,
    },
    /// A vertical (z-aligned) solid cylinder.
    Cylinder {
        /// Centre of the bottom disc.
        base: Point3<f64>,
        /// Radius (metres).
        radius: f64,
        /// Height (metres).
        height: f64,
    },
    /// A box at any orientation.
    OrientedBox {
        /// Centre (metres).
        center: Point3<f64>,
        /// Half extents along the box's own axes (metres).
        half: Vector3<f64>,
        /// `world_from_box` rotation.
        rotation: Rotation3<f64>,
    },
    /// A solid cylinder along any axis.
    OrientedCylinder {
        /// Centre of the bottom disc.
        base: Point3<f64>,
        /// Unit axis, from the bottom disc to the top disc.
        axis: Vector3<f64>,
        /// Radius (metres).
        radius: f64,
        /// Height (metres).
        height: f64,
    },
    /// A solid ellipsoid at any orientation (a sphere when the radii are equal).
    Ellipsoid {
        /// Centre (metres).
        center: Point3<f64>,
        /// Semi-axes along the ellipsoid's own axes (metres).
        radii: Vector3<f64>,
        /// `world_from_ellipsoid` rotation.
        rotation: Rotation3<f64>,
    },
    /// The plane `z = height`, seen from both sides.
    Ground {
        /// Height of the plane (metres).
        height: f64,
    },
}

/// A ray-surface intersection.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Distance along the (unit) ray direction.
    pub distance: f64,
    /// Unit surface normal at the hit (facing either way).
    pub normal: Vector3<f64>,
}

impl Primitive {
    /// The nearest intersection with `distance > min_distance`, if any.
    pub fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        min_distance: f64,
    ) -> Option<Hit> {
        match *self {
            Primitive::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                // Into the box frame (rotate by -yaw).
                let rel = origin - center;
                let o = Vector3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z);
                let d = Vector3::new(c * dir.x + s * dir.y, -s * dir.x + c * dir.y, dir.z);
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut near_axis = 0;
                let mut far_axis = 0;
                for k in 0..3 {
                    if d[k].abs() < 1e-12 {
                        if o[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / d[k];
                    let (mut t0, mut t1) = ((-half[k] - o[k]) * inv, (half[k] - o[k]) * inv);
                    if t0 > t1 {
                        std::mem::swap(&mut t0, &mut t1);
                    }
                    if t0 > t_near {
                        t_near = t0;
                        near_axis = k;
                    }
                    if t1 < t_far {
                        t_far = t1;
                        far_axis = k;
                    }
                    if t_near > t_far {
                        return None;
                    }
                }
                let (t, axis) = if t_near > min_distance {
                    (t_near, near_axis)
                } else if t_far > min_distance {
                    (t_far, far_axis)
                } else {
                    return None;
                };
                let local = match axis {
                    0 => Vector3::x(),
                    1 => Vector3::y(),
                    _ => Vector3::z(),
                };
                let normal = Vector3::new(
                    c * local.x - s * local.y,
                    s * local.x + c * local.y,
                    local.z,
                );
                Some(Hit {
                    distance: t,
                    normal,
                })
            }
            Primitive::Cylinder {
                base,
                radius,
                height,
            } => {
                let mut best: Option<Hit> = None;
                let mut consider = |t: f64, normal: Vector3<f64>| {
                    if t > min_distance && best.is_none_or(|b| t < b.distance) {
                        best = Some(Hit {
                            distance: t,
                            normal,
                        });
                    }
                };
                let (ox, oy) = (origin.x - base.x, origin.y - base.y);
                let a = dir.x * dir.x + dir.y * dir.y;
                if a > 1e-12 {
                    let b = ox * dir.x + oy * dir.y;
                    let cc = ox * ox + oy * oy - radius * radius;
                    let disc = b * b - a * cc;
                    if disc >= 0.0 {
                        let sq = disc.sqrt();
                        for t in [(-b - sq) / a, (-b + sq) / a] {
                            let z = origin.z + t * dir.z - base.z;
                            if (0.0..=height).contains(&z) {
                                let n = Vector3::new(ox + t * dir.x, oy + t * dir.y, 0.0) / radius;
                                consider(t, n);
                            }
                        }
                    }
                }
                if dir.z.abs() > 1e-12 {
                    for zc in [base.z, base.z + height] {
                        let t = (zc - origin.z) / dir.z;
                        let (x, y) = (ox + t * dir.x, oy + t * dir.y);
                        if x * x + y * y <= radius * radius {
                            consider(t, Vector3::z());
                        }
                    }
                }
                best
            }
            Primitive::OrientedBox {
                center,
                half,
                rotation,
            } => {
                let local = Primitive::Box {
                    center: Point3::origin(),
                    half,
                    yaw: 0.0,
                };
                in_local_frame(&local, &center, &rotation, origin, dir, min_distance)
            }
            Primitive::OrientedCylinder {
                base,
                axis,
                radius,
                height,
            } => {
                let local = Primitive::Cylinder {
                    base: Point3::origin(),
                    radius,
                    height,
                };
                let rotation = Rotation3::rotation_between(&Vector3::z(), &axis)
                    .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), PI));
                in_local_frame(&local, &base, &rotation, origin, dir, min_distance)
            }
            Primitive::Ellipsoid {
                center,
                radii,
                rotation,
            } => {
                // In the frame where the ellipsoid is the unit sphere the ray keeps its parameter t.
                let o = rotation.inverse_transform_vector(&(origin - center));
                let d = rotation.inverse_transform_vector(dir);
                let (o, d) = (o.component_div(&radii), d.component_div(&radii));
                let a = d.norm_squared();
                let b = o.dot(&d);
                let disc = b * b - a * (o.norm_squared() - 1.0);
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t = [(-b - sq) / a, (-b + sq) / a]
                    .into_iter()
                    .find(|&t| t > min_distance)?;
                let on_sphere = o + t * d;
                let normal = rotation * on_sphere.component_div(&radii);
                Some(Hit {
                    distance: t,
                    normal: normal.normalize(),
                })
            }
            Primitive::Ground { height } => {
                if dir.z.abs() < 1e-12 {
                    return None;
                }
                let t = (height - origin.z) / dir.z;
                (t > min_distance).then_some(Hit {
                    distance: t,
                    normal: Vector3::z(),
                })
            }
        }
    }
}

/// Intersects `local` (given in a frame at `centre` with `world_from_local = rotation`) with a
/// world ray; rotations keep distances, so only the normal goes back to the world.
fn in_local_frame(
    local: &Primitive,
    centre: &Point3<f64>,
    rotation: &Rotation3<f64>,
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    min_distance: f64,
) -> Option<Hit> {
    let o = Point3::from(rotation.inverse_transform_vector(&(origin - centre)));
    let d = rotation.inverse_transform_vector(dir);
    local.intersect(&o, &d, min_distance).map(|hit| Hit {
        distance: hit.distance,
        normal: rotation * hit.normal,
    })
}

/// The nearest hit of a ray among `primitives` (no culling; see [`Scene`] for the fast path).
pub fn cast(
    primitives: &[Primitive],
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    min_distance: f64,
) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    for p in primitives {
        if let Some(hit) = p.intersect(origin, dir, min_distance)
            && best.is_none_or(|b| hit.distance < b.distance)
        {
            best = Some(hit);
        }
    }
    best
}

/// Primitives with bounding spheres, so most ray-primitive tests are a cheap rejection.
#[derive(Debug, Clone)]
pub struct Scene {
    primitives: Vec<Primitive>,
    /// Bounding sphere (centre, radius) of each primitive; `None` for unbounded ones.
    bounds: Vec<Option<(Point3<f64>, f64)>>,
}

impl Scene {
    /// Prepares `primitives` for casting.
    pub fn new(primitives: Vec<Primitive>) -> Self {
        let bounds = primitives
            .iter()
            .map(|p| match *p {
                Primitive::Box { center, half, .. } => Some((center, half.norm())),
                Primitive::Cylinder {
                    base,
                    radius,
                    height,
                } => Some((
                    Point3::new(base.x, base.y, base.z + height / 2.0),
                    radius.hypot(height / 2.0),
                )),
                Primitive::OrientedBox { center, half, .. } => Some((center, half.norm())),
                Primitive::OrientedCylinder {
                    base,
                    axis,
                    radius,
                    height,
                } => Some((base + axis * (height / 2.0), radius.hypot(height / 2.0))),
                Primitive::Ellipsoid { center, radii, .. } => Some((center, radii.max())),
                Primitive::Ground { .. } => None,
            })
            .collect();
        Self { primitives, bounds }
    }

    /// The primitives.
    pub fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    /// The primitives that a ray from `apex` within `half_angle` of the unit `axis` can hit
    /// before `max_distance` (bounding sphere against cone, conservative), as a scene of their
    /// own: one camera frame casts against this smaller set with the same answers.
    pub fn cone_subset(
        &self,
        apex: &Point3<f64>,
        axis: &Vector3<f64>,
        half_angle: f64,
        max_distance: f64,
    ) -> Scene {
        let (primitives, bounds) = self
            .primitives
            .iter()
            .zip(&self.bounds)
            .filter(|(_, bound)| {
                let Some((centre, radius)) = bound else {
                    return true;
                };
                let oc = centre - apex;
                let dist = oc.norm();
                if dist <= *radius {
                    return true;
                }
                if dist - radius > max_distance {
                    return false;
                }
                let angle = (oc.dot(axis) / dist).clamp(-1.0, 1.0).acos();
                angle <= half_angle + (radius / dist).asin()
            })
            .map(|(p, b)| (*p, *b))
            .unzip();
        Scene { primitives, bounds }
    }

    /// The nearest hit with `distance > min_distance` and `< max_distance`; same answer as
    /// [`cast`] whenever that hit is nearer than `max_distance`.
    pub fn cast(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        min_distance: f64,
        max_distance: f64,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut limit = max_distance;
        for (p, bound) in self.primitives.iter().zip(&self.bounds) {
            if let Some((centre, radius)) = bound {
                let oc = centre - origin;
                let along = oc.dot(dir);
                if along + radius < min_distance || along - radius > limit {
                    continue;
                }
                if oc.norm_squared() - along * along > radius * radius {
                    continue;
                }
            }
            if let Some(hit) = p.intersect(origin, dir, min_distance)
                && hit.distance < limit
            {
                limit = hit.distance;
                best = Some(hit);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_and_cylinder_hits_match_analytic_distances() {
        let b = Primitive::Box {
            center: Point3::new(5.0, 0.0, 0.0),
            half: Vector3::new(1.0, 1.0, 1.0),
            yaw: 0.0,
        };
        let hit = b.intersect(&Point3::origin(), &Vector3::x(), 0.0).unwrap();
        assert!((hit.distance - 4.0).abs() < 1e-12);
        assert!((hit.normal.x.abs() - 1.0).abs() < 1e-12);
        // A 45-degree yawed unit cube: the corner is at distance 5 - sqrt(2).
        let rotated = Primitive::Box {
            center: Point3::new(5.0, 0.0, 0.0),
            half: Vector3::new(1.0, 1.0, 1.0),
            yaw: std::f64::consts::FRAC_PI_4,
        };
        let hit = rotated
            .intersect(&Point3::origin(), &Vector3::x(), 0.0)
            .unwrap();
        assert!((hit.distance - (5.0 - 2f64.sqrt())).abs() < 1e-9);
        // From inside, the exit face.
        let inside = b
            .intersect(&Point3::new(5.0, 0.0, 0.0), &Vector3::y(), 0.0)
            .unwrap();
        assert!((inside.distance - 1.0).abs() < 1e-12);
        assert!(
            b.intersect(&Point3::origin(), &-Vector3::x(), 0.0)
                .is_none()
        );
        let c = Primitive::Cylinder {
            base: Point3::new(0.0, 3.0, -1.0),
            radius: 0.5,
            height: 2.0,
        };
        let hit = c.intersect(&Point3::origin(), &Vector3::y(), 0.0).unwrap();
        assert!((hit.distance - 2.5).abs() < 1e-12);
        let down = Vector3::new(0.0, 3.0, -2.0).normalize();
        let top = c
            .intersect(&Point3::new(0.0, 0.0, 3.0), &down, 0.0)
            .unwrap();
        // Hits the top cap z = 1 at distance |(0, 3, -2)|.
        assert!((top.distance - 13f64.sqrt()).abs() < 1e-9);
        let g = Primitive::Ground { height: -1.5 };
        let hit = cast(
            &[b, c, g],
            &Point3::origin(),
            &Vector3::new(0.0, 0.6, -0.8),
            0.0,
        )
        .unwrap();
        assert!((hit.distance - 1.875).abs() < 1e-12);
    }

    #[test]
    fn culled_scene_cast_matches_the_brute_force_cast() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let mut prims = vec![Primitive::Ground { height: -2.0 }];
        for _ in 0..40 {
            let c = Point3::new(
                rng.random_range(-8.0..8.0),
                rng.random_range(-8.0..8.0),
                rng.random_range(-1.0..3.0),
            );
            let size = uniform_vector(&mut rng, 0.1, 2.0);
            prims.push(match rng.random_range(0..5) {
                0 => Primitive::Box {
                    center: c,
                    half: size,
                    yaw: rng.random_range(0.0..6.0),
                },
                1 => Primitive::Cylinder {
                    base: c,
                    radius: size.x / 2.0,
                    height: size.y,
                },
                2 => Primitive::OrientedBox {
                    center: c,
                    half: size,
                    rotation: random_rotation(&mut rng),
                },
                3 => Primitive::OrientedCylinder {
                    base: c,
                    axis: random_rotation(&mut rng) * Vector3::z(),
                    radius: size.x / 2.0,
                    height: size.y,
                },
                _ => Primitive::Ellipsoid {
                    center: c,
                    radii: size / 2.0,
                    rotation: random_rotation(&mut rng),
                },
            });
        }
        let scene = Scene::new(prims.clone());
        for _ in 0..2000 {
            let dir = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let o = Point3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(0.0..1.0),
            );
            let brute = cast(&prims, &o, &dir, 1e-6).filter(|h| h.distance < 50.0);
            let fast = scene.cast(&o, &dir, 1e-6, 50.0);
            assert_eq!(brute.map(|h| h.distance), fast.map(|h| h.distance));
        }
    }

    /// Whether `p` is inside (or on) the solid: the brute-force twin of `intersect`.
    fn contains(prim: &Primitive, p: &Point3<f64>) -> bool {
        match *prim {
            Primitive::Box { center, half, yaw } => {
                let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
                let q = r.inverse_transform_vector(&(p - center));
                (0..3).all(|k| q[k].abs() <= half[k])
            }
            Primitive::OrientedBox {
                center,
                half,
                rotation,
            } => {
                let q = rotation.inverse_transform_vector(&(p - center));
                (0..3).all(|k| q[k].abs() <= half[k])
            }
            Primitive::Cylinder {
                base,
                radius,
                height,
            } => {
                let q = p - base;
                q.x * q.x + q.y * q.y <= radius * radius && (0.0..=height).contains(&q.z)
            }
            Primitive::OrientedCylinder {
                base,
                axis,
                radius,
                height,
            } => {
                let q = p - base;
                let along = q.dot(&axis);
                (0.0..=height).contains(&along) && (q - along * axis).norm() <= radius
            }
            Primitive::Ellipsoid {
                center,
                radii,
                rotation,
            } => {
                let q = rotation.inverse_transform_vector(&(p - center));
                q.component_div(&radii).norm() <= 1.0
            }
            Primitive::Ground { height } => p.z <= height,
        }
    }

    fn uniform_vector(rng: &mut rand::rngs::StdRng, lo: f64, hi: f64) -> Vector3<f64> {
        use rand::RngExt;
        Vector3::new(
            rng.random_range(lo..hi),
            rng.random_range(lo..hi),
            rng.random_range(lo..hi),
        )
    }

    fn random_rotation(rng: &mut rand::rngs::StdRng) -> Rotation3<f64> {
        use rand::RngExt;
        let axis = uniform_vector(rng, -1.0, 1.0);
        Rotation3::from_scaled_axis(axis.normalize() * rng.random_range(0.0..3.1))
    }

    #[test]
    fn new_primitives_match_brute_force_ray_marching() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let step = 1e-3;
        let mut hits = 0;
        for case in 0..300 {
            let center = Point3::from(uniform_vector(&mut rng, -1.0, 1.0));
            let size = uniform_vector(&mut rng, 0.05, 0.8);
            let prim = match case % 3 {
                0 => Primitive::OrientedBox {
                    center,
                    half: size,
                    rotation: random_rotation(&mut rng),
                },
                1 => Primitive::OrientedCylinder {
                    base: center,
                    axis: random_rotation(&mut rng) * Vector3::z(),
                    radius: size.x,
                    height: 2.0 * size.y,
                },
                _ => Primitive::Ellipsoid {
                    center,
                    radii: size,
                    rotation: random_rotation(&mut rng),
                },
            };
            // Rays from outside, half aimed at the centre region (hits), half at random.
            let origin = Point3::new(
                rng.random_range(-4.0..4.0),
                rng.random_range(-4.0..4.0),
                rng.random_range(3.0..4.0),
            );
            let target = if case % 2 == 0 {
                center + 0.3 * size.component_mul(&Vector3::new(0.1, -0.2, 0.1))
            } else {
                Point3::new(
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                )
            };
            let dir = (target - origin).normalize();
            let marched = (1..10_000)
                .map(|k| f64::from(k) * step)
                .find(|&t| contains(&prim, &(origin + t * dir)));
            let analytic = prim.intersect(&origin, &dir, 0.0);
            match (marched, analytic) {
                (Some(t), Some(hit)) => {
                    hits += 1;
                    assert!(
                        hit.distance <= t + 1e-9 && hit.distance > t - step - 1e-9,
                        "case {case}: analytic {} vs marched {t}",
                        hit.distance
                    );
                    // The normal crosses the surface: one side inside, the other outside.
                    let p = origin + hit.distance * dir;
                    let n = hit.normal;
                    assert!((n.norm() - 1.0).abs() < 1e-9);
                    assert_ne!(
                        contains(&prim, &(p + 1e-6 * n)),
                        contains(&prim, &(p - 1e-6 * n)),
                        "case {case}: normal {n:?} at {p:?}"
                    );
                }
                (None, Some(hit)) => {
                    // A graze thinner than one marching step: the exit follows within a step.
                    let exit = prim
                        .intersect(&origin, &dir, hit.distance + 1e-9)
                        .map_or(hit.distance, |h| h.distance);
                    assert!(exit - hit.distance < step, "case {case}: missed chord");
                }
                (Some(t), None) => panic!("case {case}: marching enters at {t}, no analytic hit"),
                (None, None) => {}
            }
        }
        assert!(hits > 100, "only {hits} hits");
    }

    #[test]
    fn cone_subset_casts_like_the_whole_scene_inside_the_cone() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut prims = vec![Primitive::Ground { height: -1.0 }];
        for _ in 0..200 {
            prims.push(Primitive::Ellipsoid {
                center: Point3::new(
                    rng.random_range(-6.0..6.0),
                    rng.random_range(-6.0..6.0),
                    rng.random_range(-1.0..2.0),
                ),
                radii: Vector3::new(
                    rng.random_range(0.05..0.5),
                    rng.random_range(0.05..0.5),
                    rng.random_range(0.05..0.5),
                ),
                rotation: random_rotation(&mut rng),
            });
        }
        let scene = Scene::new(prims);
        let apex = Point3::new(0.2, -0.1, 0.5);
        let axis = Vector3::new(1.0, 0.5, -0.2).normalize();
        let half_angle = 0.65;
        let subset = scene.cone_subset(&apex, &axis, half_angle, 4.0);
        assert!(subset.primitives().len() < scene.primitives().len() / 2);
        let mut hits = 0;
        for _ in 0..3000 {
            let dir = (axis
                + Vector3::new(
                    rng.random_range(-0.7..0.7),
                    rng.random_range(-0.7..0.7),
                    rng.random_range(-0.7..0.7),
                ))
            .normalize();
            if dir.dot(&axis).acos() > half_angle {
                continue;
            }
            let whole = scene.cast(&apex, &dir, 1e-6, 4.0).map(|h| h.distance);
            hits += usize::from(whole.is_some());
            assert_eq!(
                whole,
                subset.cast(&apex, &dir, 1e-6, 4.0).map(|h| h.distance)
            );
        }
        assert!(hits > 500);
    }
}
