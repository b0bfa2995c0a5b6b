//! The stack-mode multi-stage neighbour pyramid (reference §2.1,
//! `registration_collate_fn_stack_mode` / `precompute_data_stack_mode`) and the neighbour-limit
//! calibration (`calibrate_neighbors_stack_mode`).
//!
//! Stage 0 is the input (already voxelised); stage i > 0 is stage i - 1 voxel-subsampled at
//! `init_voxel_size_m * 2^i`, each cloud separately; the last stage keeps the first
//! `last_stage_max_points` points of each cloud. Neighbour tables index the stacked support
//! `[ref; src]` of their stage; ref queries only search ref support, src queries only src support.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::CloudError;
use crate::grid::RadiusGrid;
use crate::neighbors::{KdTree, Neighbor, check_finite};
use crate::voxel::{VoxelMode, voxel_subsample_points};

/// More stages than this are rejected (each doubles the voxel size; the reference uses 4 or 5).
const MAX_STAGES: usize = 32;

/// Configuration of the stack-mode pyramid. Defaults: 3DMatch (`experiments/*.3dmatch/config.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PyramidConfig {
    /// Number of stages S (3DMatch 4, KITTI 5).
    pub num_stages: usize,
    /// Voxel size of the input (metres; 3DMatch 0.025). Stage i > 0 is subsampled at this times 2^i.
    pub init_voxel_size_m: f32,
    /// Neighbour radius of stage 0 (metres; 3DMatch 0.0625). Stage i uses this times 2^i.
    pub init_radius_m: f32,
    /// Maximum neighbours per row, one per stage (3DMatch demo values [38, 36, 36, 38]).
    pub neighbor_limits: Vec<usize>,
    /// Points kept per cloud at the last stage, the first ones in subsampling order (2000, an SE3ET
    /// addition); `None` keeps all.
    pub last_stage_max_points: Option<usize>,
    /// Subsampling rule (the reference keeps the point nearest the voxel centroid).
    pub subsample_mode: VoxelMode,
}

impl Default for PyramidConfig {
    fn default() -> Self {
        Self::three_dmatch()
    }
}

impl PyramidConfig {
    /// 3DMatch / 3DLoMatch: 4 stages, voxel 0.025 m, radius 0.0625 m, limits [38, 36, 36, 38].
    pub fn three_dmatch() -> Self {
        Self {
            num_stages: 4,
            init_voxel_size_m: 0.025,
            init_radius_m: 0.0625,
            neighbor_limits: vec![38, 36, 36, 38],
            last_stage_max_points: Some(2000),
            subsample_mode: VoxelMode::NearestToCentroid,
        }
    }

    /// KITTI: 5 stages, voxel 0.3 m, radius 1.275 m, with the given (calibrated) neighbour limits.
    pub fn kitti(neighbor_limits: Vec<usize>) -> Self {
        Self {
            num_stages: 5,
            init_voxel_size_m: 0.3,
            init_radius_m: 1.275,
            neighbor_limits,
            last_stage_max_points: Some(2000),
            subsample_mode: VoxelMode::NearestToCentroid,
        }
    }

    /// Voxel size (metres) of `stage`: `init_voxel_size_m * 2^stage`.
    pub fn voxel_size_m(&self, stage: usize) -> f32 {
        self.init_voxel_size_m * 2f32.powi(stage as i32)
    }

    /// Neighbour radius (metres) of `stage`: `init_radius_m * 2^stage`.
    pub fn radius_m(&self, stage: usize) -> f32 {
        self.init_radius_m * 2f32.powi(stage as i32)
    }

    /// Checks the configuration, except `neighbor_limits` when `check_limits` is false.
    fn validate_inner(&self, check_limits: bool) -> Result<(), CloudError> {
        let invalid = |reason: String| Err(CloudError::InvalidConfig { reason });
        if !(1..=MAX_STAGES).contains(&self.num_stages) {
            return invalid(format!(
                "pyramid num_stages {} must be in 1..={MAX_STAGES}",
                self.num_stages
            ));
        }
        if !(self.init_voxel_size_m.is_finite() && self.init_voxel_size_m > 0.0) {
            return Err(CloudError::InvalidVoxelSize {
                voxel_size_m: self.init_voxel_size_m,
            });
        }
        if !(self.init_radius_m.is_finite() && self.init_radius_m > 0.0) {
            return invalid(format!(
                "pyramid init_radius_m {} must be finite and positive",
                self.init_radius_m
            ));
        }
        if !self.radius_m(self.num_stages).is_finite()
            || !self.voxel_size_m(self.num_stages).is_finite()
        {
            return invalid(format!(
                "{} stages overflow the voxel size or radius",
                self.num_stages
            ));
        }
        if self.last_stage_max_points == Some(0) {
            return invalid("pyramid last_stage_max_points must be positive (or None)".into());
        }
        if check_limits {
            if self.neighbor_limits.len() != self.num_stages {
                return invalid(format!(
                    "{} neighbor_limits for {} stages",
                    self.neighbor_limits.len(),
                    self.num_stages
                ));
            }
            if let Some(stage) = self.neighbor_limits.iter().position(|&l| l == 0) {
                return invalid(format!("neighbor_limits[{stage}] is 0"));
            }
        }
        Ok(())
    }

    /// Checks that the configuration can build a pyramid.
    ///
    /// # Errors
    /// [`CloudError::InvalidConfig`] for zero or more than 32 stages, a non-positive radius, a zero limit, a limit
    /// count different from `num_stages` or a zero last-stage cap; [`CloudError::InvalidVoxelSize`]
    /// for a non-positive or non-finite voxel size.
    pub fn validate(&self) -> Result<(), CloudError> {
        self.validate_inner(true)
    }
}

/// A padded neighbour-index table (one row per query), as the reference's `(N, limit)` tensors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NeighborTable {
    /// Number of rows (queries).
    pub num_rows: usize,
    /// Row width: `min(largest neighbour count, limit)` (the reference pads to the largest count,
    /// then truncates to the limit).
    pub num_cols: usize,
    /// Row-major `num_rows * num_cols` indices into the stacked support; padding is `sentinel`.
    pub indices: Vec<usize>,
    /// The padding index: the stacked support length.
    pub sentinel: usize,
}

impl NeighborTable {
    /// Row `i`: neighbours sorted by distance (ties by index), then padding.
    ///
    /// # Panics
    /// If `i >= num_rows`.
    pub fn row(&self, i: usize) -> &[usize] {
        &self.indices[i * self.num_cols..(i + 1) * self.num_cols]
    }

    /// Number of real (non-sentinel) entries in row `i`.
    ///
    /// # Panics
    /// If `i >= num_rows`.
    pub fn valid_count(&self, i: usize) -> usize {
        self.row(i).iter().filter(|&&j| j != self.sentinel).count()
    }
}

/// The multi-stage pyramid of a (ref, src) pair in stack mode.
#[derive(Debug, Clone, PartialEq)]
pub struct Pyramid {
    /// Stacked points `[ref; src]` of every stage.
    pub points: Vec<Vec<[f32; 3]>>,
    /// `[n_ref, n_src]` of every stage.
    pub lengths: Vec<[usize; 2]>,
    /// Per stage i: queries P_i, support P_i, radius r_i, limit_i.
    pub neighbors: Vec<NeighborTable>,
    /// Per stage i < S-1: queries P_{i+1}, support P_i, radius r_i, limit_i.
    pub subsampling: Vec<NeighborTable>,
    /// Per stage i < S-1: queries P_i, support P_{i+1}, radius 2 r_i, limit_{i+1}.
    pub upsampling: Vec<NeighborTable>,
}

impl Pyramid {
    /// Number of stages.
    pub fn num_stages(&self) -> usize {
        self.points.len()
    }

    /// The ref points of `stage`.
    ///
    /// # Panics
    /// If `stage >= num_stages()`.
    pub fn ref_points(&self, stage: usize) -> &[[f32; 3]] {
        &self.points[stage][..self.lengths[stage][0]]
    }

    /// The src points of `stage`.
    ///
    /// # Panics
    /// If `stage >= num_stages()`.
    pub fn src_points(&self, stage: usize) -> &[[f32; 3]] {
        &self.points[stage][self.lengths[stage][0]..]
    }
}

/// The grids of one stage's (ref, src) clouds, as a neighbour search support.
struct Support {
    ref_grid: RadiusGrid,
    src_grid: RadiusGrid,
}

impl Support {
    /// Grids with cells of `radius_m`, the one radius each stage is searched at.
    fn new(
        ref_points: &[[f32; 3]],
        src_points: &[[f32; 3]],
        radius_m: f32,
    ) -> Result<Self, CloudError> {
        let (ref_grid, src_grid) = rayon::join(
            || RadiusGrid::new(ref_points, radius_m),
            || RadiusGrid::new(src_points, radius_m),
        );
        Ok(Self {
            ref_grid: ref_grid?,
            src_grid: src_grid?,
        })
    }

    fn len(&self) -> usize {
        self.ref_grid.len() + self.src_grid.len()
    }
}

/// The (ref, src) points of one stage.
type CloudPair = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// Subsampled point sets of every stage (per cloud), with the last-stage cap applied.
fn stage_points(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    config: &PyramidConfig,
) -> Result<Vec<CloudPair>, CloudError> {
    for (points, what) in [(ref_points, "ref points"), (src_points, "src points")] {
        if points.is_empty() {
            return Err(CloudError::EmptyCloud { what: what.into() });
        }
        check_finite(points, what)?;
    }
    let mut stages: Vec<CloudPair> = Vec::with_capacity(config.num_stages);
    for stage in 0..config.num_stages {
        let (mut r, mut s) = match stages.last() {
            None => (ref_points.to_vec(), src_points.to_vec()),
            Some((prev_ref, prev_src)) => {
                let voxel = config.voxel_size_m(stage);
                let (r, s) = rayon::join(
                    || voxel_subsample_points(prev_ref, voxel, config.subsample_mode),
                    || voxel_subsample_points(prev_src, voxel, config.subsample_mode),
                );
                (r?, s?)
            }
        };
        if stage + 1 == config.num_stages
            && let Some(cap) = config.last_stage_max_points
        {
            r.truncate(cap);
            s.truncate(cap);
        }
        stages.push((r, s));
    }
    Ok(stages)
}

/// Radius neighbours of stacked queries in a stacked support, as the reference `radius_search`
/// (stack mode): ref queries search the ref support and src queries the src support; each row holds
/// the stacked support indices with `d^2 < r^2`, nearest first (ties by index), at most `limit`,
/// padded with the stacked support length to `min(largest count, limit)` columns.
///
/// `queries` and `support` are stacked `[ref; src]` with `[n_ref, n_src]` in `query_lengths` and
/// `support_lengths`.
///
/// # Errors
/// [`CloudError::InvalidConfig`] when a length pair does not add up to its slice, the radius is not
/// positive and finite or the limit is 0; [`CloudError::NonFinitePoint`] for a NaN coordinate.
pub fn radius_neighbor_table(
    queries: &[[f32; 3]],
    query_lengths: [usize; 2],
    support: &[[f32; 3]],
    support_lengths: [usize; 2],
    radius_m: f32,
    limit: usize,
) -> Result<NeighborTable, CloudError> {
    for (what, points, lengths) in [
        ("queries", queries, query_lengths),
        ("support", support, support_lengths),
    ] {
        if lengths[0].checked_add(lengths[1]) != Some(points.len()) {
            return Err(CloudError::InvalidConfig {
                reason: format!(
                    "{what}: lengths {lengths:?} do not add up to {} points",
                    points.len()
                ),
            });
        }
    }
    if !(radius_m.is_finite() && radius_m > 0.0) || limit == 0 {
        return Err(CloudError::InvalidConfig {
            reason: format!(
                "radius {radius_m} m must be finite and positive, limit {limit} positive"
            ),
        });
    }
    check_finite(queries, "radius search queries")?;
    let (q_ref, q_src) = queries.split_at(query_lengths[0]);
    let (s_ref, s_src) = support.split_at(support_lengths[0]);
    let support = Support::new(s_ref, s_src, radius_m)?;
    Ok(radius_table((q_ref, q_src), &support, radius_m, limit))
}

/// Radius neighbours of the stacked queries in the stacked support, ref in ref and src in src,
/// as a padded table.
fn radius_table(
    (ref_queries, src_queries): (&[[f32; 3]], &[[f32; 3]]),
    support: &Support,
    radius_m: f32,
    limit: usize,
) -> NeighborTable {
    let offset = support.ref_grid.len();
    let sentinel = support.len();
    let num_rows = ref_queries.len() + src_queries.len();
    // Rows of `limit` slots first, then compacted to the widest row.
    let mut indices = vec![sentinel; num_rows * limit];
    let counts: Vec<usize> = indices
        .par_chunks_mut(limit)
        .enumerate()
        .map_init(Vec::new, |keys, (row, slots)| {
            let (q, grid, base) = match row.checked_sub(ref_queries.len()) {
                None => (&ref_queries[row], &support.ref_grid, 0),
                Some(i) => (&src_queries[i], &support.src_grid, offset),
            };
            grid.radius_keys(q, radius_m, Some(limit), keys);
            for (slot, key) in slots.iter_mut().zip(keys.iter()) {
                *slot = Neighbor::from_key(*key).index + base;
            }
            keys.len()
        })
        .collect();
    let num_cols = counts.iter().copied().max().unwrap_or(0);
    if num_cols < limit {
        for row in 0..num_rows {
            indices.copy_within(row * limit..row * limit + num_cols, row * num_cols);
        }
        indices.truncate(num_rows * num_cols);
    }
    NeighborTable {
        num_rows,
        num_cols,
        indices,
        sentinel,
    }
}

/// Builds the stack-mode pyramid of a (ref, src) pair (reference `precompute_data_stack_mode`).
///
/// Both clouds must already be voxelised at `init_voxel_size_m` (stage 0 is not subsampled).
///
/// # Errors
/// [`CloudError::EmptyCloud`] if either cloud is empty; [`CloudError::NonFinitePoint`] for a NaN
/// or infinite coordinate; the errors of [`PyramidConfig::validate`].
pub fn build_pyramid(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    config: &PyramidConfig,
) -> Result<Pyramid, CloudError> {
    config.validate()?;
    let stages = stage_points(ref_points, src_points, config)?;
    let supports = stages
        .iter()
        .enumerate()
        .map(|(i, (r, s))| Support::new(r, s, config.radius_m(i)))
        .collect::<Result<Vec<_>, _>>()?;
    let limits = &config.neighbor_limits;
    let mut pyramid = Pyramid {
        points: Vec::with_capacity(stages.len()),
        lengths: Vec::with_capacity(stages.len()),
        neighbors: Vec::with_capacity(stages.len()),
        subsampling: Vec::with_capacity(stages.len() - 1),
        upsampling: Vec::with_capacity(stages.len() - 1),
    };
    for (i, (r, s)) in stages.iter().enumerate() {
        let radius = config.radius_m(i);
        let queries = (r.as_slice(), s.as_slice());
        pyramid
            .neighbors
            .push(radius_table(queries, &supports[i], radius, limits[i]));
        if let Some((next_r, next_s)) = stages.get(i + 1) {
            pyramid.subsampling.push(radius_table(
                (next_r, next_s),
                &supports[i],
                radius,
                limits[i],
            ));
            // 2 r_i is r_{i+1} exactly (powers of two), the radius of the next stage's grids.
            pyramid.upsampling.push(radius_table(
                queries,
                &supports[i + 1],
                2.0 * radius,
                limits[i + 1],
            ));
        }
    }
    for (r, s) in stages {
        pyramid.lengths.push([r.len(), s.len()]);
        let mut stacked = r;
        stacked.extend_from_slice(&s);
        pyramid.points.push(stacked);
    }
    Ok(pyramid)
}

/// Settings of the neighbour-limit calibration (reference `calibrate_neighbors_stack_mode`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Fraction of points whose neighbourhood must fit within the limit (0.8).
    pub keep_ratio: f64,
    /// Stop once every stage has counted more than this many points (2000).
    pub sample_threshold: usize,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            keep_ratio: 0.8,
            sample_threshold: 2000,
        }
    }
}

/// Histogram size and neighbour cap of the calibration: `ceil(4/3 pi (r0 / v0 + 1)^3)` (180 for
/// 3DMatch, 607 for KITTI).
pub fn hist_size(config: &PyramidConfig) -> usize {
    let ratio = f64::from(config.init_radius_m) / f64::from(config.init_voxel_size_m) + 1.0;
    (4.0 / 3.0 * std::f64::consts::PI * ratio.powi(3)).ceil() as usize
}

/// Neighbour limits calibrated on (ref, src) pairs, as the reference: every stage's `neighbors`
/// table is built with limit `hist_n` ([`hist_size`]); the valid counts of its rows go into a
/// histogram of `hist_n` bins (a count of exactly `hist_n` falls outside, as `np.bincount(...)[:hist_n]`);
/// pairs are consumed until every stage has counted more than `sample_threshold` points; the limit
/// of a stage is the number of bins whose cumulative count is below `keep_ratio` times the total.
///
/// `config.neighbor_limits` is ignored.
///
/// # Errors
/// [`CloudError::NoCalibrationData`] if `pairs` is empty; [`CloudError::InvalidConfig`] for a
/// `keep_ratio` outside (0, 1] and the errors of [`build_pyramid`] (except the limit checks).
pub fn calibrate_neighbor_limits<I, R, S>(
    pairs: I,
    config: &PyramidConfig,
    calibration: &CalibrationConfig,
) -> Result<Vec<usize>, CloudError>
where
    I: IntoIterator<Item = (R, S)>,
    R: AsRef<[[f32; 3]]>,
    S: AsRef<[[f32; 3]]>,
{
    config.validate_inner(false)?;
    if !(calibration.keep_ratio > 0.0 && calibration.keep_ratio <= 1.0) {
        return Err(CloudError::InvalidConfig {
            reason: format!(
                "calibration keep_ratio {} must be in (0, 1]",
                calibration.keep_ratio
            ),
        });
    }
    let hist_n = hist_size(config);
    let mut hists = vec![vec![0u64; hist_n]; config.num_stages];
    let mut num_pairs = 0usize;
    for (ref_points, src_points) in pairs {
        num_pairs += 1;
        let stages = stage_points(ref_points.as_ref(), src_points.as_ref(), config)?;
        for (i, (r, s)) in stages.iter().enumerate() {
            let radius = config.radius_m(i);
            let counts: Vec<usize> = [r, s]
                .into_par_iter()
                .map(|points| -> Result<Vec<usize>, CloudError> {
                    let tree = KdTree::new(points)?;
                    Ok(points
                        .par_iter()
                        .map(|q| tree.radius_count(q, radius).min(hist_n))
                        .collect())
                })
                .collect::<Result<Vec<_>, _>>()?
                .concat();
            for c in counts {
                if c < hist_n {
                    hists[i][c] += 1;
                }
            }
        }
        let min_total = hists
            .iter()
            .map(|h| h.iter().sum::<u64>())
            .min()
            .unwrap_or(0);
        if min_total > calibration.sample_threshold as u64 {
            break;
        }
    }
    if num_pairs == 0 {
        return Err(CloudError::NoCalibrationData);
    }
    Ok(hists
        .iter()
        .map(|hist| {
            let total = hist.iter().sum::<u64>() as f64;
            let mut cumulative = 0u64;
            hist.iter()
                .filter(|&&h| {
                    cumulative += h;
                    (cumulative as f64) < calibration.keep_ratio * total
                })
                .count()
        })
        .collect())
}
