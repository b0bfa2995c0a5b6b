//! PLY (ascii, binary little and big endian): every element is parsed so that lying counts are caught; only the
//! `vertex` element is kept.

use std::fmt::Write as _;
use std::path::Path;

use super::scalar::Scalar;
use super::{Decoded, Encoding, color_byte, owned, text};
use crate::{CloudError, PointCloud};

enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

struct Property {
    name: String,
    kind: Kind,
}

struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

impl Element {
    /// How an instance is called in error messages.
    fn unit(&self) -> String {
        match self.name.as_str() {
            "vertex" => "vertices".to_string(),
            "face" => "faces".to_string(),
            name => format!("`{name}` elements"),
        }
    }
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    data_start: usize,
    num_lines: usize,
}

fn scalar_from_name(name: &str) -> Option<Scalar> {
    Some(match name {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

fn bad_header(path: &Path, reason: impl Into<String>) -> CloudError {
    CloudError::BadHeader {
        path: owned(path),
        reason: reason.into(),
    }
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header, CloudError> {
    let first = bytes.split(|&b| b == b'\n').next().unwrap_or_default();
    if first.trim_ascii() != b"ply" {
        return Err(bad_header(path, "missing `ply` magic on the first line"));
    }
    let (data_start, num_lines) = text::find_line_end(bytes, 0, b"end_header")
        .ok_or_else(|| bad_header(path, "no `end_header` line"))?;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    for (line_no, raw) in text::lines(&bytes[..data_start], 1).skip(1) {
        let line = std::str::from_utf8(raw)
            .map_err(|_| bad_header(path, format!("line {line_no} is not ASCII")))?;
        let mut words = line.split_ascii_whitespace();
        match words.next() {
            None | Some("comment" | "obj_info" | "end_header") => {}
            Some("format") => {
                encoding = Some(match words.next() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::Binary,
                    Some("binary_big_endian") => Encoding::BinaryBigEndian,
                    other => {
                        return Err(bad_header(
                            path,
                            format!("line {line_no}: unknown format `{}`", other.unwrap_or("")),
                        ));
                    }
                });
            }
            Some("element") => {
                let (Some(name), Some(count)) = (words.next(), words.next()) else {
                    return Err(bad_header(
                        path,
                        format!("line {line_no}: incomplete element line"),
                    ));
                };
                let count = count.parse().map_err(|_| {
                    bad_header(path, format!("line {line_no}: bad element count `{count}`"))
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            Some("property") => {
                let words: Vec<&str> = words.collect();
                let element = elements.last_mut().ok_or_else(|| {
                    bad_header(path, format!("line {line_no}: property before any element"))
                })?;
                let lookup = |type_name: &str, field: &str| {
                    scalar_from_name(type_name).ok_or_else(|| CloudError::UnsupportedType {
                        path: owned(path),
                        field: field.to_string(),
                        type_name: type_name.to_string(),
                    })
                };
                let property = match words.as_slice() {
                    ["list", count, item, name] => Property {
                        name: name.to_string(),
                        kind: Kind::List {
                            count: lookup(count, name)?,
                            item: lookup(item, name)?,
                        },
                    },
                    [type_name, name] if *type_name != "list" => Property {
                        name: name.to_string(),
                        kind: Kind::Scalar(lookup(type_name, name)?),
                    },
                    _ => {
                        return Err(bad_header(
                            path,
                            format!("line {line_no}: malformed property line"),
                        ));
                    }
                };
                element.properties.push(property);
            }
            Some(other) => {
                return Err(bad_header(
                    path,
                    format!("line {line_no}: unknown keyword `{other}`"),
                ));
            }
        }
    }
    let encoding = encoding.ok_or_else(|| bad_header(path, "no `format` line"))?;
    Ok(Header {
        encoding,
        elements,
        data_start,
        num_lines,
    })
}

/// How colour channels are scaled to bytes.
#[derive(Clone, Copy)]
enum ColorScale {
    /// Float in `[0, 1]`.
    Unit,
    /// Integer in `[0, 255]`.
    Byte,
    /// 16-bit integer in `[0, 65535]`.
    Short,
}

/// Which slot of a vertex's scalar row holds each attribute.
struct VertexMap {
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    colors: Option<([usize; 3], ColorScale)>,
    intensity: Option<usize>,
}

impl VertexMap {
    fn new(element: &Element, path: &Path) -> Result<Self, CloudError> {
        // Slot = index among the scalar properties (list properties are skipped in the row).
        let mut scalars: Vec<(&str, Scalar)> = Vec::new();
        for property in &element.properties {
            if let Kind::Scalar(scalar) = property.kind {
                scalars.push((&property.name, scalar));
            }
        }
        let find = |name: &str| {
            scalars
                .iter()
                .position(|(n, _)| n.eq_ignore_ascii_case(name))
        };
        let find3 = |names: [&str; 3]| -> Option<[usize; 3]> {
            Some([find(names[0])?, find(names[1])?, find(names[2])?])
        };
        let mut xyz = [0; 3];
        for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
            *slot = find(name).ok_or_else(|| CloudError::MissingField {
                path: owned(path),
                field: name.to_string(),
            })?;
        }
        let normals =
            find3(["nx", "ny", "nz"]).or_else(|| find3(["normal_x", "normal_y", "normal_z"]));
        let colors = [
            ["red", "green", "blue"],
            ["r", "g", "b"],
            ["diffuse_red", "diffuse_green", "diffuse_blue"],
        ]
        .into_iter()
        .find_map(find3)
        .map(|slots| {
            let scale = match scalars[slots[0]].1 {
                Scalar::F32 | Scalar::F64 => ColorScale::Unit,
                Scalar::U16 | Scalar::I16 => ColorScale::Short,
                _ => ColorScale::Byte,
            };
            (slots, scale)
        });
        let intensity = find("intensity").or_else(|| find("scalar_intensity"));
        Ok(Self {
            xyz,
            normals,
            colors,
            intensity,
        })
    }
}

/// Accumulates vertex rows into a cloud.
struct Builder<'a> {
    map: &'a VertexMap,
    cloud: PointCloud,
}

impl<'a> Builder<'a> {
    fn new(map: &'a VertexMap, capacity: usize) -> Self {
        let cloud = PointCloud {
            points: Vec::with_capacity(capacity),
            normals: map.normals.map(|_| Vec::with_capacity(capacity)),
            colors: map.colors.map(|_| Vec::with_capacity(capacity)),
            intensity: map.intensity.map(|_| Vec::with_capacity(capacity)),
        };
        Self { map, cloud }
    }

    fn push(&mut self, row: &[f64]) {
        let get3 = |slots: [usize; 3]| slots.map(|s| row[s] as f32);
        self.cloud.points.push(get3(self.map.xyz));
        if let (Some(normals), Some(slots)) = (self.cloud.normals.as_mut(), self.map.normals) {
            normals.push(get3(slots));
        }
        if let (Some(colors), Some((slots, scale))) = (self.cloud.colors.as_mut(), self.map.colors)
        {
            colors.push(slots.map(|s| match scale {
                ColorScale::Unit => color_byte(row[s], true),
                ColorScale::Byte => color_byte(row[s], false),
                ColorScale::Short => color_byte(row[s] / 257.0, false),
            }));
        }
        if let (Some(intensity), Some(slot)) = (self.cloud.intensity.as_mut(), self.map.intensity) {
            intensity.push(row[slot] as f32);
        }
    }
}

pub(super) fn decode(bytes: &[u8], path: &Path) -> Result<Decoded, CloudError> {
    let header = parse_header(bytes, path)?;
    let vertex_index = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| bad_header(path, "no `vertex` element"))?;
    let vertex = &header.elements[vertex_index];
    let map = VertexMap::new(vertex, path)?;
    let data = &bytes[header.data_start..];
    // Never trust a declared count for an allocation: a vertex needs at least 1 byte (binary) or 2 (ascii).
    let mut builder = Builder::new(&map, vertex.count.min(data.len() / 2 + 1));
    match header.encoding {
        Encoding::Ascii => decode_ascii(&header, vertex_index, data, &mut builder, path)?,
        _ => decode_binary(&header, vertex_index, data, &mut builder, path)?,
    }
    Ok(Decoded {
        cloud: builder.cloud,
        encoding: header.encoding,
        fields: vertex.properties.iter().map(|p| p.name.clone()).collect(),
    })
}

fn list_length(
    value: f64,
    element: &Element,
    index: usize,
    path: &Path,
) -> Result<usize, CloudError> {
    if value.is_finite() && value >= 0.0 && value.fract() == 0.0 && value <= u32::MAX as f64 {
        Ok(value as usize)
    } else {
        Err(CloudError::BadData {
            path: owned(path),
            reason: format!("{} {index}: invalid list length {value}", element.name),
        })
    }
}

fn decode_binary(
    header: &Header,
    vertex_index: usize,
    data: &[u8],
    builder: &mut Builder<'_>,
    path: &Path,
) -> Result<(), CloudError> {
    let big_endian = header.encoding == Encoding::BinaryBigEndian;
    let mut pos = 0;
    let mut row = Vec::new();
    for (element_index, element) in header.elements.iter().enumerate() {
        let keep = element_index == vertex_index;
        let truncated = |found: usize| CloudError::Truncated {
            path: owned(path),
            what: "binary data",
            expected: element.count,
            found,
            unit: element.unit(),
        };
        let fixed: Option<Vec<Scalar>> = element
            .properties
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => Some(s),
                Kind::List { .. } => None,
            })
            .collect();
        if let Some(scalars) = fixed {
            let stride: usize = scalars.iter().map(|s| s.size()).sum();
            let available = data.len() - pos;
            let needed = element
                .count
                .checked_mul(stride)
                .filter(|&n| n <= available);
            let Some(needed) = needed else {
                return Err(truncated(available / stride.max(1)));
            };
            if keep && stride > 0 {
                for record in data[pos..pos + needed].chunks_exact(stride) {
                    row.clear();
                    let mut offset = 0;
                    for scalar in &scalars {
                        row.push(scalar.read(&record[offset..], big_endian));
                        offset += scalar.size();
                    }
                    builder.push(&row);
                }
            }
            pos += needed;
            continue;
        }
        for index in 0..element.count {
            row.clear();
            for property in &element.properties {
                match property.kind {
                    Kind::Scalar(scalar) => {
                        let bytes = data
                            .get(pos..pos + scalar.size())
                            .ok_or_else(|| truncated(index))?;
                        row.push(scalar.read(bytes, big_endian));
                        pos += scalar.size();
                    }
                    Kind::List { count, item } => {
                        let bytes = data
                            .get(pos..pos + count.size())
                            .ok_or_else(|| truncated(index))?;
                        let length =
                            list_length(count.read(bytes, big_endian), element, index, path)?;
                        pos += count.size();
                        let skip = length * item.size();
                        if data.len() - pos < skip {
                            return Err(truncated(index));
                        }
                        pos += skip;
                    }
                }
            }
            if keep {
                builder.push(&row);
            }
        }
    }
    if pos < data.len() {
        let last = header
            .elements
            .last()
            .map_or((0, String::new()), |e| (e.count, e.unit()));
        return Err(CloudError::TooMuchData {
            path: owned(path),
            declared: last.0,
            unit: last.1,
            extra: format!("{} bytes", data.len() - pos),
        });
    }
    Ok(())
}

/// Whitespace-separated tokens of the ascii body, with their line numbers.
struct Tokens<'a, I> {
    lines: I,
    current: std::str::SplitAsciiWhitespace<'a>,
    line: usize,
    path: &'a Path,
}

impl<'a, I: Iterator<Item = (usize, &'a [u8])>> Tokens<'a, I> {
    fn next_token(&mut self) -> Result<Option<(usize, &'a str)>, CloudError> {
        loop {
            if let Some(token) = self.current.next() {
                return Ok(Some((self.line, token)));
            }
            let Some((line, raw)) = self.lines.next() else {
                return Ok(None);
            };
            self.line = line;
            self.current = text::utf8(self.path, line, raw)?.split_ascii_whitespace();
        }
    }
}

fn decode_ascii(
    header: &Header,
    vertex_index: usize,
    data: &[u8],
    builder: &mut Builder<'_>,
    path: &Path,
) -> Result<(), CloudError> {
    let mut tokens = Tokens {
        lines: text::lines(data, header.num_lines + 1),
        current: "".split_ascii_whitespace(),
        line: header.num_lines,
        path,
    };
    let mut row = Vec::new();
    for (element_index, element) in header.elements.iter().enumerate() {
        let truncated = |found: usize| CloudError::Truncated {
            path: owned(path),
            what: "ascii data",
            expected: element.count,
            found,
            unit: element.unit(),
        };
        // An element without properties holds no tokens, whatever its (possibly huge) count.
        let count = if element.properties.is_empty() {
            0
        } else {
            element.count
        };
        for index in 0..count {
            row.clear();
            for property in &element.properties {
                let (line, token) = tokens.next_token()?.ok_or_else(|| truncated(index))?;
                match property.kind {
                    // f32 properties parse straight to f32 so a value written with `{}` reads back bit-exact.
                    Kind::Scalar(Scalar::F32) => {
                        row.push(f64::from(text::number::<f32>(path, line, token)?))
                    }
                    Kind::Scalar(_) => row.push(text::number(path, line, token)?),
                    Kind::List { .. } => {
                        let value: f64 = text::number(path, line, token)?;
                        for _ in 0..list_length(value, element, index, path)? {
                            let (line, token) =
                                tokens.next_token()?.ok_or_else(|| truncated(index))?;
                            text::number::<f64>(path, line, token)?;
                        }
                    }
                }
            }
            if element_index == vertex_index {
                builder.push(&row);
            }
        }
    }
    if tokens.next_token()?.is_some() {
        let extra_lines = 1 + tokens
            .lines
            .filter(|(_, raw)| !raw.trim_ascii().is_empty())
            .count();
        let last = header
            .elements
            .last()
            .map_or((0, String::new()), |e| (e.count, e.unit()));
        return Err(CloudError::TooMuchData {
            path: owned(path),
            declared: last.0,
            unit: last.1,
            extra: format!("{extra_lines} more lines"),
        });
    }
    Ok(())
}

pub(super) fn encode(cloud: &PointCloud, encoding: Encoding) -> Vec<u8> {
    let format = match encoding {
        Encoding::Ascii => "ascii",
        Encoding::BinaryBigEndian => "binary_big_endian",
        _ => "binary_little_endian",
    };
    let mut header = format!(
        "ply\nformat {format} 1.0\ncomment written by se3et\nelement vertex {}\n",
        cloud.len()
    );
    header.push_str("property float x\nproperty float y\nproperty float z\n");
    if cloud.normals.is_some() {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if cloud.colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if cloud.intensity.is_some() {
        header.push_str("property float intensity\n");
    }
    header.push_str("end_header\n");
    let mut out = header.into_bytes();
    let big_endian = encoding == Encoding::BinaryBigEndian;
    let float = |out: &mut Vec<u8>, v: f32| {
        out.extend_from_slice(&if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        });
    };
    let mut line = String::new();
    for i in 0..cloud.len() {
        let point = cloud.points[i];
        let normal = cloud.normals.as_ref().map(|n| n[i]);
        let color = cloud.colors.as_ref().map(|c| c[i]);
        let intensity = cloud.intensity.as_ref().map(|v| v[i]);
        if encoding == Encoding::Ascii {
            line.clear();
            // `{}` prints the shortest decimal that parses back to the same f32.
            let _ = write!(line, "{} {} {}", point[0], point[1], point[2]);
            if let Some(n) = normal {
                let _ = write!(line, " {} {} {}", n[0], n[1], n[2]);
            }
            if let Some(c) = color {
                let _ = write!(line, " {} {} {}", c[0], c[1], c[2]);
            }
            if let Some(v) = intensity {
                let _ = write!(line, " {v}");
            }
            line.push('\n');
            out.extend_from_slice(line.as_bytes());
        } else {
            point.iter().for_each(|&v| float(&mut out, v));
            if let Some(n) = normal {
                n.iter().for_each(|&v| float(&mut out, v));
            }
            if let Some(c) = color {
                out.extend_from_slice(&c);
            }
            if let Some(v) = intensity {
                float(&mut out, v);
            }
        }
    }
    out
}
