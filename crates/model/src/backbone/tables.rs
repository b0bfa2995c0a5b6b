//! The backbone's view of the octahedral E2PN tables (reference §3.1-3.4): an adapter over
//! [`OctahedralE2pnTables`] of `se3et-geometry`, which derives them from the geometry and checks
//! them against the official dump. This module only reshapes them (weight rows, `f32` kernel
//! points, frozen buffers).
//!
//! # Why the `Equivariant` tying is exact
//!
//! A rotation g of the octahedral group acts on the anchors by `g v_a = v_{g·a}` and on the
//! kernel points by `g kappa_k = kappa_{g·k}`. Rotating the input turns the gathered tensor
//! `F[k, a]` into `F[g^-1·k, g^-1·a]`, so `out[r] = sum_{k,a} F[k, a] W_g[k, a, r]` is equivariant
//! (`out'[g·r] = out[r]`) iff `W_g[g·k, g·a, g·r] = W_g[k, a, r]` for all g.
//!
//! Set `W_g[k, a, r] = W27[orbit(S_r^-1·k, S_r^-1·a)]`, with `orbit` the joint orbit of the pair
//! under the stabiliser `C4 = {Rz(q·90°)}` of `e_z` (`S_r e_z = v_r`). For any g,
//! `h = S_{g·r}^-1 g S_r` fixes `e_z`, so `h` is in C4 and `S_{g·r}^-1 g = h S_r^-1`: the pair
//! `(S_{g·r}^-1 g·k, S_{g·r}^-1 g·a)` is the h-image of `(S_r^-1·k, S_r^-1·a)`, has the same orbit,
//! and the constraint holds. Burnside gives (90 + 3·6) / 4 = 27 orbits, hence a `(27, Cin, Cout)`
//! parameter. The official port ties only the kernel points (`W[orb(S_r^-1·k), S_r^-1·a]`,
//! 6 × 6 = 36 rows), which satisfies the constraint only for input constant over anchors, i.e. in
//! the first layer (reference §3.4).
//!
//! # Contraction
//!
//! Both parametrisations read `W_g[k, a, r] = W[w(r, k, a)]` for a weight row `w` ([`WeightRows`]).
//! With composed ops (autodiff, GPU) the convolution gathers the expanded `W_g` once per forward
//! (a differentiable row select) and contracts with one GEMM of depth `15 · 6 · Cin`. The fused
//! CPU path contracts in the irrep basis of the anchors instead (`super::irreps`): 60 GEMM rows
//! of depth `Cin` per query (98 for the reference layout) against `6 · 90`.

use std::sync::OnceLock;

use nalgebra::{Matrix3, Rotation3};
use se3et_geometry::groups::MATCH_TOLERANCE;
use se3et_geometry::groups::e2pn::{KERNEL_RADIUS_FRACTION, OctahedralE2pnTables};

pub use se3et_geometry::groups::e2pn::{NUM_ANCHORS, NUM_KERNEL_POINTS};

/// Number of joint C4 orbits of (kernel point, anchor) pairs: the rows of the `Equivariant` weight
/// (`OctahedralE2pnTables::num_joint_orbits`).
pub const NUM_JOINT_ORBITS: usize = 27;
/// Number of kernel-point C4 orbits (`K_real` of the official code,
/// `OctahedralE2pnTables::num_kernel_orbits`).
pub const NUM_KERNEL_ORBITS: usize = 6;

/// The octahedral E2PN tables of the geometry crate, built once per process.
pub fn e2pn() -> &'static OctahedralE2pnTables {
    static TABLES: OnceLock<OctahedralE2pnTables> = OnceLock::new();
    TABLES.get_or_init(OctahedralE2pnTables::new)
}

/// The kernel points of a convolution of radius `radius` (`0.7 · radius` times the unit kernel
/// directions: the 6 vertices, the 8 face normals, the centre; reference §3.2), rounded to `f32`
/// after the `f64` product.
///
/// # Shapes
/// Returns `[K = 15]`.
pub fn kernel_points_f32(radius: f64) -> Vec<[f32; 3]> {
    e2pn()
        .kernel_directions
        .iter()
        .map(|u| {
            u.map(|c| (c * KERNEL_RADIUS_FRACTION * radius) as f32)
                .into()
        })
        .collect()
}

/// The 24 octahedral rotations in the official order `4·vertex + gamma` (`vRs_octa`).
pub fn octahedral_rotations() -> Vec<Matrix3<f64>> {
    e2pn().group.rotations.iter().map(|r| *r.matrix()).collect()
}

/// The 6 section rotations `S_a` (`gamma = 0`, `S_a e_z = v_a`): the official `anchors` buffer.
pub fn sections() -> Vec<Matrix3<f64>> {
    let group = &e2pn().group;
    (0..NUM_ANCHORS)
        .map(|a| *group.rotations[group.section(a)].matrix())
        .collect()
}

/// The official `quotient_anchors` buffer `Rz(q · 90°)`, `q = 0..4`, row-major, as its `float64`
/// `cos`/`sin` formula computes it (entries such as `6e-17` where the exact value is 0, which the
/// checkpoints store).
pub fn quotient_anchors_f32() -> [[f32; 9]; 4] {
    std::array::from_fn(|q| {
        let (s, c) = (q as f64 * std::f64::consts::FRAC_PI_2).sin_cos();
        [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0].map(|v| v as f32)
    })
}

/// Anchor permutation of an octahedral rotation: `perm[a] = b` with `m v_a = v_b`
/// (a `trace_idx_ori` row).
///
/// # Panics
/// If `m` is not one of the 24 octahedral rotations (to `MATCH_TOLERANCE`).
pub fn anchor_permutation(m: &Matrix3<f64>) -> [usize; NUM_ANCHORS] {
    let group = &e2pn().group;
    let g = group
        .find_rotation(&Rotation3::from_matrix_unchecked(*m), MATCH_TOLERANCE)
        .expect("anchor_permutation takes an octahedral rotation");
    std::array::from_fn(|a| group.anchor_permutation(g)[a])
}

/// The weight row `w(r, k, a)` that kernel point k and input anchor a use for output anchor r,
/// for one parametrisation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightRows {
    /// Number of weight rows (27 or 36).
    pub num_rows: usize,
    /// `rows[(k * 6 + a) * 6 + r]`.
    pub rows: Vec<usize>,
}

impl WeightRows {
    fn from_row_map(num_rows: usize, row: impl Fn(usize, usize, usize) -> usize) -> Self {
        let mut rows = Vec::with_capacity(NUM_KERNEL_POINTS * NUM_ANCHORS * NUM_ANCHORS);
        for k in 0..NUM_KERNEL_POINTS {
            for a in 0..NUM_ANCHORS {
                rows.extend((0..NUM_ANCHORS).map(|r| row(r, k, a)));
            }
        }
        Self { num_rows, rows }
    }

    /// The row used by output anchor `r`, kernel point `k`, input anchor `a`.
    pub fn row(&self, r: usize, k: usize, a: usize) -> usize {
        self.rows[(k * NUM_ANCHORS + a) * NUM_ANCHORS + r]
    }

    /// The official tying: row `o(r, k) * 6 + beta(a, r)` of the `(6, 6, Cin, Cout)` weight.
    pub fn reference() -> Self {
        let t = e2pn();
        Self::from_row_map(t.num_kernel_orbits * NUM_ANCHORS, |r, k, a| {
            t.kidx_rot[k][r] * NUM_ANCHORS + t.ridx_rot[a][r]
        })
    }

    /// The exactly equivariant tying: row `orbit(S_r^-1·k, S_r^-1·a)` of the `(27, Cin, Cout)`
    /// weight.
    pub fn equivariant() -> Self {
        let t = e2pn();
        Self::from_row_map(t.num_joint_orbits, |r, k, a| {
            t.joint_orbit[t.section_inverse_kernel[r][k]][t.section_inverse_anchor[r][a]]
        })
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;

    /// Number of `(g, r, k, a)` where `w(g·r, g·k, g·a) != w(r, k, a)`, over all 24 rotations.
    fn steerability_violations(w: &WeightRows) -> usize {
        let t = e2pn();
        let mut violations = 0;
        for g in 0..t.group.num_rotations() {
            let kp = t.kernel_point_permutation(g);
            let ap = t.group.anchor_permutation(g);
            for (r, &gr) in ap.iter().enumerate() {
                for (k, &gk) in kp.iter().enumerate() {
                    for (a, &ga) in ap.iter().enumerate() {
                        violations += usize::from(w.row(gr, gk, ga) != w.row(r, k, a));
                    }
                }
            }
        }
        violations
    }

    #[test]
    fn weight_rows_use_every_row_of_the_declared_weight_shapes() {
        for (w, num_rows) in [
            (WeightRows::equivariant(), NUM_JOINT_ORBITS),
            (WeightRows::reference(), NUM_KERNEL_ORBITS * NUM_ANCHORS),
        ] {
            assert_eq!(w.num_rows, num_rows);
            assert_eq!(w.rows.len(), NUM_KERNEL_POINTS * NUM_ANCHORS * NUM_ANCHORS);
            let mut used = vec![false; num_rows];
            for &row in &w.rows {
                used[row] = true;
            }
            assert!(used.iter().all(|&u| u), "every weight row is read");
        }
    }

    #[test]
    fn equivariant_tying_satisfies_the_steerability_constraint_for_all_24_rotations() {
        assert_eq!(steerability_violations(&WeightRows::equivariant()), 0);
    }

    #[test]
    fn reference_tying_violates_the_steerability_constraint() {
        assert!(steerability_violations(&WeightRows::reference()) > 0);
    }

    #[test]
    fn anchor_permutation_of_each_rotation_matrix_is_its_trace_idx_ori_row() {
        let trace_idx_ori = e2pn().trace_idx_ori();
        for (m, expected) in octahedral_rotations().iter().zip(&trace_idx_ori) {
            assert_eq!(&anchor_permutation(m), expected);
        }
        for (a, s) in sections().iter().enumerate() {
            assert!((s * Vector3::z() - e2pn().group.anchors[a]).amax() < 1e-15);
        }
    }

    #[test]
    fn quotient_anchors_are_the_quarter_turns_about_z_of_the_stabiliser() {
        let group = &e2pn().group;
        for (q, m) in group.stabilizer().zip(quotient_anchors_f32()) {
            let exact = group.rotations[q].matrix().map(|v| v as f32);
            let m = Matrix3::from_row_slice(&m);
            assert!((m - exact).amax() < 1e-6, "Rz({q} · 90°)");
        }
    }
}
