//! The scans `se3et adapt` learns from and the candidate pairs among them: a folder whose
//! subfolders are scenes (or a folder of scans, one scene), scans in file-name order with numbers
//! compared as numbers (`scan_2` before `scan_10`), pairs only within a scene; or a CSV that
//! lists the candidate pairs itself ([`read_candidates`]).

use std::path::{Path, PathBuf};

use se3et_data::scan_files::{SCAN_EXTENSIONS, is_scan, sorted_entries};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// One scene: its name (the folder's) and its scans in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Scene {
    /// Folder name.
    pub name: String,
    /// Scan files, ordered by
    /// [`natural_cmp`](se3et_data::scan_files::natural_cmp) of their names.
    pub scans: Vec<PathBuf>,
}

/// A candidate pair: scans `ref_index` and `src_index` of scene `scene` (indices into its scans).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Candidate {
    /// Scene name.
    pub scene: String,
    /// Index of the reference scan in the scene.
    pub ref_index: usize,
    /// Index of the source scan in the scene.
    pub src_index: usize,
    /// The reference scan.
    pub ref_path: PathBuf,
    /// The source scan.
    pub src_path: PathBuf,
}

fn read_dir_sorted(dir: &Path) -> Result<Vec<PathBuf>> {
    sorted_entries(dir).map_err(|source| TrainError::Io {
        path: dir.to_path_buf(),
        source,
    })
}

/// The scenes under `root`: each subfolder holding scans is a scene; scans directly in `root`
/// form one more scene named after `root`.
///
/// # Errors
/// [`TrainError::Io`] for an unreadable folder; [`TrainError::Config`] when no scene has two scans.
pub fn find_scenes(root: &Path) -> Result<Vec<Scene>> {
    let entries = read_dir_sorted(root)?;
    let mut scenes = Vec::new();
    let own: Vec<PathBuf> = entries.iter().filter(|p| is_scan(p)).cloned().collect();
    if !own.is_empty() {
        let name = root
            .file_name()
            .map_or_else(|| "scans".into(), |n| n.to_string_lossy().into_owned());
        scenes.push(Scene { name, scans: own });
    }
    for dir in entries.iter().filter(|p| p.is_dir()) {
        let scans: Vec<PathBuf> = read_dir_sorted(dir)?
            .into_iter()
            .filter(|p| is_scan(p))
            .collect();
        if !scans.is_empty() {
            scenes.push(Scene {
                name: dir
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned(),
                scans,
            });
        }
    }
    if !scenes.iter().any(|s| s.scans.len() >= 2) {
        return Err(TrainError::Config(format!(
            "{}: no folder holds two scans ({}) to pair",
            root.display(),
            SCAN_EXTENSIONS.join(", ")
        )));
    }
    Ok(scenes)
}

/// Every pair `i < j` of each scene with `j - i <= max_gap` (`None`: every pair), scene by scene.
pub fn candidate_pairs(scenes: &[Scene], max_gap: Option<usize>) -> Vec<Candidate> {
    let mut out = Vec::new();
    for scene in scenes {
        let n = scene.scans.len();
        for i in 0..n {
            let last = max_gap.map_or(n, |g| (i + g + 1).min(n));
            for j in i + 1..last {
                out.push(Candidate {
                    scene: scene.name.clone(),
                    ref_index: i,
                    src_index: j,
                    ref_path: scene.scans[i].clone(),
                    src_path: scene.scans[j].clone(),
                });
            }
        }
    }
    out
}

/// The candidate pairs of `scans`: those a CSV file lists ([`read_candidates`]; `max_gap` does
/// not apply), or the pairs of a folder's scenes ([`find_scenes`], [`candidate_pairs`]).
///
/// # Errors
/// As [`read_candidates`] and [`find_scenes`].
pub fn candidates(scans: &Path, max_gap: Option<usize>) -> Result<Vec<Candidate>> {
    if is_csv(scans) {
        read_candidates(scans)
    } else {
        Ok(candidate_pairs(&find_scenes(scans)?, max_gap))
    }
}

/// Whether `scans` names a CSV of candidate pairs rather than a folder.
pub fn is_csv(scans: &Path) -> bool {
    scans
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("csv"))
}

/// The candidate pairs a CSV lists: the header `scene,ref,src`, then one pair a line, scan paths
/// relative to the CSV's folder (or absolute). Pairs stay within their scene; a scene's scans are
/// numbered in the order they first appear (the loop check joins pairs by those numbers).
///
/// # Errors
/// [`TrainError::Io`] for an unreadable file; [`TrainError::Config`] naming the file and line for
/// a bad header, a short line, a scan paired with itself or a scan file that does not exist, and
/// for a list without pairs.
pub fn read_candidates(csv: &Path) -> Result<Vec<Candidate>> {
    let text = std::fs::read_to_string(csv).map_err(|source| TrainError::Io {
        path: csv.to_path_buf(),
        source,
    })?;
    let bad = |line: usize, what: String| {
        TrainError::Config(format!("{} line {line}: {what}", csv.display()))
    };
    let base = csv.parent().unwrap_or(Path::new("."));
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let header: Vec<&str> = lines
        .next()
        .map(|(_, h)| h.split(',').map(str::trim).collect())
        .unwrap_or_default();
    if header != ["scene", "ref", "src"] {
        return Err(bad(1, "expected the header scene,ref,src".into()));
    }
    // Each scene's scans in order of first appearance: (scene, scans).
    let mut scenes: Vec<(String, Vec<PathBuf>)> = Vec::new();
    let mut out = Vec::new();
    for (index, l) in lines {
        let line = index + 1;
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        let [scene, ref_, src] = fields[..] else {
            return Err(bad(
                line,
                format!("expected 3 fields, got {}", fields.len()),
            ));
        };
        if ref_ == src {
            return Err(bad(line, format!("{ref_} is paired with itself")));
        }
        let k = match scenes.iter().position(|(name, _)| name == scene) {
            Some(k) => k,
            None => {
                scenes.push((scene.to_string(), Vec::new()));
                scenes.len() - 1
            }
        };
        let mut index_of = |file: &str| -> Result<(usize, PathBuf)> {
            let path = base.join(file);
            if !path.is_file() {
                return Err(bad(line, format!("no scan file {}", path.display())));
            }
            let scans = &mut scenes[k].1;
            let i = scans.iter().position(|p| *p == path).unwrap_or_else(|| {
                scans.push(path.clone());
                scans.len() - 1
            });
            Ok((i, path))
        };
        let (ref_index, ref_path) = index_of(ref_)?;
        let (src_index, src_path) = index_of(src)?;
        out.push(Candidate {
            scene: scene.to_string(),
            ref_index,
            src_index,
            ref_path,
            src_path,
        });
    }
    if out.is_empty() {
        return Err(bad(1, "no pairs listed".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_subfolders_and_pairs_stay_within_a_scene_and_the_gap() {
        let dir = tempfile::tempdir().unwrap();
        for (scene, n) in [("kitchen", 4), ("hall", 2), ("empty", 0)] {
            let d = dir.path().join(scene);
            std::fs::create_dir(&d).unwrap();
            for k in 0..n {
                std::fs::write(d.join(format!("scan_{k}.ply")), "").unwrap();
            }
            std::fs::write(d.join("notes.txt"), "").unwrap();
        }
        let scenes = find_scenes(dir.path()).unwrap();
        let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["hall", "kitchen"]);
        let all = candidate_pairs(&scenes, None);
        assert_eq!(all.len(), 1 + 6);
        let near = candidate_pairs(&scenes, Some(1));
        let kitchen: Vec<(usize, usize)> = near
            .iter()
            .filter(|c| c.scene == "kitchen")
            .map(|c| (c.ref_index, c.src_index))
            .collect();
        assert_eq!(kitchen, [(0, 1), (1, 2), (2, 3)]);
        assert!(
            near.iter()
                .all(|c| c.ref_path.parent() == c.src_path.parent())
        );

        let lonely = tempfile::tempdir().unwrap();
        std::fs::write(lonely.path().join("one.ply"), "").unwrap();
        assert!(matches!(
            find_scenes(lonely.path()),
            Err(TrainError::Config(_))
        ));
        assert!(matches!(
            find_scenes(&lonely.path().join("missing")),
            Err(TrainError::Io { .. })
        ));
    }

    #[test]
    fn a_csv_lists_its_own_pairs_numbered_per_scene_and_bad_lines_are_named() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["a.ply", "b.ply", "c.ply", "hall/x.ply", "hall/y.ply"] {
            let path = dir.path().join(name);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, "").unwrap();
        }
        let csv = dir.path().join("pairs.csv");
        std::fs::write(
            &csv,
            "scene,ref,src\nroom,b.ply,c.ply\nhall,hall/x.ply,hall/y.ply\nroom,a.ply,b.ply\n",
        )
        .unwrap();
        let pairs = candidates(&csv, Some(0)).unwrap();
        let got: Vec<(&str, usize, usize)> = pairs
            .iter()
            .map(|c| (c.scene.as_str(), c.ref_index, c.src_index))
            .collect();
        // max_gap does not thin a list: the user chose these pairs.
        assert_eq!(got, [("room", 0, 1), ("hall", 0, 1), ("room", 2, 0)]);
        assert_eq!(pairs[2].ref_path, dir.path().join("a.ply"));
        for (text, expected) in [
            ("scene,a,b\n", "line 1: expected the header"),
            ("scene,ref,src\nroom,a.ply\n", "line 2: expected 3 fields"),
            ("scene,ref,src\nroom,a.ply,a.ply\n", "paired with itself"),
            ("scene,ref,src\nroom,a.ply,gone.ply\n", "no scan file"),
            ("scene,ref,src\n", "no pairs"),
        ] {
            std::fs::write(&csv, text).unwrap();
            let message = read_candidates(&csv).unwrap_err().to_string();
            assert!(
                message.contains(expected) && message.contains("pairs.csv"),
                "{message}"
            );
        }
    }
}
