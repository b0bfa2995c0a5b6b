//! A list of scan pairs with a pose each, as CSV: the pseudo-labelled pairs `se3et adapt` writes
//! (`round_K/pseudo_pairs.csv`) and trains on, or any list of pairs with known poses.
//!
//! ```text
//! scene,ref,src,source,score,overlap,t00,...,t33
//! kitchen,kitchen/scan_000.ply,kitchen/scan_003.ply,se3et/ransac-1000,1.42,0.35,...
//! ```
//! `ref` and `src` are scan files in any format `se3et` reads; a relative path is relative to
//! the list's folder. `t` is `ref_from_src` row by row. `score` and `overlap` may be empty.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4};
use se3et_geometry::se3;

use crate::error::{DataError, Result};

/// One listed pair.
#[derive(Debug, Clone, PartialEq)]
pub struct ListedPair {
    /// The scene (folder) both scans belong to.
    pub scene: String,
    /// The reference scan.
    pub ref_path: PathBuf,
    /// The source scan.
    pub src_path: PathBuf,
    /// Where the pose came from (a method or hypothesis name; `gt` for ground truth).
    pub source: String,
    /// The pose's verification score, when it has one.
    pub score: Option<f64>,
    /// Estimated share of overlap, when known.
    pub overlap: Option<f64>,
    /// `p_ref = ref_from_src · p_src`.
    pub ref_from_src: Isometry3<f64>,
}

const HEADER: [&str; 6] = ["scene", "ref", "src", "source", "score", "overlap"];

fn parse_error(path: &Path, line: usize, message: String) -> DataError {
    DataError::Parse {
        path: path.to_path_buf(),
        line,
        reason: message,
    }
}

/// Text of a field, refused when it would break the CSV.
fn field<'a>(path: &Path, line: usize, name: &str, text: &'a str) -> Result<&'a str> {
    if text.contains([',', '\n', '\r']) {
        return Err(parse_error(
            path,
            line,
            format!("{name} {text:?} holds a comma or a line break"),
        ));
    }
    Ok(text)
}

/// Writes `pairs` to `path` (paths as given).
///
/// # Errors
/// [`DataError::Parse`] for a name or path holding a comma or line break, [`DataError::Io`].
pub fn write_pair_list(path: &Path, pairs: &[ListedPair]) -> Result<()> {
    let mut text = HEADER.join(",");
    for k in 0..16 {
        write!(text, ",t{}{}", k / 4, k % 4).expect("writing to a String");
    }
    text.push('\n');
    for (k, p) in pairs.iter().enumerate() {
        let line = k + 2;
        let optional = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.6}"));
        write!(
            text,
            "{},{},{},{},{},{}",
            field(path, line, "scene", &p.scene)?,
            field(path, line, "ref", &p.ref_path.to_string_lossy())?,
            field(path, line, "src", &p.src_path.to_string_lossy())?,
            field(path, line, "source", &p.source)?,
            optional(p.score),
            optional(p.overlap),
        )
        .expect("writing to a String");
        let m = se3::matrix_from_isometry(&p.ref_from_src);
        for k in 0..16 {
            // Round-trip precision: the list is training data.
            write!(text, ",{:e}", m[(k / 4, k % 4)]).expect("writing to a String");
        }
        text.push('\n');
    }
    std::fs::write(path, text).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a pair list; relative scan paths are resolved against the list's folder.
///
/// # Errors
/// [`DataError::Io`]; [`DataError::Parse`] naming the line for a wrong header, a short row, a bad
/// number or a matrix that is not rigid.
pub fn read_pair_list(path: &Path) -> Result<Vec<ListedPair>> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(parse_error(path, 1, "empty file, expected a header".into()));
    };
    let columns: Vec<&str> = header.split(',').map(str::trim).collect();
    if columns.len() != HEADER.len() + 16 || columns[..HEADER.len()] != HEADER {
        return Err(parse_error(
            path,
            1,
            format!(
                "expected the header {},t00,...,t33, got {header:?}",
                HEADER.join(",")
            ),
        ));
    }
    lines
        .map(|(index, l)| {
            let line = index + 1;
            let fields: Vec<&str> = l.split(',').map(str::trim).collect();
            if fields.len() != columns.len() {
                return Err(parse_error(
                    path,
                    line,
                    format!("expected {} fields, got {}", columns.len(), fields.len()),
                ));
            }
            let number = |name: &str, text: &str| -> Result<f64> {
                text.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| parse_error(path, line, format!("{name}: bad number {text:?}")))
            };
            let optional = |name: &str, text: &str| -> Result<Option<f64>> {
                (!text.is_empty()).then(|| number(name, text)).transpose()
            };
            let mut m = Matrix4::zeros();
            for k in 0..16 {
                m[(k / 4, k % 4)] = number("transform entry", fields[HEADER.len() + k])?;
            }
            let ref_from_src = se3::isometry_from_matrix(&m)
                .map_err(|e| parse_error(path, line, format!("transform: {e}")))?;
            Ok(ListedPair {
                scene: fields[0].to_string(),
                ref_path: base.join(fields[1]),
                src_path: base.join(fields[2]),
                source: fields[3].to_string(),
                score: optional("score", fields[4])?,
                overlap: optional("overlap", fields[5])?,
                ref_from_src,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn pair(k: usize) -> ListedPair {
        ListedPair {
            scene: "kitchen".into(),
            ref_path: PathBuf::from(format!("kitchen/scan_{k}.ply")),
            src_path: PathBuf::from(format!("kitchen/scan_{}.ply", k + 1)),
            source: "se3et/ransac-1000".into(),
            score: k.is_multiple_of(2).then_some(1.25),
            overlap: Some(0.3),
            ref_from_src: Isometry3::from_parts(
                Translation3::new(0.1 * k as f64, -0.2, 1.0 / 3.0),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -1.1, 2.0 + k as f64)),
            ),
        }
    }

    #[test]
    fn a_written_list_reads_back_with_paths_under_its_folder() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pairs.csv");
        let pairs: Vec<ListedPair> = (0..3).map(pair).collect();
        write_pair_list(&path, &pairs).unwrap();
        let back = read_pair_list(&path).unwrap();
        assert_eq!(back.len(), 3);
        for (a, b) in pairs.iter().zip(&back) {
            assert_eq!(b.ref_path, dir.path().join(&a.ref_path));
            assert_eq!((&a.scene, &a.source), (&b.scene, &b.source));
            assert_eq!(a.score.is_some(), b.score.is_some());
            let d = se3::matrix_from_isometry(&a.ref_from_src)
                - se3::matrix_from_isometry(&b.ref_from_src);
            assert!(d.amax() < 1e-12, "{d}");
        }
    }

    #[test]
    fn bad_lists_are_typed_errors_naming_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pairs.csv");
        let mut bad = pair(0);
        bad.source = "a,b".into();
        assert!(matches!(
            write_pair_list(&path, &[bad]),
            Err(DataError::Parse { line: 2, .. })
        ));
        write_pair_list(&path, &[pair(0), pair(1)]).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let broken = text.replacen(",0.300000,", ",x,", 2);
        std::fs::write(&path, broken).unwrap();
        assert!(matches!(
            read_pair_list(&path),
            Err(DataError::Parse { line: 2, .. })
        ));
        std::fs::write(&path, "scene,ref\n").unwrap();
        assert!(matches!(
            read_pair_list(&path),
            Err(DataError::Parse { line: 1, .. })
        ));
        assert!(matches!(
            read_pair_list(&dir.path().join("missing.csv")),
            Err(DataError::Io { .. })
        ));
    }
}
