//! Scene primitives and ray casting against them (f64, analytic intersections).

use nalgebra::{Point3, Vector3};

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
                Primitive::Ground { .. } => None,
            })
            .collect();
        Self { primitives, bounds }
    }

    /// The primitives.
    pub fn primitives(&self) -> &[Primitive] {
        &self.primitives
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
            prims.push(if rng.random::<bool>() {
                Primitive::Box {
                    center: c,
                    half: Vector3::new(
                        rng.random_range(0.1..2.0),
                        rng.random_range(0.1..2.0),
                        rng.random_range(0.1..2.0),
                    ),
                    yaw: rng.random_range(0.0..6.0),
                }
            } else {
                Primitive::Cylinder {
                    base: c,
                    radius: rng.random_range(0.05..1.0),
                    height: rng.random_range(0.1..3.0),
                }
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
}
