//! ICP, point-to-point and point-to-plane, with the semantics of Open3D's `registration_icp`.
//!
//! Loop (Open3D 0.20 `RegistrationICP`): find, for every transformed src point, the nearest ref
//! point within `max_correspondence_distance_m`; estimate an update from those correspondences;
//! apply it; recompute the correspondences; stop when both the fitness and the inlier RMSE change
//! by less than their relative thresholds, or after `max_iterations` updates.
//!
//! - Point-to-point: the Kabsch fit of the correspondences (Open3D's Umeyama without scaling).
//! - Point-to-plane: one Gauss-Newton step on `Σ ((T s − q) · n_q)²`, linearised with
//!   `J = [s × n, n]`, solved as `JᵀJ x = −Jᵀr`, and `x = (α, β, γ, t)` turned into
//!   `R = R_z(γ) R_y(β) R_x(α)` as Open3D's `TransformVector6dToMatrix4d` does.
//!
//! Correspondences are searched in parallel and gathered in src order, so the result is
//! deterministic.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rayon::prelude::*;
use se3et_geometry::procrustes::weighted_procrustes;
use serde::{Deserialize, Serialize};

use crate::RegistrationError;

/// Correspondences per partial sum of the point-to-plane normal equations.
const NORMAL_EQUATION_CHUNK: usize = 1024;

/// How each ICP update is estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IcpMethod {
    /// Minimise point-to-point distances (Kabsch).
    PointToPoint,
    /// Minimise distances to the ref points' tangent planes (needs ref normals).
    PointToPlane,
}

/// Settings of ICP; defaults follow Open3D's `ICPConvergenceCriteria`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IcpConfig {
    /// Correspondences farther apart than this are ignored, metres (default 0.05).
    pub max_correspondence_distance_m: f64,
    /// Maximum number of updates (default 30).
    pub max_iterations: usize,
    /// Stop when the fitness changes by less than this (default 1e-6) ...
    pub relative_fitness: f64,
    /// ... and the inlier RMSE by less than this, metres (default 1e-6).
    pub relative_rmse: f64,
    /// Point-to-point or point-to-plane (default point-to-point).
    pub method: IcpMethod,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            max_correspondence_distance_m: 0.05,
            max_iterations: 30,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            method: IcpMethod::PointToPoint,
        }
    }
}

/// State after one ICP update (or at the initial pose).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IcpIteration {
    /// Correspondences found / src points.
    pub fitness: f64,
    /// Root mean square distance of the correspondences, metres.
    pub inlier_rmse: f64,
    /// Number of correspondences.
    pub num_correspondences: usize,
}

/// Outcome of ICP with its convergence report.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// The refined estimate, `p_ref = ref_from_src · p_src`.
    pub ref_from_src: Isometry3<f64>,
    /// Fitness at the final estimate.
    pub fitness: f64,
    /// Inlier RMSE at the final estimate, metres.
    pub inlier_rmse: f64,
    /// Updates applied.
    pub num_iterations: usize,
    /// Whether the relative-change criterion was met before `max_iterations`.
    pub converged: bool,
    /// `history[0]` is the initial pose, `history[k]` the state after update `k`.
    pub history: Vec<IcpIteration>,
}

/// ICP, configured once and run on many inputs.
#[derive(Debug, Clone)]
pub struct Icp {
    config: IcpConfig,
}

impl Icp {
    /// Checks the configuration.
    ///
    /// # Errors
    /// [`RegistrationError::InvalidConfig`] for a non-positive distance or a negative/NaN
    /// threshold.
    pub fn new(config: IcpConfig) -> Result<Self, RegistrationError> {
        let invalid = |field, reason: &str| {
            Err(RegistrationError::InvalidConfig {
                field,
                reason: reason.to_string(),
            })
        };
        if !(config.max_correspondence_distance_m.is_finite()
            && config.max_correspondence_distance_m > 0.0)
        {
            return invalid("max_correspondence_distance_m", "must be finite and > 0");
        }
        if config.relative_fitness.is_nan() || config.relative_fitness < 0.0 {
            return invalid("relative_fitness", "must be >= 0");
        }
        if config.relative_rmse.is_nan() || config.relative_rmse < 0.0 {
            return invalid("relative_rmse", "must be >= 0");
        }
        Ok(Self { config })
    }

    /// The configuration.
    pub fn config(&self) -> &IcpConfig {
        &self.config
    }

    /// Refines `init_ref_from_src` by ICP.
    ///
    /// # Shapes
    /// `src_points`: (N, 3); `ref_points`: (M, 3); `ref_normals`: (M, 3), unit length, needed for
    /// point-to-plane (compute them with [`crate::normals::estimate_normals`]).
    ///
    /// # Errors
    /// [`RegistrationError::EmptyInput`] for an empty cloud, [`RegistrationError::NonFinite`] for
    /// NaN/inf in points, normals or the initial pose, [`RegistrationError::MissingNormals`] for
    /// point-to-plane without normals, [`RegistrationError::LengthMismatch`] when normals and ref
    /// points differ in number, [`RegistrationError::Index`] if the KD-tree cannot be built.
    pub fn run(
        &self,
        src_points: &[[f32; 3]],
        ref_points: &[[f32; 3]],
        ref_normals: Option<&[[f32; 3]]>,
        init_ref_from_src: &Isometry3<f64>,
    ) -> Result<IcpResult, RegistrationError> {
        let cfg = &self.config;
        if src_points.is_empty() {
            return Err(RegistrationError::EmptyInput { what: "src_points" });
        }
        if ref_points.is_empty() {
            return Err(RegistrationError::EmptyInput { what: "ref_points" });
        }
        check_finite("src_points", src_points)?;
        check_finite("ref_points", ref_points)?;
        let normals = match (cfg.method, ref_normals) {
            (IcpMethod::PointToPlane, None) => return Err(RegistrationError::MissingNormals),
            (IcpMethod::PointToPlane, Some(n)) => {
                if n.len() != ref_points.len() {
                    return Err(RegistrationError::LengthMismatch {
                        what: "ref_normals vs ref_points",
                        left: n.len(),
                        right: ref_points.len(),
                    });
                }
                check_finite("ref_normals", n)?;
                Some(n)
            }
            (IcpMethod::PointToPoint, _) => None,
        };
        if !init_ref_from_src
            .to_homogeneous()
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(RegistrationError::NonFinite {
                what: "init_ref_from_src",
                index: 0,
            });
        }

        let ref64: Vec<[f64; 3]> = ref_points.iter().map(|p| p.map(f64::from)).collect();
        let tree: ImmutableKdTree<f64, 3> =
            ImmutableKdTree::new_from_slice(&ref64).map_err(|e| RegistrationError::Index {
                reason: format!("{e:?}"),
            })?;
        let src64: Vec<Point3<f64>> = src_points
            .iter()
            .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .collect();
        let max_d2 = cfg.max_correspondence_distance_m * cfg.max_correspondence_distance_m;

        let mut transform = *init_ref_from_src;
        let mut moved: Vec<Point3<f64>> = src64.iter().map(|p| transform * p).collect();
        let mut corr = correspondences(&tree, &moved, max_d2);
        let mut state = corr.summary(src64.len());
        let mut history = vec![state];
        let mut converged = false;
        for _ in 0..cfg.max_iterations {
            let update = match normals {
                None => point_to_point_update(&moved, &ref64, &corr),
                Some(n) => point_to_plane_update(&moved, &ref64, n, &corr),
            };
            transform = update * transform;
            moved.par_iter_mut().for_each(|p| *p = update * *p);
            corr = correspondences(&tree, &moved, max_d2);
            let previous = state;
            state = corr.summary(src64.len());
            history.push(state);
            if (previous.fitness - state.fitness).abs() < cfg.relative_fitness
                && (previous.inlier_rmse - state.inlier_rmse).abs() < cfg.relative_rmse
            {
                converged = true;
                break;
            }
        }
        tracing::debug!(
            iterations = history.len() - 1,
            fitness = state.fitness,
            inlier_rmse = state.inlier_rmse,
            converged,
            "ICP finished"
        );
        Ok(IcpResult {
            ref_from_src: transform,
            fitness: state.fitness,
            inlier_rmse: state.inlier_rmse,
            num_iterations: history.len() - 1,
            converged,
            history,
        })
    }
}

fn check_finite(what: &'static str, points: &[[f32; 3]]) -> Result<(), RegistrationError> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(index) => Err(RegistrationError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Nearest ref point of every moved src point, where within the distance.
struct Correspondences {
    /// `(src index, ref index, squared distance)`, ascending src index.
    pairs: Vec<(usize, usize, f64)>,
}

impl Correspondences {
    fn summary(&self, num_src: usize) -> IcpIteration {
        let n = self.pairs.len();
        let sse: f64 = self.pairs.iter().map(|c| c.2).sum();
        IcpIteration {
            fitness: n as f64 / num_src as f64,
            inlier_rmse: if n == 0 { 0.0 } else { (sse / n as f64).sqrt() },
            num_correspondences: n,
        }
    }
}

fn correspondences(
    tree: &ImmutableKdTree<f64, 3>,
    moved: &[Point3<f64>],
    max_d2: f64,
) -> Correspondences {
    let pairs = moved
        .par_iter()
        .enumerate()
        .filter_map(|(i, p)| {
            // A radius-bounded search gives up early on points without a near neighbour.
            let nn = tree
                .query(&[p.x, p.y, p.z])
                .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::MIN)
                .within(max_d2)
                .execute();
            nn.into_iter()
                .next()
                .map(|n| (i, n.item as usize, n.distance))
        })
        .collect();
    Correspondences { pairs }
}

/// Kabsch on the correspondences; identity when they cannot determine a rotation (fewer than 3,
/// coincident or collinear), as Open3D returns identity for an empty set.
fn point_to_point_update(
    moved: &[Point3<f64>],
    ref64: &[[f64; 3]],
    corr: &Correspondences,
) -> Isometry3<f64> {
    let src: Vec<Point3<f64>> = corr.pairs.iter().map(|c| moved[c.0]).collect();
    let dst: Vec<Point3<f64>> = corr
        .pairs
        .iter()
        .map(|c| Point3::from(ref64[c.1]))
        .collect();
    weighted_procrustes(&src, &dst, None).unwrap_or_else(|_| Isometry3::identity())
}

/// One linearised point-to-plane step (Open3D `TransformationEstimationPointToPlane`); identity
/// when the normal equations are singular.
fn point_to_plane_update(
    moved: &[Point3<f64>],
    ref64: &[[f64; 3]],
    normals: &[[f32; 3]],
    corr: &Correspondences,
) -> Isometry3<f64> {
    // Fixed-size chunks summed in order: the same floating-point result for any thread count.
    let partials: Vec<(Matrix6<f64>, Vector6<f64>)> = corr
        .pairs
        .par_chunks(NORMAL_EQUATION_CHUNK)
        .map(|chunk| {
            let mut jtj = Matrix6::<f64>::zeros();
            let mut jtr = Vector6::<f64>::zeros();
            for &(i, j, _) in chunk {
                let s = moved[i].coords;
                let q = Vector3::from(ref64[j]);
                let n = Vector3::new(
                    normals[j][0] as f64,
                    normals[j][1] as f64,
                    normals[j][2] as f64,
                );
                let r = (s - q).dot(&n);
                let sxn = s.cross(&n);
                let jac = Vector6::new(sxn.x, sxn.y, sxn.z, n.x, n.y, n.z);
                jtj += jac * jac.transpose();
                jtr += jac * r;
            }
            (jtj, jtr)
        })
        .collect();
    let (jtj, jtr) = partials
        .into_iter()
        .fold((Matrix6::zeros(), Vector6::zeros()), |a, b| {
            (a.0 + b.0, a.1 + b.1)
        });
    let Some(chol) = jtj.cholesky() else {
        return Isometry3::identity();
    };
    let x = chol.solve(&(-jtr));
    if !x.iter().all(|v| v.is_finite()) {
        return Isometry3::identity();
    }
    // Open3D TransformVector6dToMatrix4d: R = Rz(γ) Ry(β) Rx(α).
    let rotation: Matrix3<f64> = *(Rotation3::from_axis_angle(&Vector3::z_axis(), x[2])
        * Rotation3::from_axis_angle(&Vector3::y_axis(), x[1])
        * Rotation3::from_axis_angle(&Vector3::x_axis(), x[0]))
    .matrix();
    Isometry3::from_parts(
        Translation3::new(x[3], x[4], x[5]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
    )
}
