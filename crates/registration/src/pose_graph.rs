//! The pose graph of many scans of one scene: pairwise poses ([`PoseEdge`]) between scans are
//! joined into one pose per scan in the frame of an anchor scan, with wrong pairwise poses found
//! and dropped on the way (the global optimisation of Choi, Zhou, Koltun 2015, "Robust
//! reconstruction of indoor scenes", which Open3D's pose-graph optimisation follows).
//!
//! [`optimize`] works in five steps:
//! 1. Validate the config and the edges (indices in range, no self-edge, positive finite
//!    weights, non-negative finite trusts, finite poses). Several edges on one pair are allowed.
//! 2. Initial poses from a spanning tree of the most trusted edges grown from the anchor
//!    ([`spanning_tree_poses`]).
//! 3. Robust solve: iteratively reweighted Gauss-Newton under the Geman–McClure kernel: an edge
//!    with whitened residual `r` weighs `weight · (μ / (μ + r²))²` with `μ = outlier_sigmas²`,
//!    which is the line process of Choi et al. The unknowns are the poses of the non-anchor scans reachable from the anchor (the others
//!    would make the system singular), each perturbed as `R ← exp(φ)·R`, `t ← t + ρ`. Levenberg
//!    damping (λ = 1e-6 of the diagonal, ×10 on a rejected step) keeps only steps that lower the
//!    cost, so it cannot diverge.
//! 4. Outliers: an edge whose whitened residual exceeds `outlier_sigmas` at the robust optimum
//!    is dropped, and so is one between scans not joined to the anchor (nothing to judge it by).
//! 5. Final solve: plain weighted Gauss-Newton over the inlier edges, from step 3's poses; then
//!    `connected` is reachability from the anchor through inlier edges, and every edge's
//!    residual is recomputed at the final poses.
//!
//! The residual of an edge `(a, b, Z = a_from_b)` at world poses `(R_a, t_a)`, `(R_b, t_b)` is
//! `r_R = log(R_Zᵀ R_aᵀ R_b) / σ_R` and `r_t = (R_aᵀ (t_b − t_a) − t_Z) / σ_t`. The normal
//! equations are solved densely: 6·(N−1) unknowns, so the 60 fragments of a 3DMatch scene solve
//! in milliseconds; beyond about 1000 scans (a 6000² matrix, 290 MB) a sparse solver is needed.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::cycles::PoseEdge;
use crate::error::RegistrationError;

/// Largest update (radians or the clouds' units) at which Gauss-Newton stops.
const STEP_TOLERANCE: f64 = 1e-10;

/// Settings of [`optimize`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseGraphConfig {
    /// Standard deviation of an edge's rotation, degrees (default 2.0).
    pub rotation_sigma_deg: f64,
    /// Standard deviation of an edge's translation, in the clouds' units (default 0.05: metres
    /// for metric scans; callers with other units scale it).
    pub translation_sigma: f64,
    /// An edge whose whitened residual (sqrt of (rot_err/sigma_r)^2 + (trans_err/sigma_t)^2)
    /// exceeds this at the robust optimum is an outlier and is dropped (default 3.0).
    pub outlier_sigmas: f64,
    /// Gauss-Newton iterations per solve (default 100); stops earlier when the largest update is
    /// below 1e-10.
    pub max_iterations: usize,
}

impl Default for PoseGraphConfig {
    fn default() -> Self {
        Self {
            rotation_sigma_deg: 2.0,
            translation_sigma: 0.05,
            outlier_sigmas: 3.0,
            max_iterations: 100,
        }
    }
}

/// One measured relative pose with a confidence weight (> 0, finite; 1 for an ordinary edge)
/// and a trust (≥ 0, finite; 1 when nothing is known).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphEdge {
    /// The relative pose: `p_a = a_from_b · p_b`.
    pub edge: PoseEdge,
    /// Confidence: multiplies the edge's squared residual, and orders the spanning tree among
    /// edges of equal trust.
    pub weight: f64,
    /// How much the edge is believed right (e.g. from the loops it closes and breaks,
    /// [`crate::cycles`]): the spanning tree that initialises the fit takes the most trusted
    /// edges first, so one wrong edge does not start the fit far from the answer. Not a weight
    /// of the fit.
    pub trust: f64,
}

/// The optimised graph.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseGraphSolution {
    /// Pose of every scan in the anchor's frame (the anchor's is the identity):
    /// p_world = world_from_scan[i] · p_scan.
    pub world_from_scan: Vec<Isometry3<f64>>,
    /// Per scan: joined to the anchor through inlier edges (false: its pose means nothing, it
    /// stays at its initial value).
    pub connected: Vec<bool>,
    /// Per edge (same order as the input): kept as an inlier.
    pub inlier: Vec<bool>,
    /// Per edge: whitened residual at the final poses.
    pub residual_sigmas: Vec<f64>,
    /// Gauss-Newton iterations run in all.
    pub iterations: usize,
}

fn invalid(field: &'static str, reason: String) -> Result<(), RegistrationError> {
    Err(RegistrationError::InvalidConfig { field, reason })
}

fn validate_config(config: &PoseGraphConfig) -> Result<(), RegistrationError> {
    for (field, value) in [
        ("rotation_sigma_deg", config.rotation_sigma_deg),
        ("translation_sigma", config.translation_sigma),
        ("outlier_sigmas", config.outlier_sigmas),
    ] {
        if !(value > 0.0 && value.is_finite()) {
            return invalid(field, format!("must be positive and finite, got {value}"));
        }
    }
    if config.max_iterations == 0 {
        return invalid("max_iterations", "must be at least 1".to_owned());
    }
    Ok(())
}

fn validate_graph(
    num_scans: usize,
    edges: &[GraphEdge],
    anchor: usize,
) -> Result<(), RegistrationError> {
    let out_of_range = |what, index| {
        let len = num_scans;
        Err(RegistrationError::IndexOutOfRange { what, index, len })
    };
    if anchor >= num_scans {
        return out_of_range("anchor", anchor);
    }
    for (k, g) in edges.iter().enumerate() {
        let e = &g.edge;
        if let Some(&index) = [e.a, e.b].iter().find(|&&i| i >= num_scans) {
            return out_of_range("edges", index);
        }
        if e.a == e.b {
            return invalid("edges", format!("edge {k} joins scan {} to itself", e.a));
        }
        if !(g.weight > 0.0 && g.weight.is_finite()) {
            let reason = format!("edge {k}: must be positive and finite, got {}", g.weight);
            return invalid("weight", reason);
        }
        if !(g.trust >= 0.0 && g.trust.is_finite()) {
            let reason = format!("edge {k}: must be >= 0 and finite, got {}", g.trust);
            return invalid("trust", reason);
        }
        let (t, q) = (&e.a_from_b.translation.vector, &e.a_from_b.rotation.coords);
        if !t.iter().chain(q.iter()).all(|x| x.is_finite()) {
            let (what, index) = ("edges", k);
            return Err(RegistrationError::NonFinite { what, index });
        }
    }
    Ok(())
}

/// Initial poses from a maximum spanning tree of `edges` grown from `anchor` (Prim: most
/// trusted first, then heaviest, then lowest index, for determinism): each scan's pose is its tree parent's composed with
/// the edge. Unreached scans get the identity and `false`.
///
/// # Errors
/// As [`optimize`], less the config checks.
pub fn spanning_tree_poses(
    num_scans: usize,
    edges: &[GraphEdge],
    anchor: usize,
) -> Result<(Vec<Isometry3<f64>>, Vec<bool>), RegistrationError> {
    validate_graph(num_scans, edges, anchor)?;
    let mut incident = vec![Vec::new(); num_scans];
    for (k, g) in edges.iter().enumerate() {
        incident[g.edge.a].push(k);
        incident[g.edge.b].push(k);
    }
    let mut world = vec![Isometry3::identity(); num_scans];
    let mut reached = vec![false; num_scans];
    reached[anchor] = true;
    // Most trusted, then heaviest, then lowest index; non-negative finite f64s order as their bits.
    let key = |edge: usize| {
        let g = &edges[edge];
        (g.trust.to_bits(), g.weight.to_bits(), Reverse(edge))
    };
    let mut frontier: BinaryHeap<_> = incident[anchor].iter().map(|&k| key(k)).collect();
    while let Some((_, _, Reverse(edge))) = frontier.pop() {
        let e = &edges[edge].edge;
        // Stale entries: both ends joined since the edge was pushed.
        if reached[e.a] == reached[e.b] {
            continue;
        }
        let new = if reached[e.a] { e.b } else { e.a };
        world[new] = if new == e.b {
            world[e.a] * e.a_from_b
        } else {
            world[e.b] * e.a_from_b.inverse()
        };
        reached[new] = true;
        frontier.extend(incident[new].iter().map(|&k| key(k)));
    }
    Ok((world, reached))
}

/// Rotation vector of `q` (the SO(3) log), accurate near the identity where `acos` is not.
fn log_so3(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    // q and −q are one rotation; the one with w ≥ 0 gives the angle in [0, π].
    let (w, v) = (q.w.abs(), q.imag() * q.w.signum());
    let n = v.norm();
    v * if n == 0.0 { 0.0 } else { 2.0 * n.atan2(w) / n }
}

/// Inverse right Jacobian of SO(3): `log(exp(θ)·exp(δ)) ≈ θ + J_r⁻¹(θ)·δ`, for `|θ| ≤ π`.
fn right_jacobian_inv(theta: &Vector3<f64>) -> Matrix3<f64> {
    let angle = theta.norm();
    let coefficient = if angle < 1e-4 {
        1.0 / 12.0 + angle * angle / 720.0
    } else {
        // 1/θ² − (1 + cos θ)/(2θ sin θ), written with cot(θ/2) so θ = π is fine.
        let half = 0.5 * angle;
        1.0 / (angle * angle) - half.cos() / (half.sin() * 2.0 * angle)
    };
    let k = theta.cross_matrix();
    Matrix3::identity() + 0.5 * k + coefficient * k * k
}

/// `pose` moved by `delta = [φ, ρ]`: `R ← exp(φ)·R`, `t ← t + ρ`.
fn retract(pose: &Isometry3<f64>, delta: &Vector6<f64>) -> Isometry3<f64> {
    let phi = Vector3::new(delta[0], delta[1], delta[2]);
    let rho = Vector3::new(delta[3], delta[4], delta[5]);
    // Renormalised so hundreds of products do not drift off the unit sphere.
    let rotation = UnitQuaternion::new_normalize(
        (UnitQuaternion::from_scaled_axis(phi) * pose.rotation).into_inner(),
    );
    Isometry3::from_parts((pose.translation.vector + rho).into(), rotation)
}

/// Inverse standard deviations of an edge's rotation (1/radian) and translation.
#[derive(Clone, Copy)]
struct Whitening {
    rotation: f64,
    translation: f64,
}

impl Whitening {
    fn new(config: &PoseGraphConfig) -> Self {
        let rotation = 1.0 / config.rotation_sigma_deg.to_radians();
        let translation = 1.0 / config.translation_sigma;
        Self {
            rotation,
            translation,
        }
    }
}

/// Whitened residual `[r_R; r_t]` of `e` at `world`.
fn residual(world: &[Isometry3<f64>], e: &PoseEdge, w: Whitening) -> Vector6<f64> {
    linearise(world, e, w, false).0
}

/// Whitened residual of `e` and, when `jacobians`, its derivatives by `[φ, ρ]` of scans `a` and `b`.
fn linearise(
    world: &[Isometry3<f64>],
    e: &PoseEdge,
    w: Whitening,
    jacobians: bool,
) -> (Vector6<f64>, Matrix6<f64>, Matrix6<f64>) {
    let (qa, qb) = (world[e.a].rotation, world[e.b].rotation);
    let d = world[e.b].translation.vector - world[e.a].translation.vector;
    let r_rot = log_so3(&(e.a_from_b.rotation.inverse() * qa.inverse() * qb));
    let r_t = qa.inverse_transform_vector(&d) - e.a_from_b.translation.vector;
    let mut r = Vector6::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(&(r_rot * w.rotation));
    r.fixed_rows_mut::<3>(3).copy_from(&(r_t * w.translation));
    let (mut ja, mut jb) = (Matrix6::zeros(), Matrix6::zeros());
    if jacobians {
        let ra_t = qa.to_rotation_matrix().into_inner().transpose();
        let rb_t = qb.to_rotation_matrix().into_inner().transpose();
        // R_a ← exp(φ_a)·R_a turns the error rotation E into E·exp(−R_bᵀ φ_a), R_b's into
        // E·exp(R_bᵀ φ_b); the log maps that through J_r⁻¹(r_R), kept exact (not I) so that the
        // fixed point is the true optimum at any residual. r_t sees φ_a through R_aᵀ only.
        let rot = right_jacobian_inv(&r_rot) * rb_t * w.rotation;
        ja.fixed_view_mut::<3, 3>(0, 0).copy_from(&-rot);
        jb.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
        let ra_t = ra_t * w.translation;
        ja.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(ra_t * d.cross_matrix()));
        ja.fixed_view_mut::<3, 3>(3, 3).copy_from(&-ra_t);
        jb.fixed_view_mut::<3, 3>(3, 3).copy_from(&ra_t);
    }
    (r, ja, jb)
}

/// One least-squares problem over some of the edges.
struct Problem {
    edges: Vec<GraphEdge>,
    /// Per scan: its block among the unknowns (None: held fixed).
    unknown: Vec<Option<usize>>,
    count: usize,
    whitening: Whitening,
    /// Geman–McClure `μ`; None for plain least squares.
    mu: Option<f64>,
}

impl Problem {
    /// Unknowns: the scans with `free[i]`, less the anchor.
    fn new(edges: Vec<GraphEdge>, free: &[bool], anchor: usize, whitening: Whitening) -> Self {
        let mut unknown = vec![None; free.len()];
        let free_scans = (0..free.len()).filter(|&i| free[i] && i != anchor);
        for (k, i) in free_scans.enumerate() {
            unknown[i] = Some(k);
        }
        let count = unknown.iter().flatten().count();
        let mu = None;
        Self {
            edges,
            unknown,
            count,
            whitening,
            mu,
        }
    }

    /// Sum of weighted Geman–McClure costs `μ r²/(μ + r²)`, or of weighted `r²` without a kernel.
    fn cost(&self, world: &[Isometry3<f64>]) -> f64 {
        self.edges
            .iter()
            .map(|g| {
                let s = residual(world, &g.edge, self.whitening).norm_squared();
                g.weight * self.mu.map_or(s, |mu| mu * s / (mu + s))
            })
            .sum()
    }

    /// `JᵀWJ` and `JᵀWr`, the robust weights taken at `world` (IRLS).
    fn normal_equations(&self, world: &[Isometry3<f64>]) -> (DMatrix<f64>, DVector<f64>) {
        let n = 6 * self.count;
        let (mut h, mut g) = (DMatrix::zeros(n, n), DVector::zeros(n));
        for edge in self.edges.iter() {
            let e = &edge.edge;
            let (r, ja, jb) = linearise(world, e, self.whitening, true);
            let s = r.norm_squared();
            let w = edge.weight * self.mu.map_or(1.0, |mu| (mu / (mu + s)).powi(2));
            let blocks = [(self.unknown[e.a], ja), (self.unknown[e.b], jb)];
            for &(row, ji) in &blocks {
                let Some(row) = row else { continue };
                let mut gi = g.fixed_rows_mut::<6>(6 * row);
                gi += w * ji.transpose() * r;
                for &(col, jj) in &blocks {
                    if let Some(col) = col {
                        let mut hij = h.fixed_view_mut::<6, 6>(6 * row, 6 * col);
                        hij += w * ji.transpose() * jj;
                    }
                }
            }
        }
        (h, g)
    }

    fn retract_all(&self, world: &[Isometry3<f64>], step: &DVector<f64>) -> Vec<Isometry3<f64>> {
        world
            .iter()
            .zip(&self.unknown)
            .map(|(pose, k)| match k {
                Some(k) => retract(pose, &step.fixed_rows::<6>(6 * k).into_owned()),
                None => *pose,
            })
            .collect()
    }

    /// Levenberg-damped Gauss-Newton from `world`; returns the iterations run.
    fn solve(&self, world: &mut Vec<Isometry3<f64>>, max_iterations: usize) -> usize {
        if self.count == 0 {
            return 0;
        }
        let mut lambda = 1e-6;
        let mut cost = self.cost(world);
        let (mut h, mut g) = self.normal_equations(world);
        let mut iterations = 0;
        while iterations < max_iterations {
            iterations += 1;
            let mut damped = h.clone();
            for i in 0..damped.nrows() {
                damped[(i, i)] += lambda * h[(i, i)];
            }
            let Some(cholesky) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -cholesky.solve(&g);
            let small = step.amax() < STEP_TOLERANCE;
            let candidate = self.retract_all(world, &step);
            let candidate_cost = self.cost(&candidate);
            // Only downhill steps, so the robust cost never rises and nothing diverges.
            if candidate_cost < cost {
                *world = candidate;
                cost = candidate_cost;
                lambda = (lambda * 0.1).max(1e-12);
                if !small {
                    (h, g) = self.normal_equations(world);
                }
            } else {
                lambda *= 10.0;
            }
            if small {
                break;
            }
        }
        iterations
    }
}

/// Robust pose-graph optimisation (module docs): the pose of every scan in `anchor`'s frame,
/// which edges are inliers, and which scans they place.
///
/// # Errors
/// - [`RegistrationError::InvalidConfig`] for a non-positive or non-finite sigma,
///   `max_iterations == 0`, an edge from a scan to itself (field `edges`), or an edge weight that
///   is not positive and finite (field `weight`);
/// - [`RegistrationError::IndexOutOfRange`] for an anchor (`anchor`) or edge end (`edges`) not
///   below `num_scans`;
/// - [`RegistrationError::NonFinite`] (`edges`) for a pose with a NaN or infinite entry.
pub fn optimize(
    num_scans: usize,
    edges: &[GraphEdge],
    anchor: usize,
    config: &PoseGraphConfig,
) -> Result<PoseGraphSolution, RegistrationError> {
    validate_config(config)?;
    let (mut world, reached) = spanning_tree_poses(num_scans, edges, anchor)?;
    let whitening = Whitening::new(config);
    let joined = edges
        .iter()
        .filter(|g| reached[g.edge.a])
        .copied()
        .collect();
    let mu = config.outlier_sigmas.powi(2);
    let robust = Problem {
        mu: Some(mu),
        ..Problem::new(joined, &reached, anchor, whitening)
    };
    let mut iterations = robust.solve(&mut world, config.max_iterations);

    let inlier: Vec<bool> = edges
        .iter()
        .map(|g| {
            let r = residual(&world, &g.edge, whitening).norm();
            reached[g.edge.a] && r <= config.outlier_sigmas
        })
        .collect();
    let kept: Vec<GraphEdge> = edges
        .iter()
        .zip(&inlier)
        .filter(|p| *p.1)
        .map(|p| *p.0)
        .collect();
    // An inlier edge away from the connected scans touches no unknown: a constant of the cost.
    let (_, connected) = spanning_tree_poses(num_scans, &kept, anchor)?;
    let plain = Problem::new(kept, &connected, anchor, whitening);
    iterations += plain.solve(&mut world, config.max_iterations);

    let residual_sigmas = edges
        .iter()
        .map(|g| residual(&world, &g.edge, whitening).norm())
        .collect();
    Ok(PoseGraphSolution {
        world_from_scan: world,
        connected,
        inlier,
        residual_sigmas,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    const SCANS: usize = 12;
    /// Loop edges on top of the chain; the first five cross between scans 0–5 and 6–11.
    const LOOPS: [usize; 20] = [
        0, 6, 8, 2, 4, 9, 11, 1, 3, 7, 0, 4, 6, 10, 11, 7, 2, 5, 8, 11,
    ];

    fn random_pose(rng: &mut impl RngExt) -> Isometry3<f64> {
        let mut u = |r: f64| rng.random_range(-r..r);
        let t = Vector3::new(u(2.0), u(2.0), u(1.0));
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(u(3.0), u(3.0), u(3.0)));
        Isometry3::from_parts(t.into(), rotation)
    }

    /// Gaussian-ish noise (a sum of three uniforms, unit variance) per axis.
    fn noise(rng: &mut impl RngExt, rotation_deg: f64, translation: f64) -> Isometry3<f64> {
        let mut g = || (0..3).map(|_| rng.random_range(-1.0..1.0)).sum::<f64>();
        let rot = Vector3::new(g(), g(), g()) * rotation_deg.to_radians();
        let t = Vector3::new(g(), g(), g()) * translation;
        Isometry3::from_parts(t.into(), UnitQuaternion::from_scaled_axis(rot))
    }

    fn edge(world: &[Isometry3<f64>], a: usize, b: usize, error: Isometry3<f64>) -> GraphEdge {
        let a_from_b = world[a].inverse() * world[b] * error;
        GraphEdge {
            edge: PoseEdge { a, b, a_from_b },
            weight: 1.0,
            trust: 1.0,
        }
    }

    /// Twelve random world poses, a chain (every other edge reversed) and [`LOOPS`], each edge
    /// with noise of `deg` and `t` per axis.
    fn scene(rng: &mut StdRng, deg: f64, t: f64) -> (Vec<Isometry3<f64>>, Vec<GraphEdge>) {
        let world: Vec<_> = (0..SCANS).map(|_| random_pose(rng)).collect();
        let chain = (0..SCANS - 1).map(|i| if i % 2 == 0 { (i, i + 1) } else { (i + 1, i) });
        let edges = chain
            .chain(LOOPS.chunks(2).map(|p| (p[0], p[1])))
            .map(|(a, b)| edge(&world, a, b, noise(rng, deg, t)))
            .collect();
        (world, edges)
    }

    /// Rotation (degrees) and translation between `scan` in the solution and the truth
    /// relative to scan 0.
    fn error(sol: &PoseGraphSolution, world: &[Isometry3<f64>], scan: usize) -> (f64, f64) {
        let truth = world[0].inverse() * world[scan];
        let diff = truth.inverse() * sol.world_from_scan[scan];
        let deg = log_so3(&diff.rotation).norm().to_degrees();
        (deg, diff.translation.vector.norm())
    }

    /// `world` with scan `scan` moved by `h` along parameter `k`.
    fn nudged(world: &[Isometry3<f64>], scan: usize, k: usize, h: f64) -> Vec<Isometry3<f64>> {
        let mut world = world.to_vec();
        world[scan] = retract(&world[scan], &Vector6::ith(k, h));
        world
    }

    fn plain_cost(world: &[Isometry3<f64>], edges: &[GraphEdge], w: Whitening) -> f64 {
        edges
            .iter()
            .map(|g| g.weight * residual(world, &g.edge, w).norm_squared())
            .sum()
    }

    #[test]
    fn jacobians_match_finite_differences_for_small_and_large_residuals() {
        let mut rng = StdRng::seed_from_u64(1);
        let w = Whitening::new(&PoseGraphConfig::default());
        for (rotation_deg, translation) in [(0.01, 0.001), (1.0, 0.05), (30.0, 0.5)] {
            let world = vec![random_pose(&mut rng), random_pose(&mut rng)];
            let e = edge(&world, 0, 1, noise(&mut rng, rotation_deg, translation)).edge;
            let (_, ja, jb) = linearise(&world, &e, w, true);
            for (scan, analytic) in [(0, ja), (1, jb)] {
                for k in 0..6 {
                    let h = 1e-6;
                    let moved = |h| residual(&nudged(&world, scan, k, h), &e, w);
                    let numeric = (moved(h) - moved(-h)) / (2.0 * h);
                    let gap = (numeric - analytic.column(k)).amax();
                    assert!(gap < 1e-6, "{rotation_deg}°, {scan}, {k}: {gap}");
                }
            }
        }
    }

    /// Noise-free edges, but a heavier, perturbed duplicate of the chain edge 5–6 puts scans
    /// 6–11 about 6° and 15 cm off at the start: the duplicate is the one outlier and every
    /// pose comes back exactly.
    #[test]
    fn noise_free_graph_is_recovered_exactly_from_a_perturbed_spanning_tree() {
        let mut rng = StdRng::seed_from_u64(2);
        let (world, mut edges) = scene(&mut rng, 0.0, 0.0);
        let twist = Isometry3::from_parts(
            Translation3::new(0.0, 0.15, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(6f64.to_radians(), 0.0, 0.0)),
        );
        let mut heavy = edge(&world, 5, 6, twist);
        heavy.weight = 2.0;
        edges.push(heavy);
        let (initial, reached) = spanning_tree_poses(SCANS, &edges, 0).unwrap();
        assert!(reached.iter().all(|&r| r));
        let truth_6 = world[0].inverse() * world[6];
        let start_error = log_so3(&(truth_6.inverse() * initial[6]).rotation).norm();
        assert!(start_error.to_degrees() > 5.0, "tree misses the heavy edge");

        let sol = optimize(SCANS, &edges, 0, &PoseGraphConfig::default()).unwrap();
        let expected: Vec<bool> = (0..edges.len()).map(|k| k != edges.len() - 1).collect();
        assert_eq!(sol.inlier, expected);
        assert!(sol.connected.iter().all(|&c| c));
        assert_eq!(sol.world_from_scan[0], Isometry3::identity());
        for scan in 0..SCANS {
            let (deg, t) = error(&sol, &world, scan);
            assert!(deg.to_radians() < 1e-8 && t < 1e-8, "{scan}: {deg}° {t}");
        }
        for (k, r) in sol.residual_sigmas[..edges.len() - 1].iter().enumerate() {
            assert!(*r < 1e-6, "edge {k}: {r}");
        }
        assert!(sol.iterations > 0);
    }

    /// Noisy edges: all inliers, the least-squares cost beats the truth's, and its numerical
    /// gradient at the solution vanishes.
    #[test]
    fn noisy_graph_converges_to_a_least_squares_optimum() {
        let mut rng = StdRng::seed_from_u64(3);
        let (world, edges) = scene(&mut rng, 0.5, 0.01);
        let config = PoseGraphConfig::default();
        let sol = optimize(SCANS, &edges, 0, &config).unwrap();
        assert!(sol.inlier.iter().all(|&i| i), "{:?}", sol.residual_sigmas);
        let w = Whitening::new(&config);
        let truth: Vec<_> = world.iter().map(|p| world[0].inverse() * p).collect();
        let cost = plain_cost(&sol.world_from_scan, &edges, w);
        let truth_cost = plain_cost(&truth, &edges, w);
        assert!(cost <= truth_cost, "{cost} vs truth {truth_cost}");
        assert!(cost > 0.0);
        for scan in 1..SCANS {
            for k in 0..6 {
                let h = 1e-6;
                let moved = |h| plain_cost(&nudged(&sol.world_from_scan, scan, k, h), &edges, w);
                let gradient = (moved(h) - moved(-h)) / (2.0 * h);
                assert!(gradient.abs() < 1e-5, "{scan}, {k}: {gradient}");
            }
        }
    }

    #[test]
    fn wrong_loop_edges_are_exactly_the_outliers() {
        let mut rng = StdRng::seed_from_u64(4);
        let (world, mut edges) = scene(&mut rng, 0.5, 0.01);
        let good = edges.len();
        for (a, b) in [(0, 9), (10, 3), (5, 11)] {
            let mut wrong = edge(&world, a, b, Isometry3::identity());
            wrong.edge.a_from_b = random_pose(&mut rng);
            edges.push(wrong);
        }
        let sol = optimize(SCANS, &edges, 0, &PoseGraphConfig::default()).unwrap();
        let expected: Vec<bool> = (0..edges.len()).map(|k| k < good).collect();
        assert_eq!(sol.inlier, expected, "{:?}", sol.residual_sigmas);
        for scan in 0..SCANS {
            let (deg, t) = error(&sol, &world, scan);
            assert!(deg < 2.0 && t < 0.05, "scan {scan}: {deg}° {t}");
        }
        assert!(sol.residual_sigmas[good..].iter().all(|&r| r > 3.0));
    }

    /// Scan 12 has no edge, scans 13–14 only each other; scan 15 hangs off scan 3 by a right
    /// edge and a lighter wrong one.
    #[test]
    fn scans_not_joined_to_the_anchor_are_not_connected() {
        let mut rng = StdRng::seed_from_u64(5);
        let (mut world, mut edges) = scene(&mut rng, 0.5, 0.01);
        world.extend((0..4).map(|_| random_pose(&mut rng)));
        edges.push(edge(&world, 13, 14, Isometry3::identity()));
        edges.push(edge(&world, 15, 3, Isometry3::identity()));
        let mut wrong = edge(&world, 3, 15, random_pose(&mut rng));
        wrong.weight = 0.5;
        edges.push(wrong);
        let n = edges.len();
        let sol = optimize(SCANS + 4, &edges, 0, &PoseGraphConfig::default()).unwrap();
        let connected: Vec<bool> = (0..SCANS + 4).map(|i| !(12..15).contains(&i)).collect();
        assert_eq!(sol.connected, connected);
        for scan in 12..15 {
            assert_eq!(sol.world_from_scan[scan], Isometry3::identity());
        }
        assert_eq!(&sol.inlier[n - 3..], &[false, true, false]);
        let (deg, t) = error(&sol, &world, 15);
        assert!(deg < 2.0 && t < 0.05, "scan 15: {deg}° {t}");
    }

    #[test]
    fn spanning_tree_prefers_trusted_then_heavy_edges_and_breaks_ties_by_order() {
        let mut rng = StdRng::seed_from_u64(6);
        let world: Vec<_> = (0..4).map(|_| random_pose(&mut rng)).collect();
        let bad = random_pose(&mut rng);
        let mut edges = vec![edge(&world, 0, 2, bad)];
        for (a, b) in [(1, 0), (2, 1)] {
            edges.push(GraphEdge {
                weight: 2.0,
                ..edge(&world, a, b, Isometry3::identity())
            });
        }
        let (poses, reached) = spanning_tree_poses(4, &edges, 0).unwrap();
        assert_eq!(reached, vec![true, true, true, false]);
        assert_eq!(poses[3], Isometry3::identity());
        let truth_2 = world[0].inverse() * world[2];
        assert!((poses[2].translation.vector - truth_2.translation.vector).norm() < 1e-12);
        // Equal weights: the earliest crossing edge wins, so the order of the list decides.
        let unit: Vec<GraphEdge> = edges
            .iter()
            .map(|g| GraphEdge { weight: 1.0, ..*g })
            .collect();
        let via_bad = world[0].inverse() * world[2] * bad;
        for (order, uses_bad) in [([0, 1, 2], true), ([1, 2, 0], false)] {
            let tied: Vec<GraphEdge> = order.iter().map(|&k| unit[k]).collect();
            let (again, _) = spanning_tree_poses(4, &tied, 0).unwrap();
            assert_eq!(again, spanning_tree_poses(4, &tied, 0).unwrap().0);
            let gap = (again[2].translation.vector - via_bad.translation.vector).norm();
            assert_eq!(gap < 1e-9, uses_bad, "order {order:?}");
        }
        // Trust outranks weight: the doubted heavy path loses to the trusted light edge.
        let mut trusted = unit.clone();
        trusted[0] = GraphEdge {
            trust: 2.0,
            ..edge(&world, 0, 2, Isometry3::identity())
        };
        for g in &mut trusted[1..] {
            g.weight = 5.0;
            g.trust = 0.5;
        }
        trusted[2].edge.a_from_b *= bad;
        let (poses, _) = spanning_tree_poses(4, &trusted, 0).unwrap();
        assert!((poses[2].translation.vector - truth_2.translation.vector).norm() < 1e-12);
    }

    /// The variant and field of an error, in short.
    fn named(err: RegistrationError) -> String {
        match err {
            RegistrationError::InvalidConfig { field, .. } => format!("config {field}"),
            RegistrationError::IndexOutOfRange { what, index, .. } => format!("{what} {index}"),
            RegistrationError::NonFinite { what, index } => format!("non-finite {what} {index}"),
            other => format!("{other:?}"),
        }
    }

    #[test]
    fn bad_input_is_a_typed_error_naming_the_field() {
        let good = edge(&[Isometry3::identity(); 2], 0, 1, Isometry3::identity());
        let mut bad = [PoseGraphConfig::default(); 4];
        bad[0].rotation_sigma_deg = 0.0;
        bad[1].translation_sigma = f64::NAN;
        bad[2].outlier_sigmas = -1.0;
        bad[3].max_iterations = 0;
        let fields = [
            "rotation_sigma_deg",
            "translation_sigma",
            "outlier_sigmas",
            "max_iterations",
        ];
        for (config, field) in bad.iter().zip(fields) {
            let err = optimize(2, &[good], 0, config).unwrap_err();
            assert_eq!(named(err), format!("config {field}"));
        }
        let [mut far, mut own, mut heavy, mut nan, mut doubted] = [good; 5];
        far.edge.b = 2;
        own.edge.b = 0;
        heavy.weight = f64::INFINITY;
        doubted.trust = -1.0;
        nan.edge.a_from_b.translation.vector.x = f64::NAN;
        for (edges, anchor, expected) in [
            (vec![good], 2, "anchor 2"),
            (vec![far], 0, "edges 2"),
            (vec![own], 0, "config edges"),
            (vec![heavy], 0, "config weight"),
            (vec![doubted], 0, "config trust"),
            (vec![good, nan], 0, "non-finite edges 1"),
        ] {
            let err = optimize(2, &edges, anchor, &PoseGraphConfig::default()).unwrap_err();
            assert_eq!(named(err), expected);
        }
        assert_eq!(
            named(spanning_tree_poses(0, &[], 0).unwrap_err()),
            "anchor 0"
        );
        let parsed: PoseGraphConfig = serde_json::from_str(r#"{"max_iterations": 7}"#).unwrap();
        assert_eq!(parsed.max_iterations, 7);
        assert_eq!(
            parsed.outlier_sigmas,
            PoseGraphConfig::default().outlier_sigmas
        );
        assert!(serde_json::from_str::<PoseGraphConfig>(r#"{"sigma": 1}"#).is_err());
    }
}
