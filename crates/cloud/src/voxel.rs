//! Deterministic voxel-grid subsampling (reference §2.1, `grid_subsampling_cpu.cpp`).
//!
//! Rules, chosen so that the result depends only on the set of points and commutes exactly with the
//! 24 octahedral rotations (signed permutation matrices):
//! - a point's voxel is the cell `floor(x / v)` on each axis (computed in f64): the partition the
//!   reference uses (`floor((x - origin) / v)` with `origin = floor(min / v) * v`), but independent
//!   of the cloud's bounds;
//! - the voxel centroid is the exact sum of its coordinates (order-independent), rounded to f32, times
//!   `f32(1 / count)` (the reference multiplies its f32 sum by `float(1.0 / count)`);
//! - [`VoxelMode::NearestToCentroid`] keeps the real input point with the smallest f32
//!   `sqrt(`[`squared_distance`]`)` to the centroid, the smallest input index on a tie (the
//!   reference keeps the first on a strict `<`);
//! - the output is ordered by the smallest input index of each voxel (the reference uses
//!   `std::unordered_map` order, which no port should reproduce).
//!
//! Permuting the input therefore leaves the output set unchanged, except which of exactly
//! equidistant points a voxel keeps (smallest index). Exact rotation equivariance holds unless a
//! coordinate lies exactly on a voxel boundary (`x / v` an integer, e.g. `x = 0`), where `floor` is
//! not symmetric under negation.

use serde::{Deserialize, Serialize};

use crate::neighbors::{check_finite, squared_distance};
use crate::{CloudError, PointCloud};

/// What each occupied voxel outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VoxelMode {
    /// The real input point nearest the voxel centroid (the SE3ET reference rule).
    #[default]
    NearestToCentroid,
    /// The voxel centroid, with attributes averaged (GeoTransformer's original rule).
    Centroid,
}

/// Cell indices beyond this magnitude are rejected (they would saturate the i64 conversion).
const MAX_CELL: f64 = (1u64 << 62) as f64;

/// The voxel cell `floor(x / v)` of a point, per axis.
///
/// `voxel_size_m` is assumed valid (finite, positive); the public subsampling functions check it.
pub fn voxel_cell(point: &[f32; 3], voxel_size_m: f32) -> [i64; 3] {
    let v = f64::from(voxel_size_m);
    point.map(|c| floor_to_i64(f64::from(c) / v))
}

/// `x.floor() as i64` for |x| < 2^62, without the libm call (no SSE4.1 rounding on baseline x86-64).
fn floor_to_i64(x: f64) -> i64 {
    let truncated = x as i64;
    truncated - i64::from((truncated as f64) > x)
}

fn check_voxel_size(voxel_size_m: f32) -> Result<(), CloudError> {
    if voxel_size_m.is_finite() && voxel_size_m > 0.0 {
        Ok(())
    } else {
        Err(CloudError::InvalidVoxelSize { voxel_size_m })
    }
}

/// Input indices grouped by voxel.
struct Voxels {
    /// Member indices, voxel after voxel; ascending within a voxel.
    members: Vec<usize>,
    /// `members[starts[j]..starts[j + 1]]` is voxel j; voxels ordered by their smallest member.
    starts: Vec<usize>,
}

impl Voxels {
    fn build(points: &[[f32; 3]], voxel_size_m: f32) -> Result<Self, CloudError> {
        check_voxel_size(voxel_size_m)?;
        check_finite(points, "voxel subsampling input")?;
        let v = f64::from(voxel_size_m);
        let mut cells = Vec::with_capacity(points.len());
        for (index, p) in points.iter().enumerate() {
            let scaled = p.map(|c| f64::from(c) / v);
            if scaled.iter().any(|s| s.abs() >= MAX_CELL) {
                return Err(CloudError::InvalidConfig {
                    reason: format!(
                        "voxel size {voxel_size_m} m is too small for point {index} {p:?}: cell index overflows"
                    ),
                });
            }
            cells.push(scaled.map(floor_to_i64));
        }
        let Some(first) = cells.first() else {
            return Ok(Self {
                members: Vec::new(),
                starts: vec![0],
            });
        };
        let (min, max) = cells.iter().fold((*first, *first), |(lo, hi), c| {
            (
                std::array::from_fn(|a| lo[a].min(c[a])),
                std::array::from_fn(|a| hi[a].max(c[a])),
            )
        });
        // Cells relative to the minimum packed into one u64 (21 bits per axis) sort much faster;
        // the packing is injective, and the key order only groups, it never reaches the output.
        if (0..3).all(|a| max[a] - min[a] < 1 << 21) {
            let mut keyed: Vec<(u64, usize)> = cells
                .iter()
                .enumerate()
                .map(|(i, c)| {
                    let rel = |a: usize| (c[a] - min[a]) as u64;
                    (rel(0) | rel(1) << 21 | rel(2) << 42, i)
                })
                .collect();
            Ok(Self::from_keyed(&mut keyed))
        } else {
            let mut keyed: Vec<([i64; 3], usize)> = cells.into_iter().zip(0..).collect();
            Ok(Self::from_keyed(&mut keyed))
        }
    }

    /// Groups (cell key, input index) pairs.
    fn from_keyed<K: Ord + Copy>(keyed: &mut [(K, usize)]) -> Self {
        // Sorting by (cell, index) keeps voxels contiguous and members ascending; no hash order.
        keyed.sort_unstable();
        let mut ranges: Vec<(usize, usize)> = Vec::new();
        let mut start = 0;
        for end in 1..=keyed.len() {
            if end == keyed.len() || keyed[end].0 != keyed[start].0 {
                ranges.push((start, end));
                start = end;
            }
        }
        // Order voxels by their smallest member (the first of each sorted range).
        ranges.sort_unstable_by_key(|&(s, _)| keyed[s].1);
        let mut members = Vec::with_capacity(keyed.len());
        let mut starts = Vec::with_capacity(ranges.len() + 1);
        for (s, e) in ranges {
            starts.push(members.len());
            members.extend(keyed[s..e].iter().map(|&(_, i)| i));
        }
        starts.push(members.len());
        Self { members, starts }
    }

    fn len(&self) -> usize {
        self.starts.len() - 1
    }

    fn voxel(&self, j: usize) -> &[usize] {
        &self.members[self.starts[j]..self.starts[j + 1]]
    }
}

/// The exact sum of `values`, rounded to the nearest f64 (Shewchuk's partials, as Python's
/// `math.fsum`), so the result does not depend on the order of the values.
fn exact_sum(values: impl Iterator<Item = f64> + Clone, partials: &mut Vec<f64>) -> f64 {
    // Fast path: a plain sum whose every addition is exact (Knuth's TwoSum error is zero).
    let mut sum = 0.0f64;
    let mut exact = true;
    for x in values.clone() {
        let next = sum + x;
        let virtual_x = next - sum;
        exact &= (sum - (next - virtual_x)) + (x - virtual_x) == 0.0;
        sum = next;
    }
    if exact {
        return sum;
    }
    partials.clear();
    for mut x in values {
        let mut kept = 0;
        for j in 0..partials.len() {
            let mut y = partials[j];
            if x.abs() < y.abs() {
                std::mem::swap(&mut x, &mut y);
            }
            let hi = x + y;
            let lo = y - (hi - x);
            if lo != 0.0 {
                partials[kept] = lo;
                kept += 1;
            }
            x = hi;
        }
        partials.truncate(kept);
        partials.push(x);
    }
    // Round the non-overlapping expansion (ascending magnitude) to the nearest f64, half to even.
    let Some(mut n) = partials.len().checked_sub(1) else {
        return 0.0;
    };
    let mut hi = partials[n];
    let mut lo = 0.0;
    while n > 0 {
        let x = hi;
        n -= 1;
        let y = partials[n];
        hi = x + y;
        lo = y - (hi - x);
        if lo != 0.0 {
            break;
        }
    }
    if n > 0 && ((lo < 0.0 && partials[n - 1] < 0.0) || (lo > 0.0 && partials[n - 1] > 0.0)) {
        let y = lo * 2.0;
        let x = hi + y;
        if y == x - hi {
            hi = x;
        }
    }
    hi
}

/// The f32 centroid of the points at `members`.
fn centroid(points: &[[f32; 3]], members: &[usize], partials: &mut Vec<f64>) -> [f32; 3] {
    // The reference multiplies by float(1.0 / count) rather than dividing.
    let inv_count = (1.0 / members.len() as f64) as f32;
    std::array::from_fn(|axis| {
        let sum = exact_sum(
            members.iter().map(|&i| f64::from(points[i][axis])),
            partials,
        ) as f32;
        sum * inv_count
    })
}

/// The member nearest `center` (first, i.e. smallest index, on a tie).
fn nearest_member(points: &[[f32; 3]], members: &[usize], center: &[f32; 3]) -> usize {
    let mut best = members[0];
    let mut best_distance = f32::INFINITY;
    for &i in members {
        // The reference compares f32 sqrt distances, which can merge adjacent squared values.
        let distance = squared_distance(&points[i], center).sqrt();
        if distance < best_distance {
            best_distance = distance;
            best = i;
        }
    }
    best
}

/// Indices of the points kept by [`VoxelMode::NearestToCentroid`] subsampling, one per occupied
/// voxel, ordered by the smallest input index of each voxel.
///
/// # Errors
/// [`CloudError::InvalidVoxelSize`] for a NaN, infinite, zero or negative voxel size;
/// [`CloudError::NonFinitePoint`] for a NaN or infinite coordinate; [`CloudError::InvalidConfig`]
/// when a cell index would overflow. An empty input gives an empty output.
pub fn voxel_subsample_indices(
    points: &[[f32; 3]],
    voxel_size_m: f32,
) -> Result<Vec<usize>, CloudError> {
    let voxels = Voxels::build(points, voxel_size_m)?;
    let mut partials = Vec::new();
    Ok((0..voxels.len())
        .map(|j| {
            let members = voxels.voxel(j);
            if members.len() == 1 {
                members[0]
            } else {
                let center = centroid(points, members, &mut partials);
                nearest_member(points, members, &center)
            }
        })
        .collect())
}

/// Voxel subsampling of bare points, one output point per occupied voxel, ordered by the smallest
/// input index of each voxel.
///
/// # Errors
/// As [`voxel_subsample_indices`].
pub fn voxel_subsample_points(
    points: &[[f32; 3]],
    voxel_size_m: f32,
    mode: VoxelMode,
) -> Result<Vec<[f32; 3]>, CloudError> {
    match mode {
        VoxelMode::NearestToCentroid => Ok(voxel_subsample_indices(points, voxel_size_m)?
            .into_iter()
            .map(|i| points[i])
            .collect()),
        VoxelMode::Centroid => {
            let voxels = Voxels::build(points, voxel_size_m)?;
            let mut partials = Vec::new();
            Ok((0..voxels.len())
                .map(|j| centroid(points, voxels.voxel(j), &mut partials))
                .collect())
        }
    }
}

/// Voxel subsampling of a cloud with its attributes, ordered by the smallest input index of each
/// voxel.
///
/// [`VoxelMode::NearestToCentroid`] copies the kept point's attributes. [`VoxelMode::Centroid`]
/// averages them: normals are summed and renormalised (the voxel's first normal when they cancel),
/// colours are averaged and rounded, intensity is averaged.
///
/// # Errors
/// As [`voxel_subsample_indices`]; [`CloudError::InvalidConfig`] when an attribute does not have one
/// entry per point.
pub fn voxel_subsample(
    cloud: &PointCloud,
    voxel_size_m: f32,
    mode: VoxelMode,
) -> Result<PointCloud, CloudError> {
    let n = cloud.points.len();
    for (name, len) in [
        ("normals", cloud.normals.as_ref().map(Vec::len)),
        ("colors", cloud.colors.as_ref().map(Vec::len)),
        ("intensity", cloud.intensity.as_ref().map(Vec::len)),
    ] {
        if let Some(len) = len.filter(|&len| len != n) {
            return Err(CloudError::InvalidConfig {
                reason: format!("cloud has {n} points but {len} {name}"),
            });
        }
    }
    if mode == VoxelMode::NearestToCentroid {
        return Ok(cloud.select(&voxel_subsample_indices(&cloud.points, voxel_size_m)?));
    }
    let voxels = Voxels::build(&cloud.points, voxel_size_m)?;
    let mut partials = Vec::new();
    let groups: Vec<&[usize]> = (0..voxels.len()).map(|j| voxels.voxel(j)).collect();
    let points = groups
        .iter()
        .map(|members| centroid(&cloud.points, members, &mut partials))
        .collect();
    let normals = cloud.normals.as_deref().map(|normals| {
        groups
            .iter()
            .map(|members| {
                let sum: [f64; 3] = std::array::from_fn(|axis| {
                    exact_sum(
                        members.iter().map(|&i| f64::from(normals[i][axis])),
                        &mut partials,
                    )
                });
                let norm = sum.iter().map(|c| c * c).sum::<f64>().sqrt();
                if norm > 0.0 && norm.is_finite() {
                    sum.map(|c| (c / norm) as f32)
                } else {
                    normals[members[0]]
                }
            })
            .collect()
    });
    let colors = cloud.colors.as_deref().map(|colors| {
        groups
            .iter()
            .map(|members| {
                std::array::from_fn(|channel| {
                    let sum: u64 = members.iter().map(|&i| u64::from(colors[i][channel])).sum();
                    (sum as f64 / members.len() as f64).round() as u8
                })
            })
            .collect()
    });
    let intensity = cloud.intensity.as_deref().map(|intensity| {
        groups
            .iter()
            .map(|members| {
                let sum = exact_sum(
                    members.iter().map(|&i| f64::from(intensity[i])),
                    &mut partials,
                );
                (sum / members.len() as f64) as f32
            })
            .collect()
    });
    Ok(PointCloud {
        points,
        normals,
        colors,
        intensity,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_sum_is_independent_of_order_where_naive_summation_is_not() {
        let values = [1e16, 1.0, -1e16, 1.0, 3.5, -2.25e-10];
        let mut partials = Vec::new();
        let forward = exact_sum(values.iter().copied(), &mut partials);
        let backward = exact_sum(values.iter().rev().copied(), &mut partials);
        assert_eq!(forward.to_bits(), backward.to_bits());
        assert_eq!(forward, 5.5 - 2.25e-10);
        let naive: f64 = values.iter().sum();
        assert_ne!(naive, forward, "the example should defeat naive summation");
    }

    #[test]
    fn voxel_cell_is_the_floor_of_the_scaled_coordinate() {
        assert_eq!(voxel_cell(&[0.0, -0.01, 0.26], 0.25), [0, -1, 1]);
        assert_eq!(voxel_cell(&[-0.25, 0.2499, -0.2501], 0.25), [-1, 0, -2]);
    }
}
