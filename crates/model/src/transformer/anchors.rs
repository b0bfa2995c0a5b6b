//! The octahedral anchor tables the transformer needs (reference §3.1, §4.3 e–f): the anchor
//! permutation of each of the 24 rotations (`trace_idx_ori`), its inverse (`trace_idx_rot`), the
//! 24 rotation matrices and the 6 section rotations `S_a`, all taken from
//! [`se3et_geometry::groups::octahedral`] (computed, never loaded).

use se3et_geometry::groups::{RotationGroup, octahedral};

/// Anchor permutations and rotations of the octahedral group, in the official order.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorTables {
    /// `permutations[r][a] = π_r(a)`: the anchor that rotation `r` carries anchor `a` to
    /// (`trace_idx_ori`, 24 × 6).
    pub permutations: Vec<Vec<usize>>,
    /// `inverse_permutations[r]` is the inverse of `permutations[r]` (`trace_idx_rot`, 24 × 6).
    pub inverse_permutations: Vec<Vec<usize>>,
    /// The 24 rotation matrices, row-major (the official `anchors` parameter, 24 × 3 × 3).
    pub rotations: Vec<[[f64; 3]; 3]>,
    /// The section rotations `S_a` (γ = 0, `S_a v_0 = v_a`), row-major (6 × 3 × 3).
    pub sections: Vec<[[f64; 3]; 3]>,
}

impl AnchorTables {
    /// The tables of the octahedral group (A = 6, 24 rotations).
    pub fn octahedral() -> Self {
        Self::from_group(&octahedral())
    }

    /// The tables of any [`RotationGroup`].
    pub fn from_group(group: &RotationGroup) -> Self {
        let matrix = |index: usize| {
            let m = group.rotations[index].matrix();
            [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)]))
        };
        Self {
            permutations: (0..group.num_rotations())
                .map(|g| group.anchor_permutation(g).to_vec())
                .collect(),
            inverse_permutations: (0..group.num_rotations())
                .map(|g| group.inverse_anchor_permutation(g).to_vec())
                .collect(),
            rotations: (0..group.num_rotations()).map(matrix).collect(),
            sections: (0..group.num_anchors())
                .map(|a| matrix(group.section(a)))
                .collect(),
        }
    }

    /// Number of anchors `A`.
    pub fn num_anchors(&self) -> usize {
        self.sections.len()
    }

    /// Number of rotations `G`.
    pub fn num_rotations(&self) -> usize {
        self.permutations.len()
    }

    /// The 0/1 matrix `M[r, a·A + e] = [π_r(a) = e]`, row-major `(G, A·A)`.
    ///
    /// With it the rotation-soft weights fold into anchor-pair weights: `ρ = G_flat · Mᵀ / A` and
    /// `W[a, e] = Σ_r w[r] [π_r(a) = e] = (w · M)[a·A + e]` (reference §4.3 e).
    pub fn rotation_anchor_pair_mask(&self) -> Vec<f32> {
        let a = self.num_anchors();
        let mut mask = vec![0.0; self.num_rotations() * a * a];
        for (r, perm) in self.permutations.iter().enumerate() {
            for (anchor, &target) in perm.iter().enumerate() {
                mask[r * a * a + anchor * a + target] = 1.0;
            }
        }
        mask
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn octahedral_tables_match_the_official_first_rows_and_are_permutations() {
        let tables = AnchorTables::octahedral();
        assert_eq!(tables.num_anchors(), 6);
        assert_eq!(tables.num_rotations(), 24);
        // Reference §3.1: rows 0-3 of trace_idx_ori.
        assert_eq!(tables.permutations[0], vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(tables.permutations[1], vec![0, 2, 3, 4, 1, 5]);
        assert_eq!(tables.permutations[2], vec![0, 3, 4, 1, 2, 5]);
        assert_eq!(tables.permutations[3], vec![0, 4, 1, 2, 3, 5]);
        for (perm, inverse) in tables.permutations.iter().zip(&tables.inverse_permutations) {
            for (a, &b) in perm.iter().enumerate() {
                assert_eq!(inverse[b], a);
            }
        }
        // Reference §3.1: S_1 rows.
        assert_eq!(
            tables.sections[1],
            [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
        );
    }

    #[test]
    fn rotation_anchor_pair_mask_has_one_entry_per_rotation_and_anchor() {
        let tables = AnchorTables::octahedral();
        let mask = tables.rotation_anchor_pair_mask();
        for r in 0..24 {
            let row = &mask[r * 36..(r + 1) * 36];
            assert_eq!(row.iter().sum::<f32>(), 6.0);
        }
        // Every anchor pair (a, e) is reached by exactly 4 rotations (the C4 coset).
        for pair in 0..36 {
            let count: f32 = (0..24).map(|r| mask[r * 36 + pair]).sum();
            assert_eq!(count, 4.0);
        }
    }
}
