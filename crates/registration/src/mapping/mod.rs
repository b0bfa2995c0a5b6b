//! Many scans into one map: pairwise registrations on neighbouring scans and on loop closures,
//! one pose graph over all of them with the wrong ones rejected, then every scan's pose and the
//! merged cloud (`se3et map`, `se3et.register_sequence`).
//!
//! 1. Sequence edges: every scan registered onto each of the `window` scans before it
//!    (consecutive scans of a sequence overlap most).
//! 2. A first pose graph over the usable edges ([`crate::pose_graph::optimize`]: a spanning tree
//!    of the most trusted edges, then a robust least-squares fit that drops the edges its loops
//!    contradict).
//! 3. Bridges: scans the graph could not place (a sequence that starts elsewhere, a gap no
//!    neighbour spans) are paired with placed ones, a few of each group evenly spread. A bridge
//!    has no loop to check it, and pairs that may not overlap give confident wrong answers, so
//!    a group joins the map only through bridges that agree with another of its bridges on
//!    where the group lies; then the graph is solved again.
//! 4. Loop closures: pairs not yet registered whose clouds, placed by step 2, overlap by at least
//!    `loop_min_overlap`, most overlapping first, at most `loop_pairs_per_scan` per scan.
//! 5. The final pose graph over every usable edge.
//! 6. The merged map: every placed scan moved into the anchor's frame, concatenated and
//!    voxel-subsampled ([`merged_map`]).
//!
//! An edge is usable when its registration succeeded and is `reliable` (or, with a positive
//! `unreliable_weight`, with that weight). The anchor, whose frame the map is in, is the first
//! scan of the largest group of scans joined by usable edges.

use nalgebra::Isometry3;
use se3et_cloud::PointCloud;
use se3et_cloud::neighbors::KdTree;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample, voxel_subsample_points};
use se3et_geometry::se3;
use serde::{Deserialize, Serialize};

use crate::cycles::{CycleConfig, PoseEdge, cycle_votes};
use crate::error::RegistrationError;
use crate::pipeline::RegistrationResult;
use crate::pose_graph::{
    GraphEdge, PoseGraphConfig, PoseGraphSolution, optimize, spanning_tree_poses,
};

/// Settings of [`build_map`]; distances are multiples of the pairwise registrations' voxel (the
/// median `voxel_size_m` of the sequence edges), so they follow the clouds' units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// Each scan is registered onto this many scans before it (step 1). Default 2.
    pub window: usize,
    /// Scans of each unplaced group, and of the placed ones, paired to join the group to the
    /// map (step 3; evenly spread; every pair between the two picks); 0 turns bridging off.
    /// Default 4.
    pub bridge_scans: usize,
    /// Look for loop closures (step 4). Default true.
    pub loop_closures: bool,
    /// Least overlap of a loop-closure candidate: the share of the smaller cloud's points (at
    /// `overlap_voxels`) within one such voxel of the other cloud. Default 0.3.
    pub loop_min_overlap: f64,
    /// Loop closures registered, per scan. Default 2.
    pub loop_pairs_per_scan: f64,
    /// Voxel of the overlap estimate, in pairwise voxels. Default 4.
    pub overlap_voxels: f64,
    /// Weight of an unreliable pairwise answer in the pose graph; 0 leaves such answers out, so
    /// a scan joined only by them is reported as not placed. Default 0.
    pub unreliable_weight: f64,
    /// Standard deviation of an edge's rotation, degrees. Default 3 (right pairwise answers of
    /// 3DMatch fragments are off by up to ~5°; wrong ones by tens of degrees).
    pub rotation_sigma_deg: f64,
    /// Standard deviation of an edge's translation, in pairwise voxels. Default 2.
    pub translation_sigma_voxels: f64,
    /// An edge whose residual exceeds this many standard deviations is rejected. Default 3.
    pub outlier_sigmas: f64,
    /// Voxel of the merged map, in pairwise voxels. Default 1.
    pub map_voxels: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            window: 2,
            bridge_scans: 4,
            loop_closures: true,
            loop_min_overlap: 0.3,
            loop_pairs_per_scan: 2.0,
            overlap_voxels: 4.0,
            unreliable_weight: 0.0,
            rotation_sigma_deg: 3.0,
            translation_sigma_voxels: 2.0,
            outlier_sigmas: 3.0,
            map_voxels: 1.0,
        }
    }
}

impl MapConfig {
    fn validate(&self) -> Result<(), RegistrationError> {
        let invalid = |field, reason: String| RegistrationError::InvalidConfig { field, reason };
        if self.window == 0 {
            return Err(invalid("window", "must be at least 1".into()));
        }
        for (field, value) in [
            ("loop_pairs_per_scan", self.loop_pairs_per_scan),
            ("unreliable_weight", self.unreliable_weight),
        ] {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(invalid(
                    field,
                    format!("must be >= 0 and finite, got {value}"),
                ));
            }
        }
        if !(self.loop_min_overlap > 0.0 && self.loop_min_overlap <= 1.0) {
            return Err(invalid(
                "loop_min_overlap",
                format!("must be in (0, 1], got {}", self.loop_min_overlap),
            ));
        }
        for (field, value) in [
            ("overlap_voxels", self.overlap_voxels),
            ("rotation_sigma_deg", self.rotation_sigma_deg),
            ("translation_sigma_voxels", self.translation_sigma_voxels),
            ("outlier_sigmas", self.outlier_sigmas),
            ("map_voxels", self.map_voxels),
        ] {
            if !(value > 0.0 && value.is_finite()) {
                return Err(invalid(
                    field,
                    format!("must be positive and finite, got {value}"),
                ));
            }
        }
        Ok(())
    }
}

/// Registers one scan onto another for [`build_map`] (the caller's method: `auto`, FPFH, the
/// network). `Err` is a failed pair, recorded and left out of the graph.
pub trait PairRegistrar {
    /// `p_ref = ref_from_src · p_src` for scans `ref_index` and `src_index`.
    fn register(
        &mut self,
        ref_index: usize,
        src_index: usize,
        ref_: &PointCloud,
        src: &PointCloud,
    ) -> Result<RegistrationResult, String>;
}

/// Any closure of the same shape registers pairs.
impl<F> PairRegistrar for F
where
    F: FnMut(usize, usize, &PointCloud, &PointCloud) -> Result<RegistrationResult, String>,
{
    fn register(
        &mut self,
        ref_index: usize,
        src_index: usize,
        ref_: &PointCloud,
        src: &PointCloud,
    ) -> Result<RegistrationResult, String> {
        self(ref_index, src_index, ref_, src)
    }
}

/// What [`build_map`] reports while it works (a progress bar, a stop flag).
pub trait MapObserver {
    /// A stage starts with `total` pairs to register (`"sequence"`, `"loops"`).
    fn stage(&mut self, _name: &str, _total: usize) {}
    /// One pair of the current stage is done.
    fn pair_done(&mut self, _edge: &MapEdge) {}
}

/// An observer that reports nothing.
impl MapObserver for () {}

/// Why a pair was registered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeKind {
    /// Scans at most `window` apart in the sequence.
    Sequence,
    /// A bridge: a scan the sequence edges left unplaced, paired with a placed one.
    Bridge,
    /// A loop closure: scans far apart in the sequence whose placed clouds overlap.
    Loop,
}

/// One registered pair and what the pose graph made of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapEdge {
    /// The reference scan.
    pub ref_scan: usize,
    /// The source scan.
    pub src_scan: usize,
    /// Why it was registered.
    pub kind: EdgeKind,
    /// The pairwise answer (without its correspondences), or why there is none.
    pub result: Result<RegistrationResult, String>,
    /// Its weight in the pose graph (0: not used).
    pub weight: f64,
    /// Kept by the final pose graph.
    pub inlier: bool,
    /// Its residual at the final poses, in standard deviations (`None` when not used).
    pub residual_sigmas: Option<f64>,
}

/// What [`build_map`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceMap {
    /// Pose of every scan in the anchor's frame, `p_map = map_from_scan[i] · p_scan`; `None` for
    /// a scan that no kept edge joins to the anchor.
    pub map_from_scan: Vec<Option<Isometry3<f64>>>,
    /// The scan whose frame the map is in.
    pub anchor: usize,
    /// Every registered pair, sequence edges first, in the order they were registered.
    pub edges: Vec<MapEdge>,
    /// The poses that chaining the consecutive pairwise answers alone gives (scan 0's frame; a
    /// scan after a failed pair is `None`): what the pose graph is measured against.
    pub chained: Vec<Option<Isometry3<f64>>>,
    /// The pairwise registrations' voxel, which the settings are multiples of.
    pub voxel_size: f64,
}

/// Registers a sequence of scans into one frame (module documentation).
///
/// # Errors
/// [`RegistrationError::InvalidConfig`] for a bad setting or fewer than two scans;
/// [`RegistrationError::Pipeline`] when no pairwise registration succeeds.
pub fn build_map(
    scans: &[PointCloud],
    registrar: &mut dyn PairRegistrar,
    config: &MapConfig,
    observer: &mut dyn MapObserver,
) -> Result<SequenceMap, RegistrationError> {
    config.validate()?;
    let n = scans.len();
    if n < 2 {
        return Err(RegistrationError::InvalidConfig {
            field: "scans",
            reason: format!("a map needs at least two scans, got {n}"),
        });
    }
    let mut edges = Vec::new();
    let mut register = |pairs: &[(usize, usize)],
                        kind: EdgeKind,
                        name: &str,
                        edges: &mut Vec<MapEdge>,
                        observer: &mut dyn MapObserver| {
        observer.stage(name, pairs.len());
        for &(r, s) in pairs {
            let result = registrar
                .register(r, s, &scans[r], &scans[s])
                .map(|mut result| {
                    result.correspondences = None;
                    result
                });
            let weight = match &result {
                Ok(result) if result.reliable => 1.0,
                Ok(_) => config.unreliable_weight,
                Err(_) => 0.0,
            };
            edges.push(MapEdge {
                ref_scan: r,
                src_scan: s,
                kind,
                result,
                weight,
                inlier: false,
                residual_sigmas: None,
            });
            observer.pair_done(edges.last().expect("just pushed"));
        }
    };

    // 1. Sequence edges.
    let sequence: Vec<(usize, usize)> = (1..n)
        .flat_map(|s| (s.saturating_sub(config.window)..s).map(move |r| (r, s)))
        .collect();
    register(
        &sequence,
        EdgeKind::Sequence,
        "sequence",
        &mut edges,
        observer,
    );
    let voxel_size = median_voxel(&edges).ok_or_else(|| RegistrationError::Pipeline {
        stage: "map",
        reason: "no pair of neighbouring scans could be registered".into(),
    })?;
    let graph = PoseGraphConfig {
        rotation_sigma_deg: config.rotation_sigma_deg,
        translation_sigma: config.translation_sigma_voxels * voxel_size,
        outlier_sigmas: config.outlier_sigmas,
        ..PoseGraphConfig::default()
    };

    // 2. The first pose graph.
    // A loop of three edges closes within the outlier bound of its three errors added up.
    let loop_sigmas = config.outlier_sigmas * 3f64.sqrt();
    let cycles = CycleConfig {
        rotation_deg: loop_sigmas * config.rotation_sigma_deg,
        translation_m: loop_sigmas * graph.translation_sigma,
    };
    let mut solution = solve(n, &mut edges, &graph, &cycles)?;

    // 3. Bridges.
    let bridges = bridge_candidates(n, &edges, &solution, config.bridge_scans);
    if !bridges.is_empty() {
        register(&bridges, EdgeKind::Bridge, "bridges", &mut edges, observer);
        confirm_bridges(n, &mut edges, &solution, &cycles)?;
        solution = solve(n, &mut edges, &graph, &cycles)?;
    }

    // 4. Loop closures.
    if config.loop_closures {
        let loops = loop_candidates(scans, &edges, &solution, voxel_size, config)?;
        register(&loops, EdgeKind::Loop, "loops", &mut edges, observer);
        // 5. The final pose graph.
        solution = solve(n, &mut edges, &graph, &cycles)?;
    }

    Ok(SequenceMap {
        map_from_scan: solution.poses(),
        anchor: solution.anchor,
        chained: chain(n, &edges),
        edges,
        voxel_size,
    })
}

/// A pose graph's answer with the anchor it was solved from.
struct Solved {
    anchor: usize,
    graph: PoseGraphSolution,
}

impl Solved {
    fn poses(&self) -> Vec<Option<Isometry3<f64>>> {
        self.graph
            .world_from_scan
            .iter()
            .zip(&self.graph.connected)
            .map(|(pose, &placed)| placed.then_some(*pose))
            .collect()
    }
}

/// The pose graph over the usable edges; marks each edge's inlier flag and residual.
fn solve(
    n: usize,
    edges: &mut [MapEdge],
    config: &PoseGraphConfig,
    cycles: &CycleConfig,
) -> Result<Solved, RegistrationError> {
    let used: Vec<usize> = (0..edges.len())
        .filter(|&k| edges[k].weight > 0.0)
        .collect();
    let mut graph_edges: Vec<GraphEdge> = used.iter().map(|&k| graph_edge(&edges[k])).collect();
    // Trust from the loops of three: an edge that closes its loops starts the fit, one that
    // breaks them (or an unreliable answer) is used only where nothing else reaches.
    let pose_edges: Vec<PoseEdge> = graph_edges.iter().map(|g| g.edge).collect();
    let votes = cycle_votes(&pose_edges, cycles)?;
    for (g, v) in graph_edges.iter_mut().zip(&votes) {
        g.trust = g.weight * (1 + v.closed) as f64 / (1 + v.broken) as f64;
    }
    let anchor = largest_group_anchor(n, &graph_edges);
    let graph = optimize(n, &graph_edges, anchor, config)?;
    for e in edges.iter_mut() {
        e.inlier = false;
        e.residual_sigmas = None;
    }
    for (j, &k) in used.iter().enumerate() {
        edges[k].inlier = graph.inlier[j];
        edges[k].residual_sigmas = Some(graph.residual_sigmas[j]);
    }
    Ok(Solved { anchor, graph })
}

/// A used edge in the pose graph, trusted 1 until its loops say otherwise.
fn graph_edge(e: &MapEdge) -> GraphEdge {
    let pose = e.result.as_ref().expect("used edges have a result");
    GraphEdge {
        edge: PoseEdge {
            a: e.ref_scan,
            b: e.src_scan,
            a_from_b: pose.ref_from_src,
        },
        weight: e.weight,
        trust: 1.0,
    }
}

/// The group of every scan joined by `pairs`: the lowest scan index of its group.
fn groups(n: usize, pairs: impl Iterator<Item = (usize, usize)>) -> Vec<usize> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for (a, b) in pairs {
        let (a, b) = (root(&mut parent, a), root(&mut parent, b));
        parent[a.max(b)] = a.min(b);
    }
    (0..n).map(|i| root(&mut parent, i)).collect()
}

/// The first scan of the largest group joined by `edges` (lowest index on a tie).
fn largest_group_anchor(n: usize, edges: &[GraphEdge]) -> usize {
    let group = groups(n, edges.iter().map(|e| (e.edge.a, e.edge.b)));
    let mut size = vec![0_usize; n];
    for &g in &group {
        size[g] += 1;
    }
    // Groups are named by their lowest index, so the first maximum is the lowest first scan.
    (0..n).fold(0, |best, i| if size[i] > size[best] { i } else { best })
}

/// Up to `k` of `items`, evenly spread, first and last included.
fn spread(items: &[usize], k: usize) -> Vec<usize> {
    if items.len() <= k {
        return items.to_vec();
    }
    let mut out: Vec<usize> = (0..k)
        .map(|j| items[j * (items.len() - 1) / (k - 1).max(1)])
        .collect();
    out.dedup();
    out
}

/// Keeps (weight > 0) only the bridges that another bridge of the same group confirms: both
/// put the group's first scan at the same pose in the map, within the loop thresholds, the
/// group's own poses taken from its spanning tree.
fn confirm_bridges(
    n: usize,
    edges: &mut [MapEdge],
    solution: &Solved,
    cycles: &CycleConfig,
) -> Result<(), RegistrationError> {
    let placed = solution.poses();
    let joining: Vec<usize> = (0..edges.len())
        .filter(|&k| edges[k].kind != EdgeKind::Bridge && edges[k].weight > 0.0)
        .collect();
    let graph_edges: Vec<GraphEdge> = joining.iter().map(|&k| graph_edge(&edges[k])).collect();
    let group = groups(n, graph_edges.iter().map(|g| (g.edge.a, g.edge.b)));
    // Per bridge: (group, the pose of the group's first scan in the map that it implies).
    let mut implied: Vec<(usize, usize, Isometry3<f64>)> = Vec::new();
    let mut trees: std::collections::BTreeMap<usize, Vec<Isometry3<f64>>> = Default::default();
    for (k, e) in edges.iter().enumerate() {
        if e.kind != EdgeKind::Bridge || e.weight <= 0.0 {
            continue;
        }
        let ref_from_src = e
            .result
            .as_ref()
            .expect("used edges have a result")
            .ref_from_src;
        let (target, member, target_from_member) = match placed[e.ref_scan] {
            Some(_) => (e.ref_scan, e.src_scan, ref_from_src),
            None => (e.src_scan, e.ref_scan, ref_from_src.inverse()),
        };
        let (Some(map_from_target), None) = (placed[target], placed[member]) else {
            continue;
        };
        let root = group[member];
        if let std::collections::btree_map::Entry::Vacant(slot) = trees.entry(root) {
            slot.insert(spanning_tree_poses(n, &graph_edges, root)?.0);
        }
        let root_from_member = trees[&root][member];
        implied.push((
            k,
            root,
            map_from_target * target_from_member * root_from_member.inverse(),
        ));
    }
    for (k, root, pose) in &implied {
        let confirmed = implied.iter().any(|(j, other_root, other)| {
            j != k && other_root == root && {
                let gap = pose.inverse() * other;
                gap.rotation.angle().to_degrees() <= cycles.rotation_deg
                    && gap.translation.vector.norm() <= cycles.translation_m
            }
        });
        if !confirmed {
            edges[*k].weight = 0.0;
        }
    }
    Ok(())
}

/// The pairs registered so far, each as (lower scan, higher scan).
fn registered_pairs(edges: &[MapEdge]) -> std::collections::BTreeSet<(usize, usize)> {
    edges
        .iter()
        .map(|e| (e.ref_scan.min(e.src_scan), e.ref_scan.max(e.src_scan)))
        .collect()
}

/// Step 3's pairs: for each group of unplaced scans (joined among themselves by usable edges),
/// `k` of its scans against `k` placed ones, not registered before.
fn bridge_candidates(
    n: usize,
    edges: &[MapEdge],
    solution: &Solved,
    k: usize,
) -> Vec<(usize, usize)> {
    let placed: Vec<usize> = (0..n).filter(|&i| solution.graph.connected[i]).collect();
    if k == 0 || placed.len() == n {
        return Vec::new();
    }
    let group = groups(
        n,
        edges
            .iter()
            .filter(|e| e.weight > 0.0)
            .map(|e| (e.ref_scan, e.src_scan)),
    );
    let registered = registered_pairs(edges);
    let targets = spread(&placed, k);
    let mut pairs = Vec::new();
    let mut roots: Vec<usize> = (0..n)
        .filter(|&i| !solution.graph.connected[i])
        .map(|i| group[i])
        .collect();
    roots.sort_unstable();
    roots.dedup();
    for root in roots {
        let members: Vec<usize> = (0..n)
            .filter(|&i| group[i] == root && !solution.graph.connected[i])
            .collect();
        for &m in &spread(&members, k) {
            for &t in &targets {
                let pair = (m.min(t), m.max(t));
                if !registered.contains(&pair) {
                    pairs.push(pair);
                }
            }
        }
    }
    pairs
}

fn median_voxel(edges: &[MapEdge]) -> Option<f64> {
    let mut voxels: Vec<f64> = edges
        .iter()
        .filter_map(|e| e.result.as_ref().ok())
        .map(|r| r.voxel_size_m)
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    voxels.sort_by(f64::total_cmp);
    voxels.get(voxels.len() / 2).copied()
}

/// Step 3's pairs: placed scans far apart in the sequence whose clouds overlap, most first.
fn loop_candidates(
    scans: &[PointCloud],
    edges: &[MapEdge],
    solution: &Solved,
    voxel_size: f64,
    config: &MapConfig,
) -> Result<Vec<(usize, usize)>, RegistrationError> {
    let cell = (config.overlap_voxels * voxel_size) as f32;
    let poses = solution.poses();
    // Each placed scan, coarsely subsampled, in the map frame.
    let mut placed = Vec::new();
    for (i, pose) in poses.iter().enumerate() {
        if let Some(pose) = pose {
            let coarse = voxel_subsample_points(&scans[i].points, cell, VoxelMode::Centroid)
                .map_err(cloud_error)?;
            let points = se3::transform_points(pose, &coarse);
            let tree = KdTree::new(&points).map_err(cloud_error)?;
            placed.push((i, tree));
        }
    }
    let registered = registered_pairs(edges);
    let radius_sq = cell * cell;
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    for (x, (i, tree_i)) in placed.iter().enumerate() {
        for (j, tree_j) in &placed[x + 1..] {
            if j - i <= config.window || registered.contains(&(*i, *j)) {
                continue;
            }
            let (small, large) = if tree_i.len() <= tree_j.len() {
                (tree_i, tree_j)
            } else {
                (tree_j, tree_i)
            };
            let near = small
                .points()
                .iter()
                .filter(|p| {
                    large
                        .nearest(p)
                        .is_some_and(|nb| nb.distance_sq <= radius_sq)
                })
                .count();
            let overlap = near as f64 / small.len().max(1) as f64;
            if overlap >= config.loop_min_overlap {
                candidates.push((overlap, *i, *j));
            }
        }
    }
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let budget = (config.loop_pairs_per_scan * scans.len() as f64).round() as usize;
    Ok(candidates
        .into_iter()
        .take(budget)
        .map(|(_, i, j)| (i, j))
        .collect())
}

/// The poses of chaining the consecutive answers from scan 0, whatever their reliability.
fn chain(n: usize, edges: &[MapEdge]) -> Vec<Option<Isometry3<f64>>> {
    let mut out = vec![Some(Isometry3::identity())];
    for s in 1..n {
        let step = edges
            .iter()
            .find(|e| e.ref_scan + 1 == s && e.src_scan == s)
            .and_then(|e| e.result.as_ref().ok())
            .map(|r| r.ref_from_src);
        let previous = out[s - 1];
        out.push(previous.zip(step).map(|(p, step)| p * step));
    }
    out
}

/// Every placed scan moved by its pose, concatenated and subsampled at `voxel_size` (centroid of
/// each voxel: the scans' overlapping surfaces are averaged, not stacked).
///
/// # Errors
/// [`RegistrationError::LengthMismatch`] when `poses` and `scans` differ in length; a bad voxel size.
pub fn merged_map(
    scans: &[PointCloud],
    poses: &[Option<Isometry3<f64>>],
    voxel_size: f64,
) -> Result<PointCloud, RegistrationError> {
    if scans.len() != poses.len() {
        return Err(RegistrationError::LengthMismatch {
            what: "scans and poses",
            left: scans.len(),
            right: poses.len(),
        });
    }
    let cell = voxel_size as f32;
    let mut points = Vec::new();
    for (scan, pose) in scans.iter().zip(poses) {
        if let Some(pose) = pose {
            // Each scan subsampled on the map's grid first: the concatenation stays small, and
            // the scans' points of one cell merge into one.
            let moved = se3::transform_points(pose, &scan.points);
            points.extend(
                voxel_subsample_points(&moved, cell, VoxelMode::Centroid).map_err(cloud_error)?,
            );
        }
    }
    voxel_subsample(&PointCloud::from_points(points), cell, VoxelMode::Centroid)
        .map_err(cloud_error)
}

fn cloud_error(e: se3et_cloud::CloudError) -> RegistrationError {
    RegistrationError::Pipeline {
        stage: "map",
        reason: e.to_string(),
    }
}

/// Per scan, whether its estimated pose (relative to `anchor`'s) is within `max_rre_deg` and
/// `max_rte` of the true one, `truth[i]` being scan `i`'s pose in any common frame (the
/// fragments' `.info.txt`): the measure of a map against ground truth. The anchor itself counts
/// as placed when it has a pose; a scan without one is not placed.
pub fn placed_within(
    estimate: &[Option<Isometry3<f64>>],
    anchor: usize,
    truth: &[Isometry3<f64>],
    max_rre_deg: f64,
    max_rte: f64,
) -> Vec<bool> {
    let Some(anchor_estimate) = estimate.get(anchor).copied().flatten() else {
        return vec![false; estimate.len()];
    };
    let anchor_from_world = truth[anchor].inverse();
    estimate
        .iter()
        .zip(truth)
        .map(|(est, true_pose)| {
            est.is_some_and(|est| {
                let est = anchor_estimate.inverse() * est;
                let gt = anchor_from_world * true_pose;
                se3::isometry_rotation_error_deg(&est, &gt) <= max_rre_deg
                    && se3::translation_error(&est, &gt) <= max_rte
            })
        })
        .collect()
}

#[cfg(test)]
mod tests;
