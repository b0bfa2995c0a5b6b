//! Plain-text columns (`.xyz`, `.txt`, `.csv`): whitespace- or comma-separated, `#` comments.

use std::fmt::Write as _;
use std::path::Path;

use super::{Decoded, Encoding, color_byte, owned, text};
use crate::{CloudError, PointCloud};

/// Column indices of each attribute.
#[derive(Debug, PartialEq)]
struct Columns {
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    colors: Option<[usize; 3]>,
    intensity: Option<usize>,
}

fn split(line: &str) -> impl Iterator<Item = &str> {
    line.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
}

/// Column names from a comment such as `# x y z nx ny nz`, when its first three names are `x y z`.
fn named_columns(comment: &str) -> Option<Vec<String>> {
    let names: Vec<String> = split(comment).map(str::to_ascii_lowercase).collect();
    (names.len() >= 3 && names[..3] == ["x", "y", "z"]).then_some(names)
}

fn columns_from_names(names: &[String]) -> Columns {
    let find = |n: &str| names.iter().position(|name| name == n);
    let find3 = |n: [&str; 3]| Some([find(n[0])?, find(n[1])?, find(n[2])?]);
    Columns {
        xyz: [0, 1, 2],
        normals: find3(["nx", "ny", "nz"]).or_else(|| find3(["normal_x", "normal_y", "normal_z"])),
        colors: find3(["red", "green", "blue"]).or_else(|| find3(["r", "g", "b"])),
        intensity: find("intensity").or_else(|| find("i")),
    }
}

pub(super) fn decode(bytes: &[u8], path: &Path) -> Result<Decoded, CloudError> {
    let mut names: Option<Vec<String>> = None;
    let mut layout: Option<(usize, Columns)> = None;
    let mut cloud = PointCloud::default();
    let mut values: Vec<&str> = Vec::new();
    for (line, raw) in text::lines(bytes, 1) {
        let full = text::utf8(path, line, raw)?;
        let (content, comment) = match full.split_once('#') {
            Some((content, comment)) => (content, Some(comment)),
            None => (full, None),
        };
        if layout.is_none() && names.is_none() {
            names = comment.and_then(named_columns);
        }
        values.clear();
        for token in split(content) {
            text::number::<f64>(path, line, token)?;
            values.push(token);
        }
        if values.is_empty() {
            continue;
        }
        let (num_columns, columns) = layout.get_or_insert_with(|| {
            let columns = match &names {
                Some(names) if names.len() == values.len() => columns_from_names(names),
                _ => Columns {
                    xyz: [0, 1, 2],
                    normals: None,
                    colors: None,
                    intensity: (values.len() == 4).then_some(3),
                },
            };
            (values.len(), columns)
        });
        if values.len() != *num_columns || values.len() < 3 {
            return Err(CloudError::ColumnCount {
                path: owned(path),
                line,
                expected: (*num_columns).max(3),
                found: values.len(),
            });
        }
        // Parsed straight to f32 (not through f64) so a value written with `{}` reads back bit-exact.
        let float = |i: usize| text::number::<f32>(path, line, values[i]);
        let float3 = |c: [usize; 3]| -> Result<[f32; 3], CloudError> {
            Ok([float(c[0])?, float(c[1])?, float(c[2])?])
        };
        cloud.points.push(float3(columns.xyz)?);
        if let Some(c) = columns.normals {
            cloud.normals.get_or_insert_with(Vec::new).push(float3(c)?);
        }
        if let Some(c) = columns.colors {
            let byte =
                |i: usize| text::number::<f64>(path, line, values[i]).map(|v| color_byte(v, false));
            let color = [byte(c[0])?, byte(c[1])?, byte(c[2])?];
            cloud.colors.get_or_insert_with(Vec::new).push(color);
        }
        if let Some(i) = columns.intensity {
            cloud.intensity.get_or_insert_with(Vec::new).push(float(i)?);
        }
    }
    let fields = match (&layout, names) {
        (Some((n, _)), Some(names)) if names.len() == *n => names,
        (Some((n, columns)), _) => (0..*n)
            .map(|c| match c {
                0..3 => ["x", "y", "z"][c].to_string(),
                _ if columns.intensity == Some(c) => "intensity".to_string(),
                _ => format!("column_{c}"),
            })
            .collect(),
        (None, _) => Vec::new(),
    };
    Ok(Decoded {
        cloud,
        encoding: Encoding::Ascii,
        fields,
    })
}

pub(super) fn encode(cloud: &PointCloud) -> Vec<u8> {
    let mut out = String::from("# x y z");
    if cloud.normals.is_some() {
        out.push_str(" nx ny nz");
    }
    if cloud.colors.is_some() {
        out.push_str(" red green blue");
    }
    if cloud.intensity.is_some() {
        out.push_str(" intensity");
    }
    out.push('\n');
    for (i, p) in cloud.points.iter().enumerate() {
        let _ = write!(out, "{} {} {}", p[0], p[1], p[2]);
        if let Some(n) = &cloud.normals {
            let _ = write!(out, " {} {} {}", n[i][0], n[i][1], n[i][2]);
        }
        if let Some(c) = &cloud.colors {
            let _ = write!(out, " {} {} {}", c[i][0], c[i][1], c[i][2]);
        }
        if let Some(v) = &cloud.intensity {
            let _ = write!(out, " {}", v[i]);
        }
        out.push('\n');
    }
    out.into_bytes()
}
