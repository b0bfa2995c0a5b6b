//! KD-tree neighbour search (kNN and radius, with neighbour caps).
//!
//! The tree is kiddo's immutable KD-tree; kiddo only proposes candidates. Every decision (inside the
//! radius, which k are nearest, the order) is taken here on [`squared_distance`], which is symmetric
//! under any permutation of the three axes and any sign flip. Results are therefore exactly
//! reproducible, and a cloud rotated by a signed permutation matrix (the octahedral group) gives
//! bit-identical results. Ties in distance are broken by the smaller index.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::CloudError;

/// Relative slack on kiddo's squared distances when collecting candidates: kiddo sums the squared
/// components in its own order (possibly fused), ours may differ by a few ulps (2^-24 each).
const CANDIDATE_SLACK: f32 = 1e-5;

/// One neighbour of a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    /// Index of the neighbour in the tree's points.
    pub index: usize,
    /// Squared Euclidean distance to the query (m^2), from [`squared_distance`].
    pub distance_sq: f32,
}

/// A neighbour as one sort key, `distance_sq bits << 32 | index`: a non-negative f32's bits order
/// like its value, and indices fit in u32, so key order is (distance, index) order.
#[inline]
pub fn neighbor_key(distance_sq: f32, index: u32) -> u64 {
    u64::from(distance_sq.to_bits()) << 32 | u64::from(index)
}

impl Neighbor {
    /// The neighbour of a [`neighbor_key`].
    #[inline]
    pub fn from_key(key: u64) -> Self {
        Self {
            index: (key & u64::from(u32::MAX)) as usize,
            distance_sq: f32::from_bits((key >> 32) as u32),
        }
    }
}

/// Squared Euclidean distance in f32, with the three squared components summed in ascending order.
///
/// Summing in sorted order makes the result independent of axis order and signs, so it is exactly
/// invariant under the signed permutation matrices of the octahedral group.
#[inline]
pub fn squared_distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    sorted_sum3(dx * dx, dy * dy, dz * dz)
}

/// `(lo + mid) + hi` of three non-negative values, sorted by min and max (no branch, so runs of
/// distances vectorise).
#[inline]
fn sorted_sum3(a: f32, b: f32, c: f32) -> f32 {
    let (lo, hi) = (a.min(b), a.max(b));
    let (mid, hi) = (hi.min(c), hi.max(c));
    let (lo, mid) = (lo.min(mid), lo.max(mid));
    (lo + mid) + hi
}

/// Index of the first point with a NaN or infinite coordinate.
pub(crate) fn check_finite(points: &[[f32; 3]], what: &str) -> Result<(), CloudError> {
    match points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        Some(index) => Err(CloudError::NonFinitePoint {
            what: what.to_string(),
            index,
            point: points[index],
        }),
        None => Ok(()),
    }
}

/// A static KD-tree over a set of 3D points.
pub struct KdTree {
    points: Vec<[f32; 3]>,
    /// `None` for an empty cloud (kiddo needs at least one point).
    tree: Option<ImmutableKdTree<f32, 3>>,
}

impl std::fmt::Debug for KdTree {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdTree")
            .field("num_points", &self.points.len())
            .finish()
    }
}

impl KdTree {
    /// Builds the tree over `points` (copied); an empty slice gives a tree that finds nothing.
    ///
    /// # Errors
    /// [`CloudError::NonFinitePoint`] if a coordinate is NaN or infinite;
    /// [`CloudError::InvalidConfig`] if there are more than `u32::MAX` points.
    pub fn new(points: &[[f32; 3]]) -> Result<Self, CloudError> {
        check_finite(points, "kd-tree points")?;
        let tree = if points.is_empty() {
            None
        } else {
            Some(ImmutableKdTree::new_from_slice(points).map_err(|e| {
                CloudError::InvalidConfig {
                    reason: format!("kd-tree construction over {} points: {e}", points.len()),
                }
            })?)
        };
        Ok(Self {
            points: points.to_vec(),
            tree,
        })
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the tree has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points the tree was built over, in their original order.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    fn neighbor(&self, query: &[f32; 3], index: usize) -> Neighbor {
        Neighbor {
            index,
            distance_sq: squared_distance(query, &self.points[index]),
        }
    }

    /// Every point whose kiddo distance is at most `bound_sq` (inclusive), with our distances.
    fn candidates_within(
        &self,
        tree: &ImmutableKdTree<f32, 3>,
        query: &[f32; 3],
        bound_sq: f32,
    ) -> Vec<Neighbor> {
        let mut found = Vec::new();
        tree.query(query)
            .within::<SquaredEuclidean<f32>>(bound_sq)
            .unsorted()
            .visit(|r| found.push(self.neighbor(query, r.item as usize)));
        found
    }

    /// The `k` nearest points, sorted by (distance, index); all points when `k > len()`.
    ///
    /// A query with a NaN or infinite coordinate finds nothing.
    pub fn knn(&self, query: &[f32; 3], k: usize) -> Vec<Neighbor> {
        let (Some(tree), Some(k_plus)) = (&self.tree, NonZeroUsize::new(k.saturating_add(1)))
        else {
            return Vec::new();
        };
        if k == 0 || query.iter().any(|c| !c.is_finite()) {
            return Vec::new();
        }
        if k >= self.points.len() {
            let mut all: Vec<Neighbor> = (0..self.points.len())
                .map(|i| self.neighbor(query, i))
                .collect();
            sort_neighbors(&mut all);
            return all;
        }
        // k + 1 candidates: when our k-th distance is clearly below kiddo's (k+1)-th, no point
        // outside the candidates can enter the top k (or tie with its last member).
        let found = tree
            .query(query)
            .nearest_n::<SquaredEuclidean<f32>>(k_plus)
            .execute();
        let kiddo_max = found.iter().map(|r| r.distance).fold(0.0f32, f32::max);
        let mut candidates: Vec<Neighbor> = found
            .iter()
            .map(|r| self.neighbor(query, r.item as usize))
            .collect();
        sort_neighbors(&mut candidates);
        let kth = candidates[k - 1].distance_sq;
        if kth >= kiddo_max * (1.0 - CANDIDATE_SLACK) {
            // Possible ties (or near ties) at the boundary: take every point up to the k-th distance.
            candidates = self.candidates_within(tree, query, inflate(kth));
            sort_neighbors(&mut candidates);
        }
        candidates.truncate(k);
        candidates
    }

    /// The nearest point (smallest index on a tie), or `None` for an empty tree or a non-finite query.
    pub fn nearest(&self, query: &[f32; 3]) -> Option<Neighbor> {
        self.knn(query, 1).into_iter().next()
    }

    /// Every point with `distance_sq < radius_m * radius_m` (strict, r^2 rounded to f32, like
    /// nanoflann), sorted by (distance, index), keeping at most `max_neighbors` (the nearest).
    ///
    /// A query with a NaN or infinite coordinate, or a radius that is NaN or not positive, finds
    /// nothing.
    pub fn radius(
        &self,
        query: &[f32; 3],
        radius_m: f32,
        max_neighbors: Option<usize>,
    ) -> Vec<Neighbor> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        let radius_sq = radius_m * radius_m;
        if radius_m.is_nan()
            || radius_m <= 0.0
            || query.iter().any(|c| !c.is_finite())
            || max_neighbors == Some(0)
        {
            return Vec::new();
        }
        // Sort keys ([`neighbor_key`]; the tree holds at most u32::MAX points).
        let mut keys: Vec<u64> = Vec::with_capacity(64);
        tree.query(query)
            .within::<SquaredEuclidean<f32>>(inflate(radius_sq))
            .unsorted()
            .visit(|r| {
                let d = squared_distance(query, &self.points[r.item as usize]);
                if d < radius_sq {
                    keys.push(neighbor_key(d, r.item));
                }
            });
        match max_neighbors {
            Some(cap) if cap < keys.len() => {
                keys.select_nth_unstable(cap - 1);
                keys.truncate(cap);
            }
            _ => {}
        }
        keys.sort_unstable();
        keys.into_iter().map(Neighbor::from_key).collect()
    }

    /// Number of points with `distance_sq < radius_m * radius_m` (as [`KdTree::radius`] without a cap).
    pub fn radius_count(&self, query: &[f32; 3], radius_m: f32) -> usize {
        let Some(tree) = &self.tree else {
            return 0;
        };
        let radius_sq = radius_m * radius_m;
        if radius_m.is_nan() || radius_m <= 0.0 || query.iter().any(|c| !c.is_finite()) {
            return 0;
        }
        let mut count = 0;
        tree.query(query)
            .within::<SquaredEuclidean<f32>>(inflate(radius_sq))
            .unsorted()
            .visit(|r| {
                count += usize::from(self.neighbor(query, r.item as usize).distance_sq < radius_sq)
            });
        count
    }

    /// [`KdTree::knn`] for every query, in parallel; one result per query, in query order.
    pub fn knn_batch(&self, queries: &[[f32; 3]], k: usize) -> Vec<Vec<Neighbor>> {
        queries.par_iter().map(|q| self.knn(q, k)).collect()
    }

    /// [`KdTree::radius`] for every query, in parallel; one result per query, in query order.
    pub fn radius_batch(
        &self,
        queries: &[[f32; 3]],
        radius_m: f32,
        max_neighbors: Option<usize>,
    ) -> Vec<Vec<Neighbor>> {
        queries
            .par_iter()
            .map(|q| self.radius(q, radius_m, max_neighbors))
            .collect()
    }
}

/// A squared distance enlarged past any difference between kiddo's rounding and ours.
fn inflate(distance_sq: f32) -> f32 {
    distance_sq * (1.0 + 4.0 * CANDIDATE_SLACK) + f32::MIN_POSITIVE
}

fn neighbor_order(a: &Neighbor, b: &Neighbor) -> std::cmp::Ordering {
    a.distance_sq
        .total_cmp(&b.distance_sq)
        .then(a.index.cmp(&b.index))
}

/// Sorts by (distance, index).
pub(crate) fn sort_neighbors(neighbors: &mut [Neighbor]) {
    neighbors.sort_unstable_by(neighbor_order);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squared_distance_is_invariant_under_axis_permutation_and_sign_flips() {
        let a = [0.1f32, -0.37, 2.9];
        let b = [-1.3f32, 0.77, 0.013];
        let d = squared_distance(&a, &b);
        for perm in [
            [0, 1, 2],
            [0, 2, 1],
            [1, 0, 2],
            [1, 2, 0],
            [2, 0, 1],
            [2, 1, 0],
        ] {
            for signs in 0..8u32 {
                let map = |p: &[f32; 3]| {
                    let mut q = [0.0f32; 3];
                    for (i, &axis) in perm.iter().enumerate() {
                        let s = if signs >> i & 1 == 1 { -1.0 } else { 1.0 };
                        q[i] = s * p[axis];
                    }
                    q
                };
                assert_eq!(squared_distance(&map(&a), &map(&b)).to_bits(), d.to_bits());
            }
        }
    }

    #[test]
    fn kdtree_rejects_non_finite_points() {
        let err = KdTree::new(&[[0.0, 0.0, 0.0], [f32::NAN, 1.0, 0.0]]).unwrap_err();
        assert!(
            matches!(err, CloudError::NonFinitePoint { index: 1, .. }),
            "{err}"
        );
    }
}
