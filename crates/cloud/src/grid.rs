//! Fixed-radius neighbour search on a uniform grid.
//!
//! The pyramid asks each support cloud for neighbours at one radius only, so a grid with cells of
//! that size finds every candidate in the 27 cells around a query, with no tree descent. The
//! answer is the one of [`KdTree::radius`](crate::neighbors::KdTree::radius) to the bit: the grid
//! only proposes candidates, and the decision (inside the radius, which are nearest, the order) is
//! taken on the same [`squared_distance`] and the same (distance, index) keys. Other searches
//! bounded by a distance (the registration's verification) visit the same cells through
//! [`RadiusGrid::visit_near`] and decide for themselves.

use crate::CloudError;
use crate::neighbors::{Neighbor, check_finite, neighbor_key, squared_distance};

/// At most this many cells per point (and at least [`MIN_CELLS`]): a cloud with a far outlier
/// gets larger cells instead of a grid that does not fit in memory.
const CELLS_PER_POINT: usize = 8;
const MIN_CELLS: usize = 4096;

/// A uniform grid over a set of 3D points, for radius queries.
#[derive(Debug, Clone)]
pub struct RadiusGrid {
    /// The smallest coordinate per axis.
    origin: [f32; 3],
    /// 1 / cell edge (1/m).
    inv_cell: f32,
    /// Cells per axis; x varies fastest in the linear cell index.
    dims: [usize; 3],
    /// `starts[c]..starts[c + 1]` are the entries of cell `c` in `coords` and `indices`.
    starts: Vec<u32>,
    /// The coordinates per axis of the points ordered by cell, then by index (apart, so that the
    /// distances of a run of candidates vectorise).
    coords: [Vec<f32>; 3],
    /// The original index of each entry of `coords`.
    indices: Vec<u32>,
}

impl RadiusGrid {
    /// Builds the grid over `points` with cells of edge `cell_m` (any edge gives exact answers; the
    /// query radius is fastest), enlarged where the cloud's extent would need more than
    /// max(8 n, 4096) cells. An empty slice gives a grid that finds nothing.
    ///
    /// # Errors
    /// [`CloudError::NonFinitePoint`] if a coordinate is NaN or infinite;
    /// [`CloudError::InvalidConfig`] if `cell_m` is not finite and positive, or there are more
    /// than `u32::MAX` points.
    pub fn new(points: &[[f32; 3]], cell_m: f32) -> Result<Self, CloudError> {
        check_finite(points, "grid points")?;
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return Err(CloudError::InvalidConfig {
                reason: format!("grid cell {cell_m} m must be finite and positive"),
            });
        }
        if u32::try_from(points.len()).is_err() {
            return Err(CloudError::InvalidConfig {
                reason: format!("a grid holds at most u32::MAX points, not {}", points.len()),
            });
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            for axis in 0..3 {
                lo[axis] = lo[axis].min(p[axis]);
                hi[axis] = hi[axis].max(p[axis]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let max_cells = (CELLS_PER_POINT * points.len()).max(MIN_CELLS);
        let mut cell = f64::from(cell_m);
        let dims = loop {
            let dims = [0, 1, 2].map(|a| (f64::from(hi[a] - lo[a]) / cell) as usize + 1);
            let total = dims.iter().map(|&d| d as f64).product::<f64>();
            if total <= max_cells as f64 {
                break dims;
            }
            cell *= (total / max_cells as f64).cbrt() * 1.01;
        };
        let mut grid = Self {
            origin: lo,
            inv_cell: (1.0 / cell) as f32,
            dims,
            starts: vec![0; dims[0] * dims[1] * dims[2] + 1],
            coords: Default::default(),
            indices: Vec::new(),
        };
        // A counting sort by cell, stable, so each cell lists its points by index.
        let cells: Vec<usize> = points.iter().map(|p| grid.cell_of(p)).collect();
        for &c in &cells {
            grid.starts[c + 1] += 1;
        }
        for c in 0..grid.starts.len() - 1 {
            grid.starts[c + 1] += grid.starts[c];
        }
        let mut next = grid.starts.clone();
        let mut slots = vec![0u32; points.len()];
        for (i, &c) in cells.iter().enumerate() {
            slots[next[c] as usize] = i as u32;
            next[c] += 1;
        }
        grid.coords = [0, 1, 2].map(|a| slots.iter().map(|&i| points[i as usize][a]).collect());
        grid.indices = slots;
        Ok(grid)
    }

    /// Number of points in the grid.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// Whether the grid has no points.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// The cell coordinate of `x` on `axis`, clamped into the grid. Monotone in `x`, which is what
    /// makes the query ranges below complete.
    fn coord(&self, x: f32, axis: usize) -> usize {
        let c = ((x - self.origin[axis]) * self.inv_cell).floor();
        if c <= 0.0 {
            0
        } else {
            (c as usize).min(self.dims[axis] - 1)
        }
    }

    fn cell_of(&self, p: &[f32; 3]) -> usize {
        let [x, y, z] = [0, 1, 2].map(|a| self.coord(p[a], a));
        x + self.dims[0] * (y + self.dims[1] * z)
    }

    /// Calls `visit(xs, ys, zs, indices)` on runs of the grid's points (coordinates per axis and
    /// original indices) that together hold every point differing from `query` by at most
    /// `reach_m` on each axis, and some more: the caller decides which are near.
    pub fn visit_near(
        &self,
        query: &[f64; 3],
        reach_m: f64,
        mut visit: impl FnMut(&[f32], &[f32], &[f32], &[u32]),
    ) {
        if self.is_empty()
            || reach_m.is_nan()
            || reach_m < 0.0
            || query.iter().any(|c| !c.is_finite())
        {
            return;
        }
        // The margin covers rounding q -/+ reach to f32; `coord` is monotone, so every point in
        // the box lies in a cell of the range.
        let range = |axis: usize| {
            let q = query[axis];
            let reach = reach_m * (1.0 + 1e-3) + q.abs() * 1e-6;
            (
                self.coord((q - reach) as f32, axis),
                self.coord((q + reach) as f32, axis),
            )
        };
        let [(x0, x1), (y0, y1), (z0, z1)] = [0, 1, 2].map(range);
        let [xs, ys, zs] = &self.coords;
        for z in z0..=z1 {
            for y in y0..=y1 {
                let row = self.dims[0] * (y + self.dims[1] * z);
                let run = self.starts[row + x0] as usize..self.starts[row + x1 + 1] as usize;
                if !run.is_empty() {
                    visit(
                        &xs[run.clone()],
                        &ys[run.clone()],
                        &zs[run.clone()],
                        &self.indices[run],
                    );
                }
            }
        }
    }

    /// Every point with `distance_sq < radius_m * radius_m`, sorted by (distance, index), keeping
    /// at most `max_neighbors` (the nearest): exactly [`KdTree::radius`](crate::neighbors::KdTree::radius)
    /// over the same points.
    ///
    /// A query with a NaN or infinite coordinate, or a radius that is NaN or not positive, finds
    /// nothing.
    pub fn radius(
        &self,
        query: &[f32; 3],
        radius_m: f32,
        max_neighbors: Option<usize>,
    ) -> Vec<Neighbor> {
        let mut keys = Vec::with_capacity(64);
        self.radius_keys(query, radius_m, max_neighbors, &mut keys);
        keys.into_iter().map(Neighbor::from_key).collect()
    }

    /// [`RadiusGrid::radius`] as sorted [`neighbor_key`]s in `keys` (cleared first).
    pub fn radius_keys(
        &self,
        query: &[f32; 3],
        radius_m: f32,
        max_neighbors: Option<usize>,
        keys: &mut Vec<u64>,
    ) {
        keys.clear();
        let radius_sq = radius_m * radius_m;
        if radius_m.is_nan() || radius_m <= 0.0 || max_neighbors == Some(0) {
            return;
        }
        // A point inside the radius differs from the query by less than r (1 + 3 * 2^-24) per
        // axis (the margin of `visit_near` covers that).
        let query64 = query.map(f64::from);
        self.visit_near(&query64, f64::from(radius_m), |xs, ys, zs, indices| {
            // Every candidate is written, and only those inside advance the end: no branch.
            let start = keys.len();
            keys.resize(start + indices.len(), 0);
            let out = &mut keys[start..];
            let mut kept = 0;
            for (((&x, &y), &z), &index) in xs.iter().zip(ys).zip(zs).zip(indices) {
                let d = squared_distance(query, &[x, y, z]);
                out[kept] = neighbor_key(d, index);
                kept += usize::from(d < radius_sq);
            }
            keys.truncate(start + kept);
        });
        if let Some(cap) = max_neighbors
            && cap < keys.len()
        {
            keys.select_nth_unstable(cap - 1);
            keys.truncate(cap);
        }
        keys.sort_unstable();
    }
}

#[cfg(test)]
mod tests {
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    use super::*;
    use crate::neighbors::KdTree;

    fn cloud(n: usize, seed: u64, scale: f32) -> Vec<[f32; 3]> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|_| [0, 1, 2].map(|_| rng.random_range(-scale..scale)))
            .collect()
    }

    #[test]
    fn grid_radius_equals_the_kdtree_radius_bit_for_bit() {
        // Points snapped to a lattice make exact ties in distance; the queries include points of
        // the cloud, points outside its box and radii on either side of the cell edge.
        let mut points = cloud(3000, 5, 1.0);
        for p in points.iter_mut().step_by(3) {
            *p = p.map(|c| (c * 20.0).round() / 20.0);
        }
        let tree = KdTree::new(&points).unwrap();
        let mut queries = cloud(300, 6, 1.3);
        queries.extend(points.iter().step_by(10).copied());
        for (cell, radius) in [(0.1, 0.1), (0.1, 0.05), (0.1, 0.25), (0.03, 0.1)] {
            let grid = RadiusGrid::new(&points, cell).unwrap();
            for q in &queries {
                for cap in [None, Some(1), Some(7)] {
                    assert_eq!(
                        grid.radius(q, radius, cap),
                        tree.radius(q, radius, cap),
                        "cell {cell}, radius {radius}, cap {cap:?}, query {q:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_far_outlier_enlarges_the_cells_and_stays_exact() {
        let mut points = cloud(500, 7, 1.0);
        points.push([1.0e6, -2.0e6, 3.0e5]);
        let grid = RadiusGrid::new(&points, 0.01).unwrap();
        assert!(grid.starts.len() <= (CELLS_PER_POINT * points.len()).max(MIN_CELLS) + 1);
        let tree = KdTree::new(&points).unwrap();
        for q in points.iter().take(50) {
            assert_eq!(grid.radius(q, 0.2, None), tree.radius(q, 0.2, None));
        }
        assert_eq!(grid.radius(&points[500], 1.0, None).len(), 1);
    }

    #[test]
    fn degenerate_input_finds_nothing_or_is_rejected() {
        let empty = RadiusGrid::new(&[], 0.1).unwrap();
        assert!(empty.is_empty() && empty.radius(&[0.0; 3], 1.0, None).is_empty());
        let grid = RadiusGrid::new(&[[0.0; 3], [0.05, 0.0, 0.0]], 0.1).unwrap();
        assert_eq!(grid.len(), 2);
        assert!(grid.radius(&[f32::NAN, 0.0, 0.0], 1.0, None).is_empty());
        assert!(grid.radius(&[0.0; 3], -1.0, None).is_empty());
        assert!(grid.radius(&[0.0; 3], 1.0, Some(0)).is_empty());
        assert_eq!(grid.radius(&[0.0; 3], 1.0, None).len(), 2);
        let err = RadiusGrid::new(&[[0.0, f32::INFINITY, 0.0]], 0.1).unwrap_err();
        assert!(
            matches!(err, CloudError::NonFinitePoint { index: 0, .. }),
            "{err}"
        );
        for cell in [0.0, -1.0, f32::NAN] {
            assert!(matches!(
                RadiusGrid::new(&[[0.0; 3]], cell),
                Err(CloudError::InvalidConfig { .. })
            ));
        }
    }
}
