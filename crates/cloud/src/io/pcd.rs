//! PCD (v0.5 to v0.7; ascii, binary and binary_compressed reading; ascii, binary and binary_compressed writing).

use std::fmt::Write as _;
use std::path::Path;

use super::scalar::Scalar;
use super::{Decoded, Encoding, lzf, owned, text};
use crate::{CloudError, PointCloud};

struct Field {
    name: String,
    scalar: Scalar,
    count: usize,
    /// Byte offset of the field within a point record.
    offset: usize,
    /// Index of the field's first token within an ascii line.
    column: usize,
}

struct Header {
    fields: Vec<Field>,
    num_points: usize,
    encoding: Encoding,
    data_start: usize,
    num_lines: usize,
    record_size: usize,
    num_columns: usize,
}

fn bad_header(path: &Path, reason: impl Into<String>) -> CloudError {
    CloudError::BadHeader {
        path: owned(path),
        reason: reason.into(),
    }
}

fn scalar_from(type_code: &str, size: usize) -> Option<Scalar> {
    Some(match (type_code, size) {
        ("F", 4) => Scalar::F32,
        ("F", 8) => Scalar::F64,
        ("I", 1) => Scalar::I8,
        ("I", 2) => Scalar::I16,
        ("I", 4) => Scalar::I32,
        ("I", 8) => Scalar::I64,
        ("U", 1) => Scalar::U8,
        ("U", 2) => Scalar::U16,
        ("U", 4) => Scalar::U32,
        ("U", 8) => Scalar::U64,
        _ => return None,
    })
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header, CloudError> {
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let (mut width, mut height, mut points) = (None, None, None);
    let mut pos = 0;
    let mut line_no = 0;
    let encoding = loop {
        if pos >= bytes.len() {
            return Err(bad_header(path, "no DATA line"));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |i| pos + i);
        line_no += 1;
        let raw = &bytes[pos..end];
        pos = (end + 1).min(bytes.len());
        let line = std::str::from_utf8(raw)
            .map_err(|_| bad_header(path, format!("line {line_no} is not ASCII")))?
            .trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_ascii_whitespace();
        let key = words.next().unwrap_or_default().to_ascii_uppercase();
        let values: Vec<&str> = words.collect();
        let numbers = |what: &str| -> Result<Vec<usize>, CloudError> {
            values
                .iter()
                .map(|v| {
                    v.parse().map_err(|_| {
                        bad_header(path, format!("line {line_no}: bad {what} value `{v}`"))
                    })
                })
                .collect()
        };
        let single = |what: &str| -> Result<usize, CloudError> {
            match numbers(what)?.as_slice() {
                [n] => Ok(*n),
                _ => Err(bad_header(
                    path,
                    format!("line {line_no}: {what} needs one value"),
                )),
            }
        };
        match key.as_str() {
            "VERSION" => {}
            "FIELDS" | "COLUMNS" => names = Some(values.iter().map(|v| v.to_string()).collect()),
            "SIZE" => sizes = Some(numbers("SIZE")?),
            "TYPE" => types = Some(values.iter().map(|v| v.to_ascii_uppercase()).collect()),
            "COUNT" => counts = Some(numbers("COUNT")?),
            "WIDTH" => width = Some(single("WIDTH")?),
            "HEIGHT" => height = Some(single("HEIGHT")?),
            "POINTS" => points = Some(single("POINTS")?),
            "VIEWPOINT" => {
                let valid = values.len() == 7 && values.iter().all(|v| v.parse::<f64>().is_ok());
                if !valid {
                    return Err(bad_header(
                        path,
                        format!("line {line_no}: VIEWPOINT needs 7 numbers"),
                    ));
                }
            }
            "DATA" => {
                break match values.first().map(|v| v.to_ascii_lowercase()).as_deref() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary") => Encoding::Binary,
                    Some("binary_compressed") => Encoding::BinaryCompressed,
                    other => {
                        return Err(bad_header(
                            path,
                            format!(
                                "line {line_no}: unknown DATA kind `{}`",
                                other.unwrap_or("")
                            ),
                        ));
                    }
                };
            }
            other => {
                return Err(bad_header(
                    path,
                    format!("line {line_no}: unknown keyword `{other}`"),
                ));
            }
        }
    };
    let names = names.ok_or_else(|| bad_header(path, "no FIELDS line"))?;
    let sizes = sizes.ok_or_else(|| bad_header(path, "no SIZE line"))?;
    let types = types.ok_or_else(|| bad_header(path, "no TYPE line"))?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    if names.is_empty() {
        return Err(bad_header(path, "FIELDS is empty"));
    }
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(bad_header(
            path,
            format!(
                "{} FIELDS but {} SIZE, {} TYPE and {} COUNT entries",
                names.len(),
                sizes.len(),
                types.len(),
                counts.len()
            ),
        ));
    }
    let num_points = match (points, width, height) {
        (Some(p), Some(w), h) => {
            let wh = w.checked_mul(h.unwrap_or(1));
            if wh != Some(p) {
                return Err(bad_header(
                    path,
                    format!(
                        "WIDTH * HEIGHT = {w} * {} disagrees with POINTS {p}",
                        h.unwrap_or(1)
                    ),
                ));
            }
            p
        }
        (Some(p), None, _) => p,
        (None, Some(w), h) => w
            .checked_mul(h.unwrap_or(1))
            .ok_or_else(|| bad_header(path, "WIDTH * HEIGHT overflows"))?,
        (None, None, _) => return Err(bad_header(path, "neither POINTS nor WIDTH")),
    };
    let mut fields = Vec::with_capacity(names.len());
    let (mut offset, mut column) = (0usize, 0usize);
    for (((name, size), type_code), count) in names.into_iter().zip(sizes).zip(types).zip(counts) {
        let scalar = scalar_from(&type_code, size).ok_or_else(|| CloudError::UnsupportedType {
            path: owned(path),
            field: name.clone(),
            type_name: format!("{type_code}{size}"),
        })?;
        if count == 0 {
            return Err(bad_header(path, format!("field `{name}` has COUNT 0")));
        }
        let width = count
            .checked_mul(size)
            .ok_or_else(|| bad_header(path, format!("field `{name}` is too wide")))?;
        fields.push(Field {
            name,
            scalar,
            count,
            offset,
            column,
        });
        offset = offset
            .checked_add(width)
            .ok_or_else(|| bad_header(path, "records are too wide"))?;
        column = column.saturating_add(count);
    }
    Ok(Header {
        fields,
        num_points,
        encoding,
        data_start: pos,
        num_lines: line_no,
        record_size: offset,
        num_columns: column,
    })
}

/// Which fields hold each attribute.
struct FieldMap {
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    rgb: Option<usize>,
    intensity: Option<usize>,
}

impl FieldMap {
    fn new(fields: &[Field], path: &Path) -> Result<Self, CloudError> {
        let find = |name: &str| {
            fields
                .iter()
                .position(|f| f.name.eq_ignore_ascii_case(name))
        };
        let mut xyz = [0; 3];
        for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
            *slot = find(name).ok_or_else(|| CloudError::MissingField {
                path: owned(path),
                field: name.to_string(),
            })?;
        }
        let normals = (|| Some([find("normal_x")?, find("normal_y")?, find("normal_z")?]))();
        let rgb = find("rgb")
            .or_else(|| find("rgba"))
            .filter(|&f| fields[f].scalar.size() == 4);
        Ok(Self {
            xyz,
            normals,
            rgb,
            intensity: find("intensity"),
        })
    }

    fn empty_cloud(&self, capacity: usize) -> PointCloud {
        PointCloud {
            points: Vec::with_capacity(capacity),
            normals: self.normals.map(|_| Vec::with_capacity(capacity)),
            colors: self.rgb.map(|_| Vec::with_capacity(capacity)),
            intensity: self.intensity.map(|_| Vec::with_capacity(capacity)),
        }
    }
}

fn unpack_rgb(bits: u32) -> [u8; 3] {
    [(bits >> 16) as u8, (bits >> 8) as u8, bits as u8]
}

pub(super) fn decode(bytes: &[u8], path: &Path) -> Result<Decoded, CloudError> {
    let header = parse_header(bytes, path)?;
    let map = FieldMap::new(&header.fields, path)?;
    let data = &bytes[header.data_start..];
    let cloud = match header.encoding {
        Encoding::Ascii => decode_ascii(&header, &map, data, path)?,
        _ => decode_binary(&header, &map, data, path)?,
    };
    Ok(Decoded {
        cloud,
        encoding: header.encoding,
        fields: header.fields.into_iter().map(|f| f.name).collect(),
    })
}

fn decode_binary(
    header: &Header,
    map: &FieldMap,
    data: &[u8],
    path: &Path,
) -> Result<PointCloud, CloudError> {
    let n = header.num_points;
    let expected = n.checked_mul(header.record_size).ok_or_else(|| {
        bad_header(
            path,
            format!("{n} points of {} bytes overflow", header.record_size),
        )
    })?;
    let decompressed;
    let (body, columns) = if header.encoding == Encoding::BinaryCompressed {
        let sizes = data.get(..8).ok_or_else(|| CloudError::Decompress {
            path: owned(path),
            reason: "missing the 8-byte size header".to_string(),
        })?;
        let compressed_len = u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]) as usize;
        let uncompressed_len =
            u32::from_le_bytes([sizes[4], sizes[5], sizes[6], sizes[7]]) as usize;
        if uncompressed_len != expected {
            return Err(CloudError::Decompress {
                path: owned(path),
                reason: format!(
                    "uncompressed size {uncompressed_len} but {n} points of {} bytes need {expected}",
                    header.record_size
                ),
            });
        }
        let stream = &data[8..];
        if stream.len() < compressed_len {
            return Err(CloudError::Truncated {
                path: owned(path),
                what: "compressed data",
                expected: compressed_len,
                found: stream.len(),
                unit: "bytes".to_string(),
            });
        }
        if stream.len() > compressed_len {
            return Err(CloudError::TooMuchData {
                path: owned(path),
                declared: compressed_len,
                unit: "compressed bytes".to_string(),
                extra: format!("{} bytes", stream.len() - compressed_len),
            });
        }
        decompressed =
            lzf::decompress(stream, expected).map_err(|reason| CloudError::Decompress {
                path: owned(path),
                reason,
            })?;
        (&decompressed[..], true)
    } else {
        if data.len() < expected {
            return Err(CloudError::Truncated {
                path: owned(path),
                what: "binary data",
                expected: n,
                found: data.len() / header.record_size.max(1),
                unit: "points".to_string(),
            });
        }
        if data.len() > expected {
            return Err(CloudError::TooMuchData {
                path: owned(path),
                declared: n,
                unit: "points".to_string(),
                extra: format!("{} bytes", data.len() - expected),
            });
        }
        (data, false)
    };
    // The first value of `field` for point `i`: records are contiguous in `binary`; `binary_compressed` stores one
    // column per field (all points' values of field 0, then field 1, ...).
    let value = |i: usize, field: usize| -> &[u8] {
        let f = &header.fields[field];
        let start = if columns {
            n * f.offset + i * f.count * f.scalar.size()
        } else {
            i * header.record_size + f.offset
        };
        &body[start..start + f.scalar.size()]
    };
    let read =
        |i: usize, field: usize| header.fields[field].scalar.read_f32(value(i, field), false);
    let mut cloud = map.empty_cloud(n);
    for i in 0..n {
        cloud.points.push(map.xyz.map(|f| read(i, f)));
        if let (Some(normals), Some(slots)) = (cloud.normals.as_mut(), map.normals) {
            normals.push(slots.map(|f| read(i, f)));
        }
        if let (Some(colors), Some(f)) = (cloud.colors.as_mut(), map.rgb) {
            colors.push(unpack_rgb(
                header.fields[f].scalar.read_bits_u32(value(i, f), false),
            ));
        }
        if let (Some(intensity), Some(f)) = (cloud.intensity.as_mut(), map.intensity) {
            intensity.push(read(i, f));
        }
    }
    Ok(cloud)
}

fn decode_ascii(
    header: &Header,
    map: &FieldMap,
    data: &[u8],
    path: &Path,
) -> Result<PointCloud, CloudError> {
    let n = header.num_points;
    let mut cloud = map.empty_cloud(n.min(data.len() / 2 + 1));
    let mut lines =
        text::lines(data, header.num_lines + 1).filter(|(_, raw)| !raw.trim_ascii().is_empty());
    let mut tokens = Vec::with_capacity(header.num_columns.min(1024));
    for i in 0..n {
        let Some((line, raw)) = lines.next() else {
            return Err(CloudError::Truncated {
                path: owned(path),
                what: "ascii data",
                expected: n,
                found: i,
                unit: "points".to_string(),
            });
        };
        tokens.clear();
        tokens.extend(text::utf8(path, line, raw)?.split_ascii_whitespace());
        if tokens.len() != header.num_columns {
            return Err(CloudError::ColumnCount {
                path: owned(path),
                line,
                expected: header.num_columns,
                found: tokens.len(),
            });
        }
        for token in &tokens {
            text::number::<f64>(path, line, token)?;
        }
        let read = |f: usize| -> Result<f32, CloudError> {
            let token = tokens[header.fields[f].column];
            // f32 fields parse straight to f32 so the value is exactly the one written.
            text::number::<f32>(path, line, token)
        };
        cloud
            .points
            .push([read(map.xyz[0])?, read(map.xyz[1])?, read(map.xyz[2])?]);
        if let (Some(normals), Some(s)) = (cloud.normals.as_mut(), map.normals) {
            normals.push([read(s[0])?, read(s[1])?, read(s[2])?]);
        }
        if let (Some(colors), Some(f)) = (cloud.colors.as_mut(), map.rgb) {
            let token = tokens[header.fields[f].column];
            let bits = if header.fields[f].scalar == Scalar::F32 {
                text::number::<f32>(path, line, token)?.to_bits()
            } else {
                text::number::<f64>(path, line, token)? as u32
            };
            colors.push(unpack_rgb(bits));
        }
        if let (Some(intensity), Some(f)) = (cloud.intensity.as_mut(), map.intensity) {
            intensity.push(read(f)?);
        }
    }
    let extra = lines.count();
    if extra > 0 {
        return Err(CloudError::TooMuchData {
            path: owned(path),
            declared: n,
            unit: "points".to_string(),
            extra: format!("{extra} more lines"),
        });
    }
    Ok(cloud)
}

pub(super) fn encode(cloud: &PointCloud, encoding: Encoding) -> Vec<u8> {
    let mut names = vec!["x", "y", "z"];
    if cloud.normals.is_some() {
        names.extend(["normal_x", "normal_y", "normal_z"]);
    }
    if cloud.colors.is_some() {
        names.push("rgb");
    }
    if cloud.intensity.is_some() {
        names.push("intensity");
    }
    let repeat = |s: &str| vec![s; names.len()].join(" ");
    let data = match encoding {
        Encoding::Ascii => "ascii",
        Encoding::BinaryCompressed => "binary_compressed",
        _ => "binary",
    };
    let n = cloud.len();
    let header = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\nCOUNT {}\n\
         WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n",
        names.join(" "),
        repeat("4"),
        repeat("F"),
        repeat("1"),
    );
    // Every field is one f32; rgb is PCL's packed 0x00RRGGBB reinterpreted as a float.
    let record = |i: usize| -> Vec<f32> {
        let mut values = cloud.points[i].to_vec();
        if let Some(normals) = &cloud.normals {
            values.extend(normals[i]);
        }
        if let Some(colors) = &cloud.colors {
            let [r, g, b] = colors[i].map(u32::from);
            values.push(f32::from_bits(r << 16 | g << 8 | b));
        }
        if let Some(intensity) = &cloud.intensity {
            values.push(intensity[i]);
        }
        values
    };
    let mut out = header.into_bytes();
    match encoding {
        Encoding::Ascii => {
            let rgb_index = cloud
                .colors
                .as_ref()
                .map(|_| if cloud.normals.is_some() { 6 } else { 3 });
            let mut line = String::new();
            for i in 0..n {
                line.clear();
                for (k, v) in record(i).into_iter().enumerate() {
                    let sep = if k == 0 { "" } else { " " };
                    // The packed colour is a denormal: exponent notation keeps it short and exact.
                    let _ = if Some(k) == rgb_index {
                        write!(line, "{sep}{v:e}")
                    } else {
                        write!(line, "{sep}{v}")
                    };
                }
                line.push('\n');
                out.extend_from_slice(line.as_bytes());
            }
        }
        Encoding::BinaryCompressed => {
            let records: Vec<Vec<f32>> = (0..n).map(record).collect();
            let mut columns = Vec::with_capacity(n * names.len() * 4);
            for field in 0..names.len() {
                for r in &records {
                    columns.extend_from_slice(&r[field].to_le_bytes());
                }
            }
            let packed = lzf::compress(&columns);
            out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
            out.extend_from_slice(&(columns.len() as u32).to_le_bytes());
            out.extend_from_slice(&packed);
        }
        _ => {
            for i in 0..n {
                for v in record(i) {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
    }
    out
}
