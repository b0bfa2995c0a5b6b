//! Cycle consistency of pairwise poses within a scene: three scans `a`, `b`, `c` with poses on
//! all three pairs close a loop, and `a_from_b · b_from_c` must agree with `a_from_c`. A wrong
//! pose breaks every loop it is part of, while a right one closes the loops whose other two
//! poses are right; counting both per pose separates them without any ground truth (the
//! pseudo-labels of `se3et adapt` are filtered this way).

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Isometry3;
use se3et_geometry::se3;
use serde::{Deserialize, Serialize};

use crate::error::RegistrationError;

/// When a loop of three poses closes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CycleConfig {
    /// Largest rotation left after going round the loop, degrees (10: three poses each about
    /// 2–3° off, as ICP-refined pseudo-poses are, still close).
    pub rotation_deg: f64,
    /// Largest translation left after going round the loop, metres (0.2).
    pub translation_m: f64,
}

impl Default for CycleConfig {
    fn default() -> Self {
        Self {
            rotation_deg: 10.0,
            translation_m: 0.2,
        }
    }
}

/// One pairwise pose between scans `a` and `b` of a scene: `p_a = a_from_b · p_b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEdge {
    /// Index of the first scan.
    pub a: usize,
    /// Index of the second scan (`!= a`).
    pub b: usize,
    /// The pose.
    pub a_from_b: Isometry3<f64>,
}

/// The loops one edge is part of.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CycleVotes {
    /// Loops that close.
    pub closed: usize,
    /// Loops that do not.
    pub broken: usize,
}

impl CycleVotes {
    /// Kept: no loop to judge by, or more of its loops close than break. A pose whose loops all
    /// break is dropped; so is one outvoted by its broken loops.
    pub fn keep(&self) -> bool {
        self.closed >= self.broken && (self.closed > 0 || self.broken == 0)
    }
}

/// The votes of every edge of `edges` (same order): for each loop `a, b, c` whose three pairs
/// all have an edge, whether the loop closes under `config`.
///
/// # Errors
/// [`RegistrationError::InvalidConfig`] for a non-positive threshold, an edge from a scan to
/// itself, or two edges on the same pair.
pub fn cycle_votes(
    edges: &[PoseEdge],
    config: &CycleConfig,
) -> Result<Vec<CycleVotes>, RegistrationError> {
    for (field, value) in [
        ("rotation_deg", config.rotation_deg),
        ("translation_m", config.translation_m),
    ] {
        if !(value > 0.0 && value.is_finite()) {
            return Err(RegistrationError::InvalidConfig {
                field,
                reason: format!("must be positive and finite, got {value}"),
            });
        }
    }
    // Each pose stored as going from the higher index to the lower one.
    let mut by_pair: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    let mut neighbours: BTreeMap<usize, BTreeSet<usize>> = BTreeMap::new();
    for (k, e) in edges.iter().enumerate() {
        if e.a == e.b {
            return Err(RegistrationError::InvalidConfig {
                field: "edges",
                reason: format!("edge {k} joins scan {} to itself", e.a),
            });
        }
        let key = (e.a.min(e.b), e.a.max(e.b));
        if by_pair.insert(key, k).is_some() {
            return Err(RegistrationError::InvalidConfig {
                field: "edges",
                reason: format!("two edges on the pair {key:?}"),
            });
        }
        neighbours.entry(e.a).or_default().insert(e.b);
        neighbours.entry(e.b).or_default().insert(e.a);
    }
    let pose = |from: usize, to: usize| -> Isometry3<f64> {
        // `to_from_from`: p_to = pose · p_from.
        let e = &edges[by_pair[&(from.min(to), from.max(to))]];
        if e.a == to {
            e.a_from_b
        } else {
            e.a_from_b.inverse()
        }
    };
    let mut votes = vec![CycleVotes::default(); edges.len()];
    // Every loop once, as i < j < k.
    for (&(i, j), &ij) in &by_pair {
        let common = neighbours[&i].intersection(&neighbours[&j]);
        for &k in common.filter(|&&k| k > j) {
            let around = pose(j, i) * pose(k, j) * pose(i, k);
            let closes = se3::isometry_rotation_error_deg(&around, &Isometry3::identity())
                <= config.rotation_deg
                && around.translation.vector.norm() <= config.translation_m;
            for edge in [ij, by_pair[&(i, k)], by_pair[&(j, k)]] {
                if closes {
                    votes[edge].closed += 1;
                } else {
                    votes[edge].broken += 1;
                }
            }
        }
    }
    Ok(votes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use rand::{RngExt, SeedableRng};

    fn random_pose(rng: &mut impl RngExt) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.0..1.0),
            ),
            UnitQuaternion::from_scaled_axis(Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            )),
        )
    }

    /// Six scans with known world poses, every pair an edge (some reversed), two edges wrong:
    /// the votes match a brute-force count over all triples, and only the wrong edges are dropped.
    #[test]
    fn wrong_poses_break_their_loops_and_are_dropped_and_votes_match_a_brute_force_count() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let world: Vec<Isometry3<f64>> = (0..6).map(|_| random_pose(&mut rng)).collect();
        let wrong = [(0, 3), (2, 5)];
        let mut edges = Vec::new();
        for i in 0_usize..6 {
            for j in i + 1..6 {
                let (a, b) = if (i + j).is_multiple_of(2) {
                    (i, j)
                } else {
                    (j, i)
                };
                let mut a_from_b = world[a].inverse() * world[b];
                if wrong.contains(&(i, j)) {
                    a_from_b = random_pose(&mut rng) * a_from_b;
                }
                edges.push(PoseEdge { a, b, a_from_b });
            }
        }
        let votes = cycle_votes(&edges, &CycleConfig::default()).unwrap();
        for (e, v) in edges.iter().zip(&votes) {
            let key = (e.a.min(e.b), e.a.max(e.b));
            // Brute force: every third scan closes a loop unless one of its three edges is wrong.
            let (mut closed, mut broken) = (0, 0);
            for k in (0..6).filter(|&k| k != key.0 && k != key.1) {
                let loop_edges = [
                    key,
                    (key.0.min(k), key.0.max(k)),
                    (key.1.min(k), key.1.max(k)),
                ];
                if loop_edges.iter().any(|p| wrong.contains(p)) {
                    broken += 1;
                } else {
                    closed += 1;
                }
            }
            assert_eq!((v.closed, v.broken), (closed, broken), "edge {key:?}");
            assert_eq!(v.keep(), !wrong.contains(&key), "edge {key:?}: {v:?}");
        }
    }

    #[test]
    fn lone_edges_are_kept_and_bad_input_is_a_typed_error() {
        let edge = PoseEdge {
            a: 0,
            b: 1,
            a_from_b: Isometry3::identity(),
        };
        let votes = cycle_votes(&[edge], &CycleConfig::default()).unwrap();
        assert_eq!(votes, vec![CycleVotes::default()]);
        assert!(votes[0].keep());
        let twice = [edge, PoseEdge { a: 1, b: 0, ..edge }];
        assert!(matches!(
            cycle_votes(&twice, &CycleConfig::default()),
            Err(RegistrationError::InvalidConfig { field: "edges", .. })
        ));
        let bad = CycleConfig {
            rotation_deg: 0.0,
            ..CycleConfig::default()
        };
        assert!(matches!(
            cycle_votes(&[edge], &bad),
            Err(RegistrationError::InvalidConfig {
                field: "rotation_deg",
                ..
            })
        ));
    }
}
