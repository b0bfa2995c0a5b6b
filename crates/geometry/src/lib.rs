//! Geometry for se3et: rigid transforms and rotations on nalgebra (f64 for solving), finite rotation
//! groups (octahedral, icosahedral) with every index table the E2PN backbone needs, and weighted
//! Procrustes.
//!
//! # Modules
//! - [`so3`]: rotations: axis-angle, exp/log, uniform sampling, projection onto SO(3), the relative rotation error
//!   (RRE, paper §V-A "Evaluation Metrics" / reference §7), scipy-compatible Euler angles (`from_euler`,
//!   `euler_zyx_to_rotation`), and the official (non-uniform) rotated-benchmark sampler `random_sample_rotation_v2`
//!   (reference §2.3).
//! - [`se3`]: 4x4 matrices <-> `Isometry3` with validation, the relative translation error (RTE), point transforms.
//!   Transforms are named `ref_from_src`: `p_ref = ref_from_src * p_src`.
//! - [`procrustes`]: weighted Kabsch/Umeyama without scale (the `WeightedProcrustes` of GeoTransformer, reference §5),
//!   with typed errors for every degenerate input, plus the reference's `sum w + eps` weight normalisation for parity.
//! - [`groups`]: [`groups::RotationGroup`] with Cayley table, inverses and anchor permutations;
//!   [`groups::octahedral`] (24 rotations, 6 anchors) reproducing the official conventions of reference §3.1 exactly,
//!   [`groups::icosahedral`] (60 rotations, 12 anchors), and [`groups::e2pn::OctahedralE2pnTables`] with the kernel
//!   points and the `kidx_rot`/`ridx_rot` tables of reference §3.2-3.3, plus the joint (kernel point, anchor) orbits
//!   needed for exactly equivariant weight tying (reference §3.4).
//!
//! # Shape legend
//! - `N`: number of points; points are `[f32; 3]` (clouds) or `Point3<f64>` (solvers).
//! - `G`: number of group rotations (24 octahedral, 60 icosahedral); `A`: number of anchors (6 / 12).
//! - `K`: number of kernel points (15 for E2PN); `R`: number of output anchors (= `A`).
//!
//! All angles are radians unless a name ends in `_deg`; lengths are in the units of the input (metres for 3DMatch).

pub mod error;
pub mod groups;
pub mod procrustes;
pub mod se3;
pub mod so3;

pub use error::GeometryError;

#[cfg(test)]
pub(crate) mod test_util;
