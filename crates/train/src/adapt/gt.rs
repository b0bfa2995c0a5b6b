//! Ground truth for measuring pseudo-labels, never for training: the `gt.log` files of a
//! benchmark layout (`<dir>/.../<scene>/gt.log`), chained into one pose per scan, so that every
//! candidate pair of a connected scene has a true pose, listed in a log or not.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use se3et_geometry::se3;
use serde::{Deserialize, Serialize};

use super::scans::Candidate;
use crate::error::{Result, TrainError};

/// A pose is right when it is within these of the truth (the benchmark's success criteria).
pub const MAX_RRE_DEG: f64 = 15.0;
/// See [`MAX_RRE_DEG`], metres.
pub const MAX_RTE_M: f64 = 0.3;

/// `(component, component_from_scan)` of each scan id, per scene.
type ScenePoses = BTreeMap<usize, (usize, Isometry3<f64>)>;

/// The scan poses of every scene found under a directory.
#[derive(Debug, Clone, Default)]
pub struct GroundTruth {
    scenes: BTreeMap<String, ScenePoses>,
}

/// A scan's id in `gt.log`: the number its file stem ends with (`cloud_bin_12.pth` → 12).
pub fn scan_id(path: &Path) -> Option<usize> {
    let stem = path.file_stem()?.to_str()?;
    let digits = stem.len() - stem.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    stem[stem.len() - digits..].parse().ok()
}

fn gt_logs(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|source| TrainError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for path in paths {
        if path.is_dir() && depth > 0 {
            gt_logs(&path, depth - 1, out)?;
        } else if path.file_name().is_some_and(|n| n == "gt.log") {
            out.push(path);
        }
    }
    Ok(())
}

impl GroundTruth {
    /// Reads every `<scene>/gt.log` up to three folders below `dir` (3DMatch and 3DLoMatch
    /// logs of one scene are joined) and chains each scene's pairs into scan poses.
    ///
    /// # Errors
    /// [`TrainError::Io`], the log reader's errors, [`TrainError::Config`] when no log is found.
    pub fn read(dir: &Path) -> Result<Self> {
        let mut logs = Vec::new();
        gt_logs(dir, 3, &mut logs)?;
        if logs.is_empty() {
            return Err(TrainError::Config(format!(
                "--gt {}: no <scene>/gt.log below it",
                dir.display()
            )));
        }
        let mut edges: BTreeMap<String, Vec<(usize, usize, Isometry3<f64>)>> = BTreeMap::new();
        for log in logs {
            let scene = log
                .parent()
                .and_then(Path::file_name)
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            for e in se3et_registration::benchmark::read_gt_log(&log)? {
                edges
                    .entry(scene.clone())
                    .or_default()
                    .push((e.ref_id, e.src_id, e.ref_from_src));
            }
        }
        let scenes = edges
            .into_iter()
            .map(|(name, edges)| (name, chain(&edges)))
            .collect();
        Ok(Self { scenes })
    }

    /// The true `ref_from_src` of a candidate, when both scans are in one connected part of
    /// its scene's logs.
    pub fn pose(&self, c: &Candidate) -> Option<Isometry3<f64>> {
        let scene = self.scenes.get(&c.scene)?;
        let (ca, a) = scene.get(&scan_id(&c.ref_path)?)?;
        let (cb, b) = scene.get(&scan_id(&c.src_path)?)?;
        (ca == cb).then(|| a.inverse() * b)
    }
}

/// Breadth-first over the pair graph: each connected part gets the frame of its smallest id.
fn chain(edges: &[(usize, usize, Isometry3<f64>)]) -> ScenePoses {
    let mut adjacent: BTreeMap<usize, Vec<(usize, Isometry3<f64>)>> = BTreeMap::new();
    for &(a, b, a_from_b) in edges {
        adjacent.entry(a).or_default().push((b, a_from_b));
        adjacent.entry(b).or_default().push((a, a_from_b.inverse()));
    }
    let mut poses = ScenePoses::new();
    let ids: Vec<usize> = adjacent.keys().copied().collect();
    for root in ids {
        if poses.contains_key(&root) {
            continue;
        }
        poses.insert(root, (root, Isometry3::identity()));
        let mut queue = std::collections::VecDeque::from([root]);
        while let Some(a) = queue.pop_front() {
            let world_from_a = poses[&a].1;
            for &(b, a_from_b) in &adjacent[&a] {
                if let std::collections::btree_map::Entry::Vacant(slot) = poses.entry(b) {
                    slot.insert((root, world_from_a * a_from_b));
                    queue.push_back(b);
                }
            }
        }
    }
    poses
}

/// Whether `estimate` is within the success criteria of `truth`.
pub fn is_right(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> bool {
    se3::isometry_rotation_error_deg(estimate, truth) < MAX_RRE_DEG
        && se3::translation_error(estimate, truth) < MAX_RTE_M
}

/// Pseudo-labels of one overlap bin against the ground truth.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BinReport {
    /// `[low, high)` true overlap.
    pub overlap: [f64; 2],
    /// Candidate pairs with a true pose in this bin.
    pub pairs: usize,
    /// ... whose teacher answer was right, kept or not.
    pub teacher_right: usize,
    /// ... kept as pseudo-labels.
    pub kept: usize,
    /// ... kept and right.
    pub kept_right: usize,
}

/// How good a round's pseudo-labels are (`round_K/gt_report.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LabelReport {
    /// Kept pseudo-labels with a true pose.
    pub kept: usize,
    /// ... that are right.
    pub kept_right: usize,
    /// `kept_right / kept`.
    pub precision: Option<f64>,
    /// Kept pseudo-labels whose pair has no true pose (scans outside the logs).
    pub kept_unknown: usize,
    /// Per bin of true overlap; recall is `kept_right / pairs`.
    pub bins: Vec<BinReport>,
}

/// Overlap bins of the report: below the 3DLoMatch range, 3DLoMatch (10–30 %), 3DMatch (> 30 %).
pub const OVERLAP_BINS: [[f64; 2]; 3] = [[0.0, 0.1], [0.1, 0.3], [0.3, 1.01]];

/// One candidate as the report sees it.
pub struct Judged {
    /// The true overlap (`None`: no true pose).
    pub overlap: Option<f64>,
    /// Whether the teacher's answer was right (`None`: no answer or no true pose).
    pub right: Option<bool>,
    /// Kept as a pseudo-label.
    pub kept: bool,
}

/// Counts `judged` into a report.
pub fn report(judged: &[Judged]) -> LabelReport {
    let mut r = LabelReport {
        bins: OVERLAP_BINS
            .iter()
            .map(|&overlap| BinReport {
                overlap,
                ..BinReport::default()
            })
            .collect(),
        ..LabelReport::default()
    };
    for j in judged {
        let Some(overlap) = j.overlap else {
            r.kept_unknown += usize::from(j.kept);
            continue;
        };
        let right = j.right == Some(true);
        if j.kept {
            r.kept += 1;
            r.kept_right += usize::from(right);
        }
        if let Some(bin) = r
            .bins
            .iter_mut()
            .find(|b| (b.overlap[0]..b.overlap[1]).contains(&overlap))
        {
            bin.pairs += 1;
            bin.teacher_right += usize::from(right);
            bin.kept += usize::from(j.kept);
            bin.kept_right += usize::from(j.kept && right);
        }
    }
    r.precision = (r.kept > 0).then(|| r.kept_right as f64 / r.kept as f64);
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn chained_logs_give_poses_of_unlisted_pairs_and_none_across_parts() {
        let world: Vec<Isometry3<f64>> = (0..5)
            .map(|k| {
                Isometry3::from_parts(
                    Translation3::new(k as f64, 0.5, -0.1 * k as f64),
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.4 * k as f64, -0.2)),
                )
            })
            .collect();
        let rel = |a: usize, b: usize| world[a].inverse() * world[b];
        // Parts {0, 1, 2} and {3, 4}; pair (0, 2) is not listed.
        let poses = chain(&[(0, 1, rel(0, 1)), (2, 1, rel(2, 1)), (3, 4, rel(3, 4))]);
        let mut gt = GroundTruth::default();
        gt.scenes.insert("s".into(), poses);
        let candidate = |a: usize, b: usize| Candidate {
            scene: "s".into(),
            ref_index: a,
            src_index: b,
            ref_path: format!("cloud_bin_{a}.pth").into(),
            src_path: format!("cloud_bin_{b}.pth").into(),
        };
        let d = se3::matrix_from_isometry(&gt.pose(&candidate(0, 2)).unwrap())
            - se3::matrix_from_isometry(&rel(0, 2));
        assert!(d.amax() < 1e-12);
        assert!(gt.pose(&candidate(2, 3)).is_none());
        assert!(gt.pose(&candidate(3, 4)).is_some());
        assert_eq!(scan_id(Path::new("a/scan_0012.ply")), Some(12));
        assert_eq!(scan_id(Path::new("a/scan.ply")), None);
    }

    #[test]
    fn the_report_counts_precision_and_recall_per_bin() {
        let j = |overlap, right, kept| Judged {
            overlap,
            right,
            kept,
        };
        let r = report(&[
            j(Some(0.5), Some(true), true),
            j(Some(0.5), Some(false), true),
            j(Some(0.2), Some(true), false),
            j(Some(0.05), None, false),
            j(None, None, true),
        ]);
        assert_eq!((r.kept, r.kept_right, r.kept_unknown), (2, 1, 1));
        assert_eq!(r.precision, Some(0.5));
        let counts: Vec<[usize; 4]> = r
            .bins
            .iter()
            .map(|b| [b.pairs, b.teacher_right, b.kept, b.kept_right])
            .collect();
        assert_eq!(counts, [[1, 0, 0, 0], [1, 1, 0, 0], [2, 1, 2, 1]]);
    }
}
