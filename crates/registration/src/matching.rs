//! Correspondences from features: nearest neighbours in feature space (mutual, one-way, or with
//! Lowe's ratio test), and feature-matching RANSAC (Open3D's
//! `registration_ransac_based_on_feature_matching`: matching, then correspondence RANSAC).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::RegistrationError;
use crate::fpfh::{FPFH_DIM, FpfhFeature};
use crate::ransac::{CorrespondenceRansac, RansacConfig, RansacResult};

/// Which feature-space neighbours become correspondences.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MatchMode {
    /// Pairs that are each other's nearest neighbour (Open3D `mutual_filter=True`).
    Mutual,
    /// Every src point with its nearest ref point (Open3D `mutual_filter=False`).
    OneWay,
    /// The nearest ref point of each src point, kept when `d1 < max_ratio * d2` (Lowe's ratio
    /// test on Euclidean feature distances to the first and second nearest).
    Ratio {
        /// Ratio threshold in (0, 1].
        max_ratio: f32,
    },
}

/// How nearest neighbours in the 33-d feature space are found; both are exact.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureSearch {
    /// A kiddo KD-tree over the features (what Open3D does, with FLANN); two passes for mutual.
    KdTree,
    /// All pairs, parallel over queries; ties go to the smaller index.
    BruteForce,
}

/// Configuration of [`match_features`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MatchConfig {
    /// Which neighbours become correspondences. Default: mutual.
    pub mode: MatchMode,
    /// Nearest-neighbour search. Default: brute force (one blocked pass for both directions;
    /// 3-4x faster than two KD-tree passes on the demo pair at 5 cm, see the fpfh bench).
    pub search: FeatureSearch,
    /// With [`MatchMode::Mutual`], fall back to one-way matches when fewer mutual pairs than this
    /// survive (Open3D falls back below `3 * ransac_n` = 9). Default: 9.
    pub mutual_fallback_below: usize,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            mode: MatchMode::Mutual,
            search: FeatureSearch::BruteForce,
            mutual_fallback_below: 9,
        }
    }
}

/// Feature correspondences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureMatches {
    /// `[src_index, ref_index]` per correspondence (Open3D's `corres` order), sorted by src index.
    pub pairs: Vec<[usize; 2]>,
    /// Whether mutual matching left too few pairs and the one-way matches were used instead.
    pub fell_back_to_one_way: bool,
}

/// Nearest (and second nearest) neighbour of every query: `(index, squared distance)`.
type Nearest = Vec<[(usize, f32); 2]>;

/// Matches src features to ref features.
///
/// # Errors
/// [`RegistrationError::EmptyInput`] when either feature set is empty,
/// [`RegistrationError::NonFinite`] for a NaN or infinite feature, [`RegistrationError::InvalidConfig`]
/// for a ratio outside (0, 1], [`RegistrationError::Index`] if the KD-tree cannot be built.
pub fn match_features(
    ref_feats: &[FpfhFeature],
    src_feats: &[FpfhFeature],
    config: &MatchConfig,
) -> Result<FeatureMatches, RegistrationError> {
    check_features(ref_feats, "ref features")?;
    check_features(src_feats, "src features")?;
    if let MatchMode::Ratio { max_ratio } = config.mode
        && !(max_ratio > 0.0 && max_ratio <= 1.0)
    {
        return Err(RegistrationError::InvalidConfig {
            field: "matching.mode.max_ratio",
            reason: format!("must be in (0, 1], got {max_ratio}"),
        });
    }
    let one_way = |nearest: &Nearest| -> Vec<[usize; 2]> {
        nearest
            .iter()
            .enumerate()
            .map(|(s, n)| [s, n[0].0])
            .collect()
    };
    let want_ref_side = config.mode == MatchMode::Mutual;
    let (src_to_ref, ref_to_src) = neighbours(ref_feats, src_feats, config.search, want_ref_side)?;
    let (pairs, fell_back_to_one_way) = match config.mode {
        MatchMode::OneWay => (one_way(&src_to_ref), false),
        MatchMode::Ratio { max_ratio } => {
            let ratio_sq = max_ratio * max_ratio;
            let pairs = src_to_ref
                .iter()
                .enumerate()
                .filter(|(_, n)| n[0].1 < ratio_sq * n[1].1)
                .map(|(s, n)| [s, n[0].0])
                .collect();
            (pairs, false)
        }
        MatchMode::Mutual => {
            let mutual: Vec<[usize; 2]> = src_to_ref
                .iter()
                .enumerate()
                .filter(|(s, n)| ref_to_src[n[0].0] == *s)
                .map(|(s, n)| [s, n[0].0])
                .collect();
            if mutual.len() < config.mutual_fallback_below {
                tracing::debug!(
                    num_mutual = mutual.len(),
                    "too few mutual matches, falling back to one-way"
                );
                (one_way(&src_to_ref), true)
            } else {
                (mutual, false)
            }
        }
    };
    Ok(FeatureMatches {
        pairs,
        fell_back_to_one_way,
    })
}

fn check_features(feats: &[FpfhFeature], what: &'static str) -> Result<(), RegistrationError> {
    if feats.is_empty() {
        return Err(RegistrationError::EmptyInput { what });
    }
    if let Some(index) = feats.iter().position(|f| f.iter().any(|v| !v.is_finite())) {
        return Err(RegistrationError::NonFinite { what, index });
    }
    Ok(())
}

/// The two nearest ref features of every src feature and, when `want_ref_side`, the nearest src
/// feature of every ref feature (empty otherwise).
fn neighbours(
    ref_feats: &[FpfhFeature],
    src_feats: &[FpfhFeature],
    search: FeatureSearch,
    want_ref_side: bool,
) -> Result<(Nearest, Vec<usize>), RegistrationError> {
    match search {
        FeatureSearch::BruteForce => Ok(brute_force(ref_feats, src_feats, want_ref_side)),
        FeatureSearch::KdTree => {
            let src_to_ref = kd_tree_nearest_two(ref_feats, src_feats)?;
            let ref_to_src = if want_ref_side {
                kd_tree_nearest_two(src_feats, ref_feats)?
                    .iter()
                    .map(|n| n[0].0)
                    .collect()
            } else {
                Vec::new()
            };
            Ok((src_to_ref, ref_to_src))
        }
    }
}

/// Two nearest `targets` of every query by a KD-tree (the second equals the first when there is
/// one target).
fn kd_tree_nearest_two(
    targets: &[FpfhFeature],
    queries: &[FpfhFeature],
) -> Result<Nearest, RegistrationError> {
    let tree: ImmutableKdTree<f32, FPFH_DIM> =
        ImmutableKdTree::new_from_slice(targets).map_err(|e| RegistrationError::Index {
            reason: e.to_string(),
        })?;
    let k = NonZeroUsize::new(2.min(targets.len())).expect("targets is non-empty");
    Ok(queries
        .par_iter()
        .map(|q| {
            let found = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .execute();
            let first = (found[0].item as usize, found[0].distance);
            let second = found
                .get(1)
                .map_or(first, |r| (r.item as usize, r.distance));
            [first, second]
        })
        .collect())
}

/// Ref features per SIMD-friendly block.
const LANES: usize = 8;

/// `LANES` ref features stored dimension-major, so that one src feature meets 8 of them per
/// vector operation; missing lanes hold +inf (never nearest).
type Block = [[f32; LANES]; FPFH_DIM];

/// Exact all-pairs search in one pass: the two nearest refs of every src (ties to the smaller
/// ref index) and, when `want_ref_side`, the nearest src of every ref (ties to the smaller src
/// index). Parallel over src chunks, deterministic for any thread count.
fn brute_force(
    ref_feats: &[FpfhFeature],
    src_feats: &[FpfhFeature],
    want_ref_side: bool,
) -> (Nearest, Vec<usize>) {
    let blocks: Vec<Block> = ref_feats
        .chunks(LANES)
        .map(|chunk| {
            let mut block = [[f32::INFINITY; LANES]; FPFH_DIM];
            for (lane, f) in chunk.iter().enumerate() {
                for k in 0..FPFH_DIM {
                    block[k][lane] = f[k];
                }
            }
            block
        })
        .collect();
    let num_ref = ref_feats.len();
    // A bounded number of chunks keeps the per-chunk ref-side arrays small.
    let chunk_len = src_feats
        .len()
        .div_ceil(8 * rayon::current_num_threads())
        .max(16);
    let partials: Vec<(Nearest, Vec<(usize, f32)>)> = src_feats
        .par_chunks(chunk_len)
        .enumerate()
        .map(|(c, chunk)| {
            let mut ref_best =
                vec![(usize::MAX, f32::INFINITY); if want_ref_side { num_ref } else { 0 }];
            let mut src_best = Vec::with_capacity(chunk.len());
            for (offset, q) in chunk.iter().enumerate() {
                let i = c * chunk_len + offset;
                let mut best = [(usize::MAX, f32::INFINITY); 2];
                for (b, block) in blocks.iter().enumerate() {
                    let mut acc = [0.0f32; LANES];
                    for (qk, row) in q.iter().zip(block) {
                        for lane in 0..LANES {
                            let d = qk - row[lane];
                            acc[lane] += d * d;
                        }
                    }
                    for (lane, &d) in acc.iter().enumerate() {
                        let j = b * LANES + lane;
                        if j >= num_ref {
                            break;
                        }
                        if d < best[0].1 {
                            best[1] = best[0];
                            best[0] = (j, d);
                        } else if d < best[1].1 {
                            best[1] = (j, d);
                        }
                        if want_ref_side && d < ref_best[j].1 {
                            ref_best[j] = (i, d);
                        }
                    }
                }
                if best[1].0 == usize::MAX {
                    best[1] = best[0];
                }
                src_best.push(best);
            }
            (src_best, ref_best)
        })
        .collect();
    let mut src_to_ref = Vec::with_capacity(src_feats.len());
    let mut ref_best = vec![(usize::MAX, f32::INFINITY); if want_ref_side { num_ref } else { 0 }];
    // Chunks in src order and a strict `<`: ties keep the smaller src index.
    for (src_side, ref_side) in partials {
        src_to_ref.extend(src_side);
        for (merged, candidate) in ref_best.iter_mut().zip(ref_side) {
            if candidate.1 < merged.1 {
                *merged = candidate;
            }
        }
    }
    (src_to_ref, ref_best.into_iter().map(|(i, _)| i).collect())
}

/// Feature-matching RANSAC: [`match_features`] then H4a's correspondence RANSAC.
///
/// # Errors
/// Those of [`match_features`] and of the RANSAC (too few correspondences, bad config).
pub fn feature_ransac(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    ref_feats: &[FpfhFeature],
    src_feats: &[FpfhFeature],
    match_config: &MatchConfig,
    ransac_config: &RansacConfig,
) -> Result<(FeatureMatches, RansacResult), RegistrationError> {
    if ref_feats.len() != ref_points.len() {
        return Err(RegistrationError::LengthMismatch {
            what: "ref points vs ref features",
            left: ref_points.len(),
            right: ref_feats.len(),
        });
    }
    if src_feats.len() != src_points.len() {
        return Err(RegistrationError::LengthMismatch {
            what: "src points vs src features",
            left: src_points.len(),
            right: src_feats.len(),
        });
    }
    let matches = match_features(ref_feats, src_feats, match_config)?;
    let ransac = CorrespondenceRansac::new(ransac_config.clone())?;
    let result = ransac.run_indexed(src_points, ref_points, &matches.pairs)?;
    Ok((matches, result))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    fn random_features(n: usize, seed: u64) -> Vec<FpfhFeature> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.random::<f32>() * 10.0))
            .collect()
    }

    fn naive_nearest(targets: &[FpfhFeature], q: &FpfhFeature) -> usize {
        let mut best = (0, f32::INFINITY);
        for (j, t) in targets.iter().enumerate() {
            let d: f32 = (0..FPFH_DIM).map(|k| (q[k] - t[k]).powi(2)).sum();
            if d < best.1 {
                best = (j, d);
            }
        }
        best.0
    }

    /// `[src, ref]` pairs that are each other's naive nearest neighbour, by source index.
    fn naive_mutual_pairs(ref_feats: &[FpfhFeature], src_feats: &[FpfhFeature]) -> Vec<[usize; 2]> {
        (0..src_feats.len())
            .filter_map(|s| {
                let r = naive_nearest(ref_feats, &src_feats[s]);
                (naive_nearest(src_feats, &ref_feats[r]) == s).then_some([s, r])
            })
            .collect()
    }

    #[test]
    fn kd_tree_and_brute_force_give_the_same_matches_in_every_mode() {
        let ref_feats = random_features(300, 1);
        let src_feats = random_features(250, 2);
        for mode in [
            MatchMode::Mutual,
            MatchMode::OneWay,
            MatchMode::Ratio { max_ratio: 0.9 },
        ] {
            let run = |search| {
                let config = MatchConfig {
                    mode,
                    search,
                    mutual_fallback_below: 0,
                };
                match_features(&ref_feats, &src_feats, &config).unwrap()
            };
            let kd = run(FeatureSearch::KdTree);
            assert_eq!(kd, run(FeatureSearch::BruteForce), "{mode:?}");
            assert!(!kd.pairs.is_empty());
        }
    }

    #[test]
    fn mutual_matches_are_exactly_the_pairs_that_are_each_others_naive_nearest() {
        let ref_feats = random_features(120, 3);
        let src_feats = random_features(100, 4);
        let config = MatchConfig {
            mutual_fallback_below: 0,
            ..MatchConfig::default()
        };
        let got = match_features(&ref_feats, &src_feats, &config).unwrap();
        let expected = naive_mutual_pairs(&ref_feats, &src_feats);
        assert_eq!(got.pairs, expected);
        assert!(!got.fell_back_to_one_way);
    }

    #[test]
    fn brute_force_breaks_exact_ties_towards_the_smaller_index_on_both_sides() {
        // Features drawn from 6 values: many exact duplicates (and ties) on both sides.
        let pool = random_features(6, 9);
        let ref_feats: Vec<FpfhFeature> = (0..37).map(|i| pool[(i * 5) % 6]).collect();
        let src_feats: Vec<FpfhFeature> = (0..29).map(|i| pool[(i * 7 + 1) % 6]).collect();
        let config = MatchConfig {
            search: FeatureSearch::BruteForce,
            mutual_fallback_below: 0,
            ..MatchConfig::default()
        };
        let got = match_features(&ref_feats, &src_feats, &config).unwrap();
        let expected = naive_mutual_pairs(&ref_feats, &src_feats);
        assert_eq!(got.pairs, expected);
        assert!(!expected.is_empty());
    }

    #[test]
    fn permuted_copies_are_recovered_exactly_by_mutual_matching() {
        let ref_feats = random_features(200, 5);
        let perm: Vec<usize> = (0..200).map(|i| (i * 37 + 11) % 200).collect();
        let src_feats: Vec<FpfhFeature> = perm.iter().map(|&r| ref_feats[r]).collect();
        let got = match_features(&ref_feats, &src_feats, &MatchConfig::default()).unwrap();
        let expected: Vec<[usize; 2]> = perm.iter().enumerate().map(|(s, &r)| [s, r]).collect();
        assert_eq!(got.pairs, expected);
    }

    #[test]
    fn the_ratio_test_keeps_only_distinctive_matches() {
        let mut ref_feats = random_features(50, 6);
        // src 0 is near-equidistant from two ref features; src 1 is an exact copy of ref 7.
        let mut ambiguous = ref_feats[0];
        ambiguous[0] += 100.0;
        ref_feats[1] = ref_feats[0];
        ref_feats[1][0] += 200.0;
        let src_feats = vec![ambiguous, ref_feats[7]];
        let config = MatchConfig {
            mode: MatchMode::Ratio { max_ratio: 0.8 },
            ..MatchConfig::default()
        };
        let got = match_features(&ref_feats, &src_feats, &config).unwrap();
        assert_eq!(got.pairs, vec![[1, 7]]);
    }

    #[test]
    fn too_few_mutual_matches_fall_back_to_one_way_and_bad_input_is_rejected() {
        let ref_feats = random_features(30, 7);
        let src_feats = random_features(20, 8);
        let config = MatchConfig {
            mutual_fallback_below: 1000,
            ..MatchConfig::default()
        };
        let got = match_features(&ref_feats, &src_feats, &config).unwrap();
        assert!(got.fell_back_to_one_way);
        assert_eq!(got.pairs.len(), src_feats.len());
        assert!(matches!(
            match_features(&[], &src_feats, &config),
            Err(RegistrationError::EmptyInput { .. })
        ));
        let mut nan = src_feats.clone();
        nan[3][5] = f32::NAN;
        assert!(matches!(
            match_features(&ref_feats, &nan, &config),
            Err(RegistrationError::NonFinite { index: 3, .. })
        ));
        let bad_ratio = MatchConfig {
            mode: MatchMode::Ratio { max_ratio: 1.5 },
            ..config
        };
        assert!(matches!(
            match_features(&ref_feats, &src_feats, &bad_ratio),
            Err(RegistrationError::InvalidConfig { .. })
        ));
    }
}
