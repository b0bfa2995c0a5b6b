//! Finite rotation groups acting on anchor directions: the octahedral group (24 rotations, 6 anchors) with the
//! official E2PN conventions (reference §3.1), and the icosahedral group (60 rotations, 12 anchors).
//!
//! A [`RotationGroup`] stores its rotations in the layout `index = m * a + q`, where `m` is the order of the
//! stabilizer of anchor 0 and `rotations[m * a + q] * anchors[0] = anchors[a]`; so `rotations[0..m]` is the
//! stabilizer H, and `S_a = rotations[m * a]` is the "section" anchor rotation taking anchor 0 to anchor `a`
//! (reference §3.1: `vRs[4a + q] e_z = v_a`). Every table is computed from the geometry by nearest matching.

pub mod e2pn;

use std::f64::consts::PI;
use std::ops::Range;

use nalgebra::{Rotation3, Vector3};

use crate::GeometryError;
use crate::so3;

/// Two rotations (Frobenius norm of the difference) or two anchors (Euclidean distance) closer than this are
/// taken to be the same element when tables are built.
pub const MATCH_TOLERANCE: f64 = 1e-6;

/// A finite rotation group with the anchor directions it permutes, and its Cayley, inverse and anchor-permutation
/// tables.
///
/// The public fields are the group's data; treat them as read-only (the tables are computed from them in
/// [`RotationGroup::new`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RotationGroup {
    /// Unit anchor directions, `[A]`.
    pub anchors: Vec<Vector3<f64>>,
    /// The rotations, `[G]`, with `rotations[m * a + q] * anchors[0] = anchors[a]` (see the module docs).
    pub rotations: Vec<Rotation3<f64>>,
    /// `m`: the order of the stabilizer of anchor 0, so `G = m * A`.
    pub stabilizer_order: usize,
    /// Index of the identity.
    identity: usize,
    /// `[G * G]`, row-major: `cayley[g * G + h]` is the index of `R_g R_h`.
    cayley: Vec<usize>,
    /// `[G]`: index of `R_g^T`.
    inverses: Vec<usize>,
    /// `[G][A]`: `a -> argmin_b |R_g v_a - v_b|` (`trace_idx_ori`).
    anchor_permutations: Vec<Vec<usize>>,
    /// `[G][A]`: the inverse permutations (`trace_idx_rot`).
    inverse_anchor_permutations: Vec<Vec<usize>>,
}

impl RotationGroup {
    /// Validates `rotations` as a finite group permuting `anchors` in the layout of the module docs, and builds its
    /// tables.
    ///
    /// # Errors
    /// [`GeometryError::NotAGroup`] if there are no anchors, an anchor is not a unit vector, two anchors or two
    /// rotations coincide, a rotation is not proper orthogonal, a product falls outside the set, the identity is
    /// missing, a rotation does not permute the anchors, or `rotations.len() != stabilizer_order * anchors.len()`
    /// or `rotations[m * a + q] * anchors[0] != anchors[a]` (all to [`MATCH_TOLERANCE`]).
    pub fn new(
        anchors: Vec<Vector3<f64>>,
        rotations: Vec<Rotation3<f64>>,
        stabilizer_order: usize,
    ) -> Result<Self, GeometryError> {
        let fail = |reason: String| Err(GeometryError::NotAGroup { reason });
        let (num_anchors, num_rotations) = (anchors.len(), rotations.len());
        if num_anchors == 0
            || stabilizer_order == 0
            || num_rotations != stabilizer_order * num_anchors
        {
            return fail(format!(
                "{num_rotations} rotations, {num_anchors} anchors and stabilizer order {stabilizer_order}: need \
                 rotations = stabilizer order * anchors > 0"
            ));
        }
        for (a, v) in anchors.iter().enumerate() {
            if !v.iter().all(|x| x.is_finite()) || (v.norm() - 1.0).abs() > MATCH_TOLERANCE {
                return fail(format!("anchor {a} = {v:?} is not a unit vector"));
            }
        }
        for (g, r) in rotations.iter().enumerate() {
            let m = r.matrix();
            let orthogonality = (m.transpose() * m - nalgebra::Matrix3::identity()).amax();
            if !m.iter().all(|x| x.is_finite())
                || orthogonality > MATCH_TOLERANCE
                || m.determinant() <= 0.0
            {
                return fail(format!("rotation {g} is not a proper rotation matrix"));
            }
        }
        for i in 0..num_anchors {
            if let Some(j) =
                (i + 1..num_anchors).find(|&j| (anchors[i] - anchors[j]).norm() < MATCH_TOLERANCE)
            {
                return fail(format!("anchors {i} and {j} coincide"));
            }
        }
        for i in 0..num_rotations {
            if let Some(j) = (i + 1..num_rotations)
                .find(|&j| rotation_distance(&rotations[i], &rotations[j]) < MATCH_TOLERANCE)
            {
                return fail(format!("rotations {i} and {j} coincide"));
            }
        }

        let mut cayley = Vec::with_capacity(num_rotations * num_rotations);
        for g in 0..num_rotations {
            for h in 0..num_rotations {
                match find_rotation_in(&rotations, &(rotations[g] * rotations[h]), MATCH_TOLERANCE)
                {
                    Some(gh) => cayley.push(gh),
                    None => {
                        return fail(format!(
                            "the product of rotations {g} and {h} is not in the set"
                        ));
                    }
                }
            }
        }
        let Some(identity) = find_rotation_in(&rotations, &Rotation3::identity(), MATCH_TOLERANCE)
        else {
            return fail("the identity is missing".to_string());
        };
        let mut inverses = Vec::with_capacity(num_rotations);
        for (g, r) in rotations.iter().enumerate() {
            match find_rotation_in(&rotations, &r.inverse(), MATCH_TOLERANCE) {
                Some(inv) => inverses.push(inv),
                None => return fail(format!("the inverse of rotation {g} is not in the set")),
            }
        }

        let mut anchor_permutations = Vec::with_capacity(num_rotations);
        let mut inverse_anchor_permutations = Vec::with_capacity(num_rotations);
        for (g, r) in rotations.iter().enumerate() {
            let mut perm = Vec::with_capacity(num_anchors);
            for v in &anchors {
                let (b, dist) = nearest(&anchors, &(r * v));
                if dist > MATCH_TOLERANCE {
                    return fail(format!(
                        "rotation {g} maps an anchor {dist:e} away from every anchor"
                    ));
                }
                perm.push(b);
            }
            let mut inverse = vec![usize::MAX; num_anchors];
            for (a, &b) in perm.iter().enumerate() {
                inverse[b] = a;
            }
            if inverse.contains(&usize::MAX) {
                return fail(format!(
                    "rotation {g} does not permute the anchors bijectively"
                ));
            }
            anchor_permutations.push(perm);
            inverse_anchor_permutations.push(inverse);
        }
        for (g, perm) in anchor_permutations.iter().enumerate() {
            if perm[0] != g / stabilizer_order {
                return fail(format!(
                    "layout: rotation {g} maps anchor 0 to anchor {}, expected {} (index = m * anchor + q)",
                    perm[0],
                    g / stabilizer_order
                ));
            }
        }
        Ok(Self {
            anchors,
            rotations,
            stabilizer_order,
            identity,
            cayley,
            inverses,
            anchor_permutations,
            inverse_anchor_permutations,
        })
    }

    /// `G`: the number of rotations.
    pub fn num_rotations(&self) -> usize {
        self.rotations.len()
    }

    /// `A`: the number of anchors.
    pub fn num_anchors(&self) -> usize {
        self.anchors.len()
    }

    /// Index of the identity rotation (0 for [`octahedral`] and [`icosahedral`]).
    pub fn identity(&self) -> usize {
        self.identity
    }

    /// Index of `R_g R_h` (Cayley table).
    ///
    /// # Panics
    /// If `g` or `h` is not below [`Self::num_rotations`].
    pub fn compose(&self, g: usize, h: usize) -> usize {
        assert!(
            g < self.num_rotations() && h < self.num_rotations(),
            "rotation index out of range"
        );
        self.cayley[g * self.num_rotations() + h]
    }

    /// Index of `R_g^-1 = R_g^T`.
    ///
    /// # Panics
    /// If `g` is not below [`Self::num_rotations`].
    pub fn inverse(&self, g: usize) -> usize {
        self.inverses[g]
    }

    /// The anchor permutation of rotation `g`: entry `a` is `argmin_b |R_g v_a - v_b|` (reference `trace_idx_ori[g]`).
    ///
    /// # Shapes
    /// Returns `[A]`.
    ///
    /// # Panics
    /// If `g` is not below [`Self::num_rotations`].
    pub fn anchor_permutation(&self, g: usize) -> &[usize] {
        &self.anchor_permutations[g]
    }

    /// The inverse of [`Self::anchor_permutation`]: entry `b` is the `a` with `R_g v_a = v_b` (reference
    /// `trace_idx_rot[g]`).
    ///
    /// # Shapes
    /// Returns `[A]`.
    ///
    /// # Panics
    /// If `g` is not below [`Self::num_rotations`].
    pub fn inverse_anchor_permutation(&self, g: usize) -> &[usize] {
        &self.inverse_anchor_permutations[g]
    }

    /// Index of the section rotation `S_a = rotations[m * a]`, which maps anchor 0 to anchor `a`.
    ///
    /// # Panics
    /// If `a` is not below [`Self::num_anchors`].
    pub fn section(&self, a: usize) -> usize {
        assert!(a < self.num_anchors(), "anchor index out of range");
        self.stabilizer_order * a
    }

    /// The indices `0..m` of the stabilizer H of anchor 0.
    pub fn stabilizer(&self) -> Range<usize> {
        0..self.stabilizer_order
    }

    /// Index of the group rotation within Frobenius distance `tol` of `r`, if any.
    pub fn find_rotation(&self, r: &Rotation3<f64>, tol: f64) -> Option<usize> {
        find_rotation_in(&self.rotations, r, tol)
    }
}

fn rotation_distance(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    (a.matrix() - b.matrix()).norm()
}

fn find_rotation_in(rotations: &[Rotation3<f64>], r: &Rotation3<f64>, tol: f64) -> Option<usize> {
    let (best, dist) = rotations
        .iter()
        .enumerate()
        .map(|(i, x)| (i, rotation_distance(x, r)))
        .fold((usize::MAX, f64::INFINITY), |acc, x| {
            if x.1 < acc.1 { x } else { acc }
        });
    (dist <= tol).then_some(best)
}

/// Index of (first) nearest point to `p` and its distance.
fn nearest(points: &[Vector3<f64>], p: &Vector3<f64>) -> (usize, f64) {
    points
        .iter()
        .enumerate()
        .map(|(i, x)| (i, (x - p).norm()))
        .fold((usize::MAX, f64::INFINITY), |acc, x| {
            if x.1 < acc.1 { x } else { acc }
        })
}

/// The octahedral group with the official E2PN/SE3ET conventions (reference §3.1, `octahedral_tables.txt`).
///
/// - anchors: the vertices `v0 = (0,0,1), v1 = (1,0,0), v2 = (0,1,0), v3 = (-1,0,0), v4 = (0,-1,0), v5 = (0,0,-1)`;
/// - rotations: `vRs[4a + q] = Rz(alpha_a) Ry(beta_a) Rz(q pi/2)` with `cos beta = v_z`, `sin beta = sqrt(1 - v_z^2)`,
///   `(cos alpha, sin alpha) = (v_x, v_y) / sin beta`, or `(sign cos beta, 0)` where `sin beta = 0`
///   (`get_so3_from_anchors_np_zyz`); entries snapped to exactly -1, 0 or 1.
/// - stabilizer: `rotations[0..4] = Rz(0, 90, 180, 270 deg)` (C4).
pub fn octahedral() -> RotationGroup {
    let anchors = octahedron_vertices();
    let mut rotations = Vec::with_capacity(24);
    for v in &anchors {
        let cos_beta = v.z;
        let sin_beta = (1.0 - v.z * v.z).max(0.0).sqrt();
        let (cos_alpha, sin_alpha) = if sin_beta == 0.0 {
            (cos_beta.signum(), 0.0)
        } else {
            (v.x / sin_beta, v.y / sin_beta)
        };
        let rz_alpha = rz(cos_alpha, sin_alpha);
        let ry_beta = nalgebra::Matrix3::new(
            cos_beta, 0.0, sin_beta, 0.0, 1.0, 0.0, -sin_beta, 0.0, cos_beta,
        );
        for q in 0..4 {
            let gamma = f64::from(q) * PI / 2.0;
            let m = rz_alpha * ry_beta * rz(gamma.cos(), gamma.sin());
            let snapped = m.map(f64::round);
            assert!(
                (m - snapped).amax() < 1e-12,
                "octahedral rotations are signed permutations"
            );
            rotations.push(Rotation3::from_matrix_unchecked(snapped));
        }
    }
    RotationGroup::new(anchors, rotations, 4).unwrap_or_else(|e| {
        unreachable!("the octahedral rotations form a group by construction: {e}")
    })
}

/// The six octahedron vertices in the official order (reference §3.1, `octahedron_trimesh_to_vertices`).
pub fn octahedron_vertices() -> Vec<Vector3<f64>> {
    vec![
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::new(0.0, 1.0, 0.0),
        Vector3::new(-1.0, 0.0, 0.0),
        Vector3::new(0.0, -1.0, 0.0),
        Vector3::new(0.0, 0.0, -1.0),
    ]
}

fn rz(c: f64, s: f64) -> nalgebra::Matrix3<f64> {
    nalgebra::Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// The twelve unit icosahedron vertices: the cyclic permutations of `(0, ±1, ±phi)` normalised, in the order
/// `(0, s1, s2 phi), (s1, s2 phi, 0), (s2 phi, 0, s1)` for each pattern, signs `(+,+), (+,-), (-,+), (-,-)`.
pub fn icosahedron_vertices() -> Vec<Vector3<f64>> {
    let phi = (1.0 + 5f64.sqrt()) / 2.0;
    let mut vertices = Vec::with_capacity(12);
    for pattern in 0..3 {
        for (s1, s2) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            let v: Vector3<f64> = match pattern {
                0 => Vector3::new(0.0, s1, s2 * phi),
                1 => Vector3::new(s1, s2 * phi, 0.0),
                _ => Vector3::new(s2 * phi, 0.0, s1),
            };
            vertices.push(v.normalize());
        }
    }
    vertices
}

/// The icosahedral group: 60 rotations permuting the 12 [`icosahedron_vertices`] (E2PN's A = 12 anchors).
///
/// Layout `index = 5a + q`: `rotations[5a + q] = S_a H_q`, with `H_q` the rotation by `2 pi q / 5` about anchor 0
/// and `S_a` the group rotation taking anchor 0 to anchor `a` with the smallest angle (ties broken by the
/// lexicographically smallest anchor permutation). The 60 elements are found from the geometry as the maps of one
/// directed edge (anchor 0, its lowest-index neighbour) onto every directed edge. This convention is this crate's
/// own: the reference computes but never uses icosahedral tables (reference §3.1).
pub fn icosahedral() -> RotationGroup {
    let anchors = icosahedron_vertices();
    let edge_dot = anchors[1..]
        .iter()
        .map(|v| v.dot(&anchors[0]))
        .fold(f64::NEG_INFINITY, f64::max);
    let adjacent =
        |a: usize, b: usize| a != b && (anchors[a].dot(&anchors[b]) - edge_dot).abs() < 1e-9;
    let frame = |u: &Vector3<f64>, w: &Vector3<f64>| {
        let w_perp = (w - u * u.dot(w)).normalize();
        nalgebra::Matrix3::from_columns(&[*u, w_perp, u.cross(&w_perp)])
    };
    let n0 = (1..12)
        .find(|&b| adjacent(0, b))
        .unwrap_or_else(|| unreachable!("every vertex has 5 neighbours"));
    let base = frame(&anchors[0], &anchors[n0]);
    let mut elements = Vec::with_capacity(60);
    for a in 0..12 {
        for b in (0..12).filter(|&b| adjacent(a, b)) {
            let m = frame(&anchors[a], &anchors[b]) * base.transpose();
            elements.push(Rotation3::from_matrix_unchecked(m));
        }
    }
    let permutation = |r: &Rotation3<f64>| -> Vec<usize> {
        anchors
            .iter()
            .map(|v| nearest(&anchors, &(r * v)).0)
            .collect()
    };
    let mut rotations = Vec::with_capacity(60);
    for a in 0..12 {
        let mut candidates: Vec<(i64, Vec<usize>, Rotation3<f64>)> = elements
            .iter()
            .filter(|r| (*r * anchors[0] - anchors[a]).norm() < MATCH_TOLERANCE)
            .map(|r| {
                (
                    (so3::log(r).norm() * 1e6).round() as i64,
                    permutation(r),
                    *r,
                )
            })
            .collect();
        candidates.sort_by(|x, y| (x.0, &x.1).cmp(&(y.0, &y.1)));
        // Anchor 0's section is the identity; writing it exactly keeps rotations[0] exactly I.
        let section = if a == 0 {
            Rotation3::identity()
        } else {
            candidates[0].2
        };
        for q in 0..5 {
            let h = so3::axis_angle(&anchors[0], 2.0 * PI * f64::from(q) / 5.0);
            rotations.push(section * h);
        }
    }
    RotationGroup::new(anchors, rotations, 5).unwrap_or_else(|e| {
        unreachable!("the icosahedral rotations form a group by construction: {e}")
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3::random_rotation_from_seed;

    fn check_group_axioms(group: &RotationGroup) {
        let n = group.num_rotations();
        let e = group.identity();
        assert_eq!(e, 0);
        assert!(rotation_distance(&group.rotations[e], &Rotation3::identity()) < 1e-12);
        for g in 0..n {
            assert_eq!(group.compose(e, g), g);
            assert_eq!(group.compose(g, e), g);
            assert_eq!(group.compose(g, group.inverse(g)), e);
            assert_eq!(group.compose(group.inverse(g), g), e);
            // Every Cayley row and column is a permutation (Latin square).
            let mut row: Vec<usize> = (0..n).map(|h| group.compose(g, h)).collect();
            let mut col: Vec<usize> = (0..n).map(|h| group.compose(h, g)).collect();
            row.sort_unstable();
            col.sort_unstable();
            assert_eq!(row, (0..n).collect::<Vec<_>>());
            assert_eq!(col, (0..n).collect::<Vec<_>>());
            for h in 0..n {
                // The table agrees with the matrix product (second answer: direct multiplication).
                let product = group.rotations[g] * group.rotations[h];
                assert!(rotation_distance(&product, &group.rotations[group.compose(g, h)]) < 1e-9);
                for k in 0..n {
                    assert_eq!(
                        group.compose(group.compose(g, h), k),
                        group.compose(g, group.compose(h, k))
                    );
                }
            }
        }
    }

    fn check_anchor_permutations(group: &RotationGroup) {
        let (n, a_count) = (group.num_rotations(), group.num_anchors());
        for g in 0..n {
            let perm = group.anchor_permutation(g);
            let inv = group.inverse_anchor_permutation(g);
            let mut sorted = perm.to_vec();
            sorted.sort_unstable();
            assert_eq!(
                sorted,
                (0..a_count).collect::<Vec<_>>(),
                "rotation {g} permutes the anchors bijectively"
            );
            for a in 0..a_count {
                // Brute force second answer: R_g v_a is v_perm[a] itself.
                assert!(
                    (group.rotations[g] * group.anchors[a] - group.anchors[perm[a]]).norm() < 1e-9
                );
                assert_eq!(inv[perm[a]], a);
            }
            assert_eq!(inv, group.anchor_permutation(group.inverse(g)));
            for h in 0..n {
                let gh = group.anchor_permutation(group.compose(g, h));
                let composed: Vec<usize> = group
                    .anchor_permutation(h)
                    .iter()
                    .map(|&b| perm[b])
                    .collect();
                assert_eq!(
                    gh,
                    composed.as_slice(),
                    "perm(gh) = perm(g) o perm(h) for g = {g}, h = {h}"
                );
            }
        }
        // Layout: rotations[m a + q] takes anchor 0 to anchor a; the stabilizer fixes anchor 0.
        for g in 0..n {
            assert_eq!(group.anchor_permutation(g)[0], g / group.stabilizer_order);
        }
        for a in 0..a_count {
            assert_eq!(group.anchor_permutation(group.section(a))[0], a);
        }
        for h in group.stabilizer() {
            assert_eq!(group.anchor_permutation(h)[0], 0);
        }
    }

    #[test]
    fn octahedral_group_satisfies_the_group_axioms() {
        let group = octahedral();
        assert_eq!(
            (
                group.num_rotations(),
                group.num_anchors(),
                group.stabilizer_order
            ),
            (24, 6, 4)
        );
        check_group_axioms(&group);
        check_anchor_permutations(&group);
    }

    #[test]
    fn octahedral_rotations_are_exact_signed_permutation_matrices() {
        let group = octahedral();
        for r in &group.rotations {
            let m = r.matrix();
            for i in 0..3 {
                let row_nonzero: Vec<f64> =
                    (0..3).map(|j| m[(i, j)]).filter(|x| *x != 0.0).collect();
                let col_nonzero: Vec<f64> =
                    (0..3).map(|j| m[(j, i)]).filter(|x| *x != 0.0).collect();
                assert_eq!(row_nonzero.len(), 1);
                assert_eq!(col_nonzero.len(), 1);
                assert!(row_nonzero[0] == 1.0 || row_nonzero[0] == -1.0);
            }
            assert_eq!(m.determinant(), 1.0);
        }
        // All 24 rotations of the cube are here: 48 signed permutations, half with det +1.
        let mut distinct: Vec<Vec<i64>> = group
            .rotations
            .iter()
            .map(|r| r.matrix().iter().map(|x| *x as i64).collect())
            .collect();
        distinct.sort();
        distinct.dedup();
        assert_eq!(distinct.len(), 24);
    }

    #[test]
    fn octahedral_identity_is_exact() {
        assert_eq!(octahedral().rotations[0], Rotation3::identity());
    }

    #[test]
    fn octahedral_stabilizer_is_c4_about_z_in_quarter_turn_order() {
        let group = octahedral();
        for q in group.stabilizer() {
            let rz = so3::axis_angle(&Vector3::z(), q as f64 * PI / 2.0);
            assert!(rotation_distance(&group.rotations[q], &rz) < 1e-12);
        }
    }

    #[test]
    fn icosahedral_group_satisfies_the_group_axioms() {
        let group = icosahedral();
        assert_eq!(
            (
                group.num_rotations(),
                group.num_anchors(),
                group.stabilizer_order
            ),
            (60, 12, 5)
        );
        check_group_axioms(&group);
        check_anchor_permutations(&group);
        // Every vertex has exactly 5 nearest neighbours at the edge angle (the anchors form an icosahedron).
        for v in &group.anchors {
            let close = group
                .anchors
                .iter()
                .filter(|w| (v.dot(w) - 1.0 / 5f64.sqrt()).abs() < 1e-12)
                .count();
            assert_eq!(close, 5);
        }
        // Class equation of A5 by rotation angle: 1 identity, 15 half turns, 20 third turns, 24 fifth turns.
        let mut by_angle = std::collections::BTreeMap::new();
        for r in &group.rotations {
            *by_angle
                .entry((so3::log(r).norm().to_degrees() * 1e3).round() as i64)
                .or_insert(0) += 1;
        }
        assert_eq!(
            by_angle.into_iter().collect::<Vec<_>>(),
            vec![
                (0, 1),
                (72_000, 12),
                (120_000, 20),
                (144_000, 12),
                (180_000, 15)
            ]
        );
    }

    #[test]
    fn find_rotation_locates_members_and_rejects_others() {
        let group = octahedral();
        for (g, r) in group.rotations.iter().enumerate() {
            assert_eq!(group.find_rotation(r, 1e-9), Some(g));
        }
        assert_eq!(
            group.find_rotation(&random_rotation_from_seed(1), 1e-3),
            None
        );
    }

    #[test]
    fn new_rejects_sets_that_are_not_groups() {
        let group = octahedral();
        let not_group = |anchors: Vec<Vector3<f64>>, rotations: Vec<Rotation3<f64>>, m: usize| {
            matches!(
                RotationGroup::new(anchors, rotations, m),
                Err(GeometryError::NotAGroup { .. })
            )
        };
        // Missing elements: not closed (and the layout count is off).
        assert!(not_group(
            group.anchors.clone(),
            group.rotations[..20].to_vec(),
            4
        ));
        // A foreign rotation in place of a member: products fall outside.
        let mut foreign = group.rotations.clone();
        foreign[5] = random_rotation_from_seed(3);
        assert!(not_group(group.anchors.clone(), foreign, 4));
        // Reordered so that rotations[4a + q] no longer maps anchor 0 to anchor a.
        let mut swapped = group.rotations.clone();
        swapped.swap(1, 4);
        assert!(not_group(group.anchors.clone(), swapped, 4));
        // Anchors not permuted (one moved off the octahedron).
        let mut anchors = group.anchors.clone();
        anchors[2] = Vector3::new(1.0, 1.0, 0.0).normalize();
        assert!(not_group(anchors, group.rotations.clone(), 4));
        assert!(not_group(Vec::new(), Vec::new(), 1));
        // The trivial group on one anchor is a group.
        assert!(RotationGroup::new(vec![Vector3::z()], vec![Rotation3::identity()], 1).is_ok());
    }
}
