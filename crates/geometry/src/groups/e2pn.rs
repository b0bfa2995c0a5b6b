//! The E2PN index tables of the official SE3ET backbone for the octahedral group with C4 quotient (A = 6 anchors,
//! 24 rotations; reference §3.2-3.4, numeric dump `octahedral_tables.txt`).
//!
//! Notation: `kappa_k` are the 15 kernel directions, `v_a` the 6 anchors (octahedron vertices), `S_r` the section
//! rotation of anchor `r` (`vRs[4r]`, gamma = 0), `H = C4 = {Rz(q 90 deg)}` the stabilizer of `v_0 = e_z`.
//!
//! Two weight tyings use these tables (`Wg[k, a, r]` is the weight applied to kernel point `k`, input anchor `a`,
//! output anchor `r`):
//! - official, as in checkpoints (only approximately equivariant, reference §3.4):
//!   `Wg[k, a, r] = W[kidx_rot[k][r], ridx_rot[a][r]]` with `W: [K_real = 6][A = 6]`;
//! - exactly equivariant (joint C4 steerability `W(h k, h a) = W(k, a)`):
//!   `Wg[k, a, r] = W_joint[joint_orbit[section_inverse_kernel[r][k]][section_inverse_anchor[r][a]]]` with
//!   `W_joint: [num_joint_orbits = 27]`.

use nalgebra::Vector3;

use super::{RotationGroup, nearest, octahedral};

/// The octahedron's faces as vertex triples, in the official order (reference §3.1).
const FACES: [[usize; 3]; 8] = [
    [0, 1, 2],
    [0, 2, 3],
    [0, 3, 4],
    [0, 4, 1],
    [5, 1, 2],
    [5, 2, 3],
    [5, 3, 4],
    [5, 4, 1],
];

/// Kernel points sit at this fraction of the convolution radius (reference §3.2).
pub const KERNEL_RADIUS_FRACTION: f64 = 0.7;

/// Number of kernel points `K`: 6 vertices, 8 face normals, the centre.
pub const NUM_KERNEL_POINTS: usize = 15;

/// Number of anchors `A` of the octahedral quotient.
pub const NUM_ANCHORS: usize = 6;

/// Every index table of the official E2PN octahedral convolution, computed from the geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct OctahedralE2pnTables {
    /// The octahedral group ([`octahedral`]): anchors, 24 rotations, Cayley table, `trace_idx_ori`.
    pub group: RotationGroup,
    /// `[8]` unit outward face normals, in the official face order (they fix kernel indices 6-13).
    pub face_normals: Vec<Vector3<f64>>,
    /// `[K = 15]` kernel directions: the 6 vertices, the 8 unit face normals, the centre (zero).
    pub kernel_directions: Vec<Vector3<f64>>,
    /// `[K]` C4 orbit of each kernel point (`id_to_real`), ids numbered by first occurrence.
    pub kernel_orbit: Vec<usize>,
    /// `K_real`: the number of C4 kernel-point orbits (6).
    pub num_kernel_orbits: usize,
    /// `[K][R]`: `kidx_rot[k][r] = kernel_orbit[index of S_r^-1 kappa_k]` (the official buffer `[k, ., r]`).
    pub kidx_rot: Vec<[usize; NUM_ANCHORS]>,
    /// `[A][R]`: `ridx_rot[a][r] = b` with `S_r v_b = v_a` (the official buffer `[., a, r]`).
    pub ridx_rot: Vec<[usize; NUM_ANCHORS]>,
    /// `[G][K]`: index of `R_g kappa_k` among the kernel points.
    pub kernel_permutation: Vec<[usize; NUM_KERNEL_POINTS]>,
    /// `[K][A]`: orbit id of the pair `(k, a)` under `h (k, a) = (h k, h a)`, h in C4; ids by first occurrence in
    /// row-major `(k, a)` order.
    pub joint_orbit: Vec<[usize; NUM_ANCHORS]>,
    /// Number of joint `(k, a)` orbits: 27 (Burnside: (90 + 6 + 6 + 6) / 4).
    pub num_joint_orbits: usize,
    /// `[R][K]`: index of `S_r^-1 kappa_k`.
    pub section_inverse_kernel: Vec<[usize; NUM_KERNEL_POINTS]>,
    /// `[R][A]`: `S_r^-1 (a)`, the anchor `b` with `S_r v_b = v_a` (`ridx_rot` transposed).
    pub section_inverse_anchor: Vec<[usize; NUM_ANCHORS]>,
}

impl Default for OctahedralE2pnTables {
    fn default() -> Self {
        Self::new()
    }
}

impl OctahedralE2pnTables {
    /// Builds every table from the octahedral geometry by nearest matching (as the official code does).
    pub fn new() -> Self {
        let group = octahedral();
        let face_normals: Vec<Vector3<f64>> = FACES
            .iter()
            .map(|f| (group.anchors[f[0]] + group.anchors[f[1]] + group.anchors[f[2]]).normalize())
            .collect();
        let mut kernel_directions = group.anchors.clone();
        kernel_directions.extend(face_normals.iter().copied());
        kernel_directions.push(Vector3::zeros());

        let kernel_permutation: Vec<[usize; NUM_KERNEL_POINTS]> = group
            .rotations
            .iter()
            .map(|r| {
                let mut perm = [0; NUM_KERNEL_POINTS];
                for (k, kappa) in kernel_directions.iter().enumerate() {
                    let (j, dist) = nearest(&kernel_directions, &(r * kappa));
                    assert!(
                        dist < 1e-9,
                        "octahedral rotations permute the kernel points"
                    );
                    perm[k] = j;
                }
                perm
            })
            .collect();

        let (kernel_orbit, num_kernel_orbits) =
            orbits_by_first_occurrence(NUM_KERNEL_POINTS, |k| {
                group
                    .stabilizer()
                    .map(|h| kernel_permutation[h][k])
                    .collect()
            });
        let (joint_flat, num_joint_orbits) =
            orbits_by_first_occurrence(NUM_KERNEL_POINTS * NUM_ANCHORS, |i| {
                let (k, a) = (i / NUM_ANCHORS, i % NUM_ANCHORS);
                group
                    .stabilizer()
                    .map(|h| {
                        kernel_permutation[h][k] * NUM_ANCHORS + group.anchor_permutation(h)[a]
                    })
                    .collect()
            });
        let joint_orbit = (0..NUM_KERNEL_POINTS)
            .map(|k| std::array::from_fn(|a| joint_flat[k * NUM_ANCHORS + a]))
            .collect();

        let section_inverse_kernel: Vec<[usize; NUM_KERNEL_POINTS]> = (0..NUM_ANCHORS)
            .map(|r| kernel_permutation[group.inverse(group.section(r))])
            .collect();
        let section_inverse_anchor: Vec<[usize; NUM_ANCHORS]> = (0..NUM_ANCHORS)
            .map(|r| {
                let perm = group.anchor_permutation(group.inverse(group.section(r)));
                std::array::from_fn(|a| perm[a])
            })
            .collect();
        let kidx_rot = (0..NUM_KERNEL_POINTS)
            .map(|k| std::array::from_fn(|r| kernel_orbit[section_inverse_kernel[r][k]]))
            .collect();
        let ridx_rot = (0..NUM_ANCHORS)
            .map(|a| std::array::from_fn(|r| section_inverse_anchor[r][a]))
            .collect();

        Self {
            group,
            face_normals,
            kernel_directions,
            kernel_orbit,
            num_kernel_orbits,
            kidx_rot,
            ridx_rot,
            kernel_permutation,
            joint_orbit,
            num_joint_orbits,
            section_inverse_kernel,
            section_inverse_anchor,
        }
    }

    /// The kernel points of a block with convolution radius `radius`: `0.7 * radius * kernel_directions`.
    ///
    /// # Shapes
    /// Returns `[K = 15]`.
    pub fn kernel_points(&self, radius: f64) -> Vec<Vector3<f64>> {
        self.kernel_directions
            .iter()
            .map(|d| d * (KERNEL_RADIUS_FRACTION * radius))
            .collect()
    }

    /// The permutation of kernel points by rotation `g`: entry `k` is the index of `R_g kappa_k`.
    ///
    /// # Shapes
    /// Returns `[K = 15]`.
    ///
    /// # Panics
    /// If `g >= 24`.
    pub fn kernel_point_permutation(&self, g: usize) -> &[usize] {
        &self.kernel_permutation[g]
    }

    /// The official `trace_idx_ori` table: row `g` is the anchor permutation `a -> R_g(a)`.
    ///
    /// # Shapes
    /// Returns `[G = 24][A = 6]`.
    pub fn trace_idx_ori(&self) -> Vec<[usize; NUM_ANCHORS]> {
        (0..self.group.num_rotations())
            .map(|g| {
                let p = self.group.anchor_permutation(g);
                std::array::from_fn(|a| p[a])
            })
            .collect()
    }

    /// The official `trace_idx_rot` table: row `g` is the inverse of `trace_idx_ori[g]`.
    ///
    /// # Shapes
    /// Returns `[G = 24][A = 6]`.
    pub fn trace_idx_rot(&self) -> Vec<[usize; NUM_ANCHORS]> {
        (0..self.group.num_rotations())
            .map(|g| {
                let p = self.group.inverse_anchor_permutation(g);
                std::array::from_fn(|a| p[a])
            })
            .collect()
    }
}

/// Orbit ids of `0..n` under the images given by `images(i)` (which must include `i`'s images under every group
/// element), numbered by first occurrence; returns the ids and the orbit count.
fn orbits_by_first_occurrence(
    n: usize,
    images: impl Fn(usize) -> Vec<usize>,
) -> (Vec<usize>, usize) {
    let mut orbit = vec![usize::MAX; n];
    let mut count = 0;
    for i in 0..n {
        if orbit[i] == usize::MAX {
            for j in images(i) {
                orbit[j] = count;
            }
            count += 1;
        }
    }
    (orbit, count)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tied weight index of `(k, a, r)` under the exactly equivariant scheme.
    fn joint_index(t: &OctahedralE2pnTables, k: usize, a: usize, r: usize) -> usize {
        t.joint_orbit[t.section_inverse_kernel[r][k]][t.section_inverse_anchor[r][a]]
    }

    #[test]
    fn kernel_points_are_vertices_face_normals_and_centre_at_seven_tenths_radius() {
        let t = OctahedralE2pnTables::new();
        let points = t.kernel_points(2.0);
        assert_eq!(points.len(), NUM_KERNEL_POINTS);
        for p in &points[..14] {
            assert!((p.norm() - 1.4).abs() < 1e-12);
        }
        assert_eq!(points[14], Vector3::zeros());
        for (n, p) in t.face_normals.iter().zip(&points[6..14]) {
            // (+-1, +-1, +-1) / sqrt 3, with the sign pattern of the face's vertex sum.
            assert!((n.abs() - Vector3::repeat(1.0 / 3f64.sqrt())).amax() < 1e-15);
            assert!((p - n * 1.4).amax() < 1e-15);
        }
    }

    #[test]
    fn kernel_orbits_match_the_reference_id_to_real() {
        // Reference §3.3: {0}->0, {1,2,3,4}->1, {5}->2, {6,7,8,9}->3, {10,11,12,13}->4, {14}->5.
        let t = OctahedralE2pnTables::new();
        assert_eq!(
            t.kernel_orbit,
            vec![0, 1, 1, 1, 1, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5]
        );
        assert_eq!(t.num_kernel_orbits, 6);
    }

    #[test]
    fn kernel_point_permutations_are_bijective_homomorphic_and_geometric() {
        let t = OctahedralE2pnTables::new();
        let g_count = t.group.num_rotations();
        for g in 0..g_count {
            let perm = t.kernel_point_permutation(g);
            let mut sorted = perm.to_vec();
            sorted.sort_unstable();
            assert_eq!(sorted, (0..NUM_KERNEL_POINTS).collect::<Vec<_>>());
            for (kappa, &j) in t.kernel_directions.iter().zip(perm) {
                assert!((t.group.rotations[g] * kappa - t.kernel_directions[j]).norm() < 1e-12);
            }
            // On the six vertices the kernel permutation is the anchor permutation.
            assert_eq!(&perm[..6], t.group.anchor_permutation(g));
            for h in 0..g_count {
                let gh = t.kernel_point_permutation(t.group.compose(g, h));
                for k in 0..NUM_KERNEL_POINTS {
                    assert_eq!(gh[k], perm[t.kernel_point_permutation(h)[k]]);
                }
            }
        }
    }

    #[test]
    fn joint_orbits_count_matches_burnside_and_are_c4_invariant() {
        let t = OctahedralE2pnTables::new();
        // Burnside second answer: the number of orbits is the mean number of fixed (k, a) pairs over C4.
        let fixed: usize = t
            .group
            .stabilizer()
            .map(|h| {
                let kp = t.kernel_point_permutation(h);
                let ap = t.group.anchor_permutation(h);
                (0..NUM_KERNEL_POINTS).filter(|&k| kp[k] == k).count()
                    * (0..NUM_ANCHORS).filter(|&a| ap[a] == a).count()
            })
            .sum();
        assert_eq!(fixed % 4, 0);
        assert_eq!(t.num_joint_orbits, fixed / 4);
        assert_eq!(t.num_joint_orbits, 27);
        let mut seen = vec![false; t.num_joint_orbits];
        for k in 0..NUM_KERNEL_POINTS {
            for a in 0..NUM_ANCHORS {
                let id = t.joint_orbit[k][a];
                seen[id] = true;
                for h in t.group.stabilizer() {
                    let (hk, ha) = (
                        t.kernel_point_permutation(h)[k],
                        t.group.anchor_permutation(h)[a],
                    );
                    assert_eq!(t.joint_orbit[hk][ha], id);
                }
            }
        }
        assert!(seen.iter().all(|&s| s));
        // Ids by first occurrence: scanning row-major, each new id is the next integer.
        let mut next = 0;
        for row in &t.joint_orbit {
            for &id in row {
                assert!(id <= next);
                if id == next {
                    next += 1;
                }
            }
        }
    }

    #[test]
    fn section_inverse_maps_undo_the_sections() {
        let t = OctahedralE2pnTables::new();
        for r in 0..NUM_ANCHORS {
            let s_r = t.group.rotations[t.group.section(r)];
            for k in 0..NUM_KERNEL_POINTS {
                let back = s_r * t.kernel_directions[t.section_inverse_kernel[r][k]];
                assert!((back - t.kernel_directions[k]).norm() < 1e-12);
            }
            for a in 0..NUM_ANCHORS {
                assert!(
                    (s_r * t.group.anchors[t.section_inverse_anchor[r][a]] - t.group.anchors[a])
                        .norm()
                        < 1e-12
                );
                assert_eq!(t.ridx_rot[a][r], t.section_inverse_anchor[r][a]);
            }
        }
    }

    #[test]
    fn joint_tying_is_exactly_steerable_and_the_official_tying_is_not() {
        // Equivariance of the rotated filters W_r(k, a) needs W_{g r}(g k, g a) = W_r(k, a) for every g.
        let t = OctahedralE2pnTables::new();
        let mut official_violations = 0;
        for g in 0..t.group.num_rotations() {
            let (kp, ap) = (t.kernel_point_permutation(g), t.group.anchor_permutation(g));
            for r in 0..NUM_ANCHORS {
                for (k, &gk) in kp.iter().enumerate() {
                    for (a, &ga) in ap.iter().enumerate() {
                        assert_eq!(joint_index(&t, gk, ga, ap[r]), joint_index(&t, k, a, r));
                        let official = (t.kidx_rot[k][r], t.ridx_rot[a][r]);
                        let moved = (t.kidx_rot[gk][ap[r]], t.ridx_rot[ga][ap[r]]);
                        official_violations += usize::from(official != moved);
                    }
                }
            }
        }
        // Reference §3.4: the official (k-orbit, anchor) tying breaks steerability for stacked layers.
        assert!(official_violations > 0);
    }
}
