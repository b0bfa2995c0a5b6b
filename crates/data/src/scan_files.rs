//! Folders of scans: the file extensions se3et reads and the order scans are taken in (file
//! names with numbers compared as numbers, `scan_2` before `scan_10`), shared by `se3et adapt`'s
//! scenes and `se3et map`'s sequences.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

/// File extensions of the scan formats se3et reads.
pub const SCAN_EXTENSIONS: [&str; 6] = ["ply", "pcd", "npy", "xyz", "bin", "pth"];

/// Orders names with runs of digits compared by value, the rest byte-wise.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    fn chunks(s: &str) -> Vec<(bool, &str)> {
        let mut out = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    let (ca, cb) = (chunks(a), chunks(b));
    for ((da, sa), (db, sb)) in ca.iter().zip(&cb) {
        let order = if *da && *db {
            let (ta, tb) = (sa.trim_start_matches('0'), sb.trim_start_matches('0'));
            ta.len().cmp(&tb.len()).then_with(|| ta.cmp(tb))
        } else {
            sa.cmp(sb)
        };
        if order != Ordering::Equal {
            return order;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| a.cmp(b))
}

/// The entries of `dir`, ordered by [`natural_cmp`] of their file names.
///
/// # Errors
/// When the folder cannot be read.
pub fn sorted_entries(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    entries.sort_by(|a, b| {
        natural_cmp(
            &a.file_name().unwrap_or_default().to_string_lossy(),
            &b.file_name().unwrap_or_default().to_string_lossy(),
        )
    });
    Ok(entries)
}

/// Whether `path` is a file with one of the [`SCAN_EXTENSIONS`] (any case).
pub fn is_scan(path: &Path) -> bool {
    path.is_file()
        && path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| SCAN_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// The scan files directly in `dir`, in [`natural_cmp`] order (other files and subfolders are
/// left out).
///
/// # Errors
/// When the folder cannot be read.
pub fn scans_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    Ok(sorted_entries(dir)?
        .into_iter()
        .filter(|p| is_scan(p))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_sort_with_numbers_by_value() {
        let mut names = vec![
            "cloud_bin_10.pth",
            "cloud_bin_2.pth",
            "cloud_bin_1.pth",
            "a.ply",
            "cloud_bin_02.pth",
        ];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            [
                "a.ply",
                "cloud_bin_1.pth",
                "cloud_bin_02.pth",
                "cloud_bin_2.pth",
                "cloud_bin_10.pth"
            ]
        );
    }

    #[test]
    fn a_folder_lists_its_scans_in_natural_order_only() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["scan_10.PLY", "scan_2.npy", "notes.txt", "scan_1.pth"] {
            std::fs::write(dir.path().join(name), "").unwrap();
        }
        std::fs::create_dir(dir.path().join("sub.ply")).unwrap();
        let names: Vec<String> = scans_in(dir.path())
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["scan_1.pth", "scan_2.npy", "scan_10.PLY"]);
        assert!(scans_in(&dir.path().join("missing")).is_err());
    }
}
