//! Readers for benchmark ground truth: gt.log, gt.info, gt_overlap.log and pair CSVs.
//!
//! Conventions (shared/data/3dmatch_test_samples/README.md): a gt.log record `i j n` followed by
//! a 4×4 matrix maps fragment `j` (src) into fragment `i` (ref), `p_ref = T · p_src`; the pair
//! CSVs hold the same transform row-major in `t00..t33`. gt.log rotations are printed with 8
//! decimals and are not exactly orthonormal, so every reader keeps the raw matrix (for the
//! covariance error, which inverts it as the reference does) and an [`Isometry3`] whose rotation
//! is projected onto SO(3) (for RRE/RTE).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Matrix4, Matrix6, RowVector4, Vector3};
use se3et_geometry::{se3, so3};
use serde::{Deserialize, Serialize};

use crate::RegistrationError;

/// One gt.log record.
#[derive(Debug, Clone, PartialEq)]
pub struct LogEntry {
    /// Reference fragment id (first header number, `frag_id0`).
    pub ref_id: usize,
    /// Source fragment id (second header number, `frag_id1`).
    pub src_id: usize,
    /// Number of fragments of the scene (third header number).
    pub num_fragments: usize,
    /// The transform as printed.
    pub ref_from_src_matrix: Matrix4<f64>,
    /// The transform with its rotation projected onto SO(3).
    pub ref_from_src: Isometry3<f64>,
}

/// One gt.info record: the 6×6 information matrix of a pair.
#[derive(Debug, Clone, PartialEq)]
pub struct InfoEntry {
    /// Reference fragment id.
    pub ref_id: usize,
    /// Source fragment id.
    pub src_id: usize,
    /// Number of fragments of the scene.
    pub num_fragments: usize,
    /// The information matrix Σ of [`crate::metrics::covariance_error`].
    pub information: Matrix6<f64>,
}

/// One gt_overlap.log line `ref,src,overlap`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OverlapEntry {
    /// Reference fragment id.
    pub ref_id: usize,
    /// Source fragment id.
    pub src_id: usize,
    /// Overlap ratio.
    pub overlap: f64,
}

/// A benchmark pair with everything known about its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruthPair {
    /// Scene name (3DMatch) or sequence number (KITTI).
    pub scene: String,
    /// Reference fragment / frame id.
    pub ref_id: usize,
    /// Source fragment / frame id.
    pub src_id: usize,
    /// The transform as stored in the file.
    pub ref_from_src_matrix: Matrix4<f64>,
    /// The transform with its rotation projected onto SO(3).
    pub ref_from_src: Isometry3<f64>,
    /// Overlap ratio, where the source gives one.
    pub overlap: Option<f64>,
    /// The gt.info information matrix, where the source gives one.
    pub information: Option<Matrix6<f64>>,
    /// The `benchmark` column of `pairs.csv` ("3DMatch", "3DLoMatch", "none"), where present.
    pub benchmark: Option<String>,
}

/// Reads a gt.log file (5 lines per pair: `i j n`, then 4 rows of 4 numbers).
///
/// # Errors
/// [`RegistrationError::Io`] if the file cannot be read, [`RegistrationError::Parse`] (file and
/// line) for a malformed record or a matrix that is not a rigid transform.
pub fn read_gt_log(path: &Path) -> Result<Vec<LogEntry>, RegistrationError> {
    let text = read_text(path)?;
    records(path, &text, 5)?
        .into_iter()
        .map(|rec| {
            let (ref_id, src_id, num_fragments) = header(path, rec[0])?;
            let rows = number_rows::<4>(path, &rec[1..])?;
            let m = Matrix4::from_fn(|r, c| rows[r][c]);
            Ok(LogEntry {
                ref_id,
                src_id,
                num_fragments,
                ref_from_src_matrix: m,
                ref_from_src: rigid(path, rec[1].0, &m)?,
            })
        })
        .collect()
}

/// Reads a gt.info file (7 lines per pair: `i j n`, then 6 rows of 6 numbers).
///
/// # Errors
/// As [`read_gt_log`].
pub fn read_gt_info(path: &Path) -> Result<Vec<InfoEntry>, RegistrationError> {
    let text = read_text(path)?;
    records(path, &text, 7)?
        .into_iter()
        .map(|rec| {
            let (ref_id, src_id, num_fragments) = header(path, rec[0])?;
            let rows = number_rows::<6>(path, &rec[1..])?;
            Ok(InfoEntry {
                ref_id,
                src_id,
                num_fragments,
                information: Matrix6::from_fn(|r, c| rows[r][c]),
            })
        })
        .collect()
}

/// Reads a gt_overlap.log file (one `ref,src,overlap` line per pair).
///
/// # Errors
/// As [`read_gt_log`].
pub fn read_gt_overlap(path: &Path) -> Result<Vec<OverlapEntry>, RegistrationError> {
    let text = read_text(path)?;
    numbered_lines(&text)
        .into_iter()
        .map(|(line, l)| {
            let fields: Vec<&str> = l.split(',').map(str::trim).collect();
            if fields.len() != 3 {
                return Err(parse_error(
                    path,
                    line,
                    format!("expected 3 comma-separated fields, got {}", fields.len()),
                ));
            }
            Ok(OverlapEntry {
                ref_id: parse_field(path, line, "ref id", fields[0])?,
                src_id: parse_field(path, line, "src id", fields[1])?,
                overlap: parse_field(path, line, "overlap", fields[2])?,
            })
        })
        .collect()
}

/// Reads a pair CSV: `pairs.csv`, `3DMatch_pairs.csv` / `3DLoMatch_pairs.csv` (columns `scene,
/// ref_id, src_id, overlap | overlap_benchmark, [benchmark], t00..t33`) or `KITTI_test_pairs.csv`
/// (`seq, ref_frame, src_frame, t00..t33`). Columns are found by header name.
///
/// # Errors
/// [`RegistrationError::Io`], or [`RegistrationError::Parse`] for a missing column, a short row,
/// a bad number or a matrix that is not a rigid transform.
pub fn read_pairs_csv(path: &Path) -> Result<Vec<GroundTruthPair>, RegistrationError> {
    let text = read_text(path)?;
    let mut rows = numbered_lines(&text).into_iter();
    let Some((header_line, header_text)) = rows.next() else {
        return Err(parse_error(
            path,
            1,
            "empty file, expected a header".to_string(),
        ));
    };
    let columns: Vec<&str> = header_text.split(',').map(str::trim).collect();
    let find = |names: &[&str]| columns.iter().position(|c| names.contains(c));
    let need = |names: &[&str]| {
        find(names).ok_or_else(|| {
            parse_error(
                path,
                header_line,
                format!("missing column {}", names.join(" or ")),
            )
        })
    };
    let scene_col = need(&["scene", "seq"])?;
    let ref_col = need(&["ref_id", "ref_frame"])?;
    let src_col = need(&["src_id", "src_frame"])?;
    let overlap_col = find(&["overlap", "overlap_benchmark"]);
    let benchmark_col = find(&["benchmark"]);
    let t_cols: Vec<usize> = (0..16)
        .map(|k| need(&[format!("t{}{}", k / 4, k % 4).as_str()]))
        .collect::<Result<_, _>>()?;

    rows.map(|(line, l)| {
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        if fields.len() != columns.len() {
            return Err(parse_error(
                path,
                line,
                format!("expected {} fields, got {}", columns.len(), fields.len()),
            ));
        }
        let mut m = Matrix4::zeros();
        for (k, &c) in t_cols.iter().enumerate() {
            m[(k / 4, k % 4)] = parse_field(path, line, "transform entry", fields[c])?;
        }
        Ok(GroundTruthPair {
            scene: fields[scene_col].to_string(),
            ref_id: parse_field(path, line, "ref id", fields[ref_col])?,
            src_id: parse_field(path, line, "src id", fields[src_col])?,
            ref_from_src: rigid(path, line, &m)?,
            ref_from_src_matrix: m,
            overlap: overlap_col
                .map(|c| parse_field(path, line, "overlap", fields[c]))
                .transpose()?,
            information: None,
            benchmark: benchmark_col.map(|c| fields[c].to_string()),
        })
    })
    .collect()
}

/// Reads one scene directory holding `gt.log`, `gt.info` and `gt_overlap.log`, and joins them by
/// `(ref_id, src_id)`: one pair per gt.log record, in file order, with its information matrix
/// and overlap.
///
/// # Errors
/// The readers' errors, and [`RegistrationError::Parse`] if a gt.log pair has no gt.info record.
pub fn read_scene_dir(dir: &Path) -> Result<Vec<GroundTruthPair>, RegistrationError> {
    let scene = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let log = read_gt_log(&dir.join("gt.log"))?;
    let info_path = dir.join("gt.info");
    let info = gt_info_table(&info_path)?;
    let overlap_path = dir.join("gt_overlap.log");
    let overlap: BTreeMap<(usize, usize), f64> = if overlap_path.exists() {
        read_gt_overlap(&overlap_path)?
            .into_iter()
            .map(|e| ((e.ref_id, e.src_id), e.overlap))
            .collect()
    } else {
        BTreeMap::new()
    };
    log.into_iter()
        .enumerate()
        .map(|(k, e)| {
            let information = info.get(&(e.ref_id, e.src_id)).copied().ok_or_else(|| {
                parse_error(
                    &info_path,
                    0,
                    format!(
                        "no record for pair {} {} (gt.log line {})",
                        e.ref_id,
                        e.src_id,
                        5 * k + 1
                    ),
                )
            })?;
            Ok(GroundTruthPair {
                scene: scene.clone(),
                ref_id: e.ref_id,
                src_id: e.src_id,
                ref_from_src_matrix: e.ref_from_src_matrix,
                ref_from_src: e.ref_from_src,
                overlap: overlap.get(&(e.ref_id, e.src_id)).copied(),
                information: Some(information),
                benchmark: None,
            })
        })
        .collect()
}

/// Reads every scene directory under a benchmark root (e.g. `gt_logs/3DMatch`), scenes sorted by
/// name, pairs in gt.log order.
///
/// # Errors
/// [`RegistrationError::Io`] if the root cannot be listed, and the errors of [`read_scene_dir`].
pub fn read_benchmark_dir(root: &Path) -> Result<Vec<GroundTruthPair>, RegistrationError> {
    let io = |source| RegistrationError::Io {
        path: root.to_path_buf(),
        source,
    };
    let mut dirs: Vec<PathBuf> = fs::read_dir(root)
        .map_err(io)?
        .map(|e| e.map(|e| e.path()).map_err(io))
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .filter(|p| p.join("gt.log").is_file())
        .collect();
    dirs.sort();
    let mut pairs = Vec::new();
    for dir in dirs {
        pairs.extend(read_scene_dir(&dir)?);
    }
    Ok(pairs)
}

/// Gives pairs read from a CSV their gt.info information matrices (a CSV carries none): each pair
/// whose `benchmark` names a list (not `none`) takes the record of `(ref_id, src_id)` in
/// `<root>/<benchmark>/<scene>/gt.info` (`root` as `gt_logs`, holding `3DMatch/` and
/// `3DLoMatch/`). Pairs without a list, or absent from their scene's gt.info, keep none. Returns
/// how many pairs received one.
///
/// # Errors
/// [`RegistrationError::Io`] naming the gt.info file a listed pair needs when it cannot be read,
/// and the errors of [`read_gt_info`].
pub fn attach_gt_info(
    pairs: &mut [GroundTruthPair],
    root: &Path,
) -> Result<usize, RegistrationError> {
    let mut files: BTreeMap<PathBuf, BTreeMap<(usize, usize), Matrix6<f64>>> = BTreeMap::new();
    let mut attached = 0;
    for pair in pairs.iter_mut() {
        let Some(list) = pair.benchmark.as_deref().filter(|b| *b != "none") else {
            continue;
        };
        let path = root.join(list).join(&pair.scene).join("gt.info");
        if !files.contains_key(&path) {
            let table = gt_info_table(&path)?;
            files.insert(path.clone(), table);
        }
        if let Some(information) = files[&path].get(&(pair.ref_id, pair.src_id)) {
            pair.information = Some(*information);
            attached += 1;
        }
    }
    Ok(attached)
}

/// A gt.info file as a table from `(ref_id, src_id)` to its information matrix.
fn gt_info_table(path: &Path) -> Result<BTreeMap<(usize, usize), Matrix6<f64>>, RegistrationError> {
    Ok(read_gt_info(path)?
        .into_iter()
        .map(|e| ((e.ref_id, e.src_id), e.information))
        .collect())
}

/// `(1-based line number, text)` of a line.
type Line<'a> = (usize, &'a str);

fn read_text(path: &Path) -> Result<String, RegistrationError> {
    fs::read_to_string(path).map_err(|source| RegistrationError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The non-empty lines with their 1-based numbers.
fn numbered_lines(text: &str) -> Vec<Line<'_>> {
    text.lines()
        .enumerate()
        .map(|(k, l)| (k + 1, l))
        .filter(|(_, l)| !l.trim().is_empty())
        .collect()
}

/// Splits the non-empty lines into records of `size` lines.
fn records<'a>(
    path: &Path,
    text: &'a str,
    size: usize,
) -> Result<Vec<Vec<Line<'a>>>, RegistrationError> {
    let lines = numbered_lines(text);
    if !lines.len().is_multiple_of(size) {
        let last = lines.last().map_or(1, |l| l.0);
        return Err(parse_error(
            path,
            last,
            format!(
                "{} non-empty lines is not a multiple of {size} (truncated record?)",
                lines.len()
            ),
        ));
    }
    Ok(lines.chunks(size).map(<[Line<'a>]>::to_vec).collect())
}

fn header(path: &Path, (line, text): Line<'_>) -> Result<(usize, usize, usize), RegistrationError> {
    let fields: Vec<&str> = text.split_whitespace().collect();
    if fields.len() != 3 {
        return Err(parse_error(
            path,
            line,
            format!("expected a header `i j n`, got {text:?}"),
        ));
    }
    Ok((
        parse_field(path, line, "ref id", fields[0])?,
        parse_field(path, line, "src id", fields[1])?,
        parse_field(path, line, "fragment count", fields[2])?,
    ))
}

fn number_rows<const N: usize>(
    path: &Path,
    rows: &[Line<'_>],
) -> Result<Vec<[f64; N]>, RegistrationError> {
    rows.iter()
        .map(|&(line, text)| {
            let fields: Vec<&str> = text.split_whitespace().collect();
            if fields.len() != N {
                return Err(parse_error(
                    path,
                    line,
                    format!("expected {N} numbers, got {}", fields.len()),
                ));
            }
            let mut row = [0.0f64; N];
            for (v, f) in row.iter_mut().zip(fields) {
                *v = parse_field(path, line, "matrix entry", f)?;
                if !v.is_finite() {
                    return Err(parse_error(
                        path,
                        line,
                        format!("matrix entry {f:?} is not finite"),
                    ));
                }
            }
            Ok(row)
        })
        .collect()
}

/// How far from orthonormal a stored rotation may be. Looser than the geometry crate's default:
/// the official 3DMatch metadata holds rotations off by up to ~1.03e-3 (`3DMatch_pairs.csv` line
/// 411), which the reference uses as they are.
pub const ROTATION_ORTHOGONALITY_TOLERANCE: f64 = 1e-2;

/// Checks that `m` is `[R t; 0 0 0 1]` with `R` a rotation up to storage rounding, and projects
/// `R` onto SO(3).
fn rigid(path: &Path, line: usize, m: &Matrix4<f64>) -> Result<Isometry3<f64>, RegistrationError> {
    let bad = |reason: String| parse_error(path, line, format!("not a rigid transform: {reason}"));
    let last_row = m.fixed_view::<1, 4>(3, 0).into_owned();
    if (last_row - RowVector4::new(0.0, 0.0, 0.0, 1.0)).amax() > se3::LAST_ROW_TOLERANCE {
        return Err(bad(format!("last row is {last_row}, expected [0 0 0 1]")));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orthogonality = (r.transpose() * r - Matrix3::identity()).amax();
    if r.determinant() <= 0.0 || orthogonality > ROTATION_ORTHOGONALITY_TOLERANCE {
        return Err(bad(format!(
            "rotation block has det {:.6} and |RᵀR − I| = {orthogonality:.3e}",
            r.determinant()
        )));
    }
    let rotation = so3::try_project_to_so3(&r).map_err(|e| bad(e.to_string()))?;
    let translation = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(se3::isometry_from_rotation_translation(
        &rotation,
        &translation,
    ))
}

fn parse_field<T: std::str::FromStr>(
    path: &Path,
    line: usize,
    what: &str,
    text: &str,
) -> Result<T, RegistrationError> {
    text.parse()
        .map_err(|_| parse_error(path, line, format!("cannot parse {what} from {text:?}")))
}

fn parse_error(path: &Path, line: usize, reason: String) -> RegistrationError {
    RegistrationError::Parse {
        path: path.to_path_buf(),
        line,
        reason,
    }
}
