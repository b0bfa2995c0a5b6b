//! NumPy `.npy` (format versions 1 to 3): 2-D f32/f64 arrays in either byte order and either memory order.

use std::path::Path;

use super::scalar::Scalar;
use super::{Decoded, Encoding, owned};
use crate::{CloudError, PointCloud};

const MAGIC: &[u8] = b"\x93NUMPY";

fn bad_header(path: &Path, reason: impl Into<String>) -> CloudError {
    CloudError::BadHeader {
        path: owned(path),
        reason: reason.into(),
    }
}

/// A value of the header's Python dict literal.
#[derive(Debug, PartialEq)]
enum Value {
    Str(String),
    Bool(bool),
    Tuple(Vec<usize>),
    /// Anything else (a list for a structured dtype, a number...), kept as text for the error.
    Other(String),
}

/// A minimal parser for the dict literal numpy writes: `{'descr': '<f4', 'fortran_order': False, 'shape': (3, 3), }`.
struct DictParser<'a> {
    text: &'a str,
    pos: usize,
}

impl<'a> DictParser<'a> {
    fn skip_space(&mut self) {
        while self.text[self.pos..].starts_with(|c: char| c.is_ascii_whitespace()) {
            self.pos += 1;
        }
    }

    fn eat(&mut self, c: char) -> bool {
        self.skip_space();
        if self.text[self.pos..].starts_with(c) {
            self.pos += c.len_utf8();
            true
        } else {
            false
        }
    }

    fn string(&mut self) -> Option<String> {
        self.skip_space();
        let quote = self.text[self.pos..]
            .chars()
            .next()
            .filter(|&c| c == '\'' || c == '"')?;
        let rest = &self.text[self.pos + 1..];
        let end = rest.find(quote)?;
        self.pos += end + 2;
        Some(rest[..end].to_string())
    }

    fn value(&mut self) -> Option<Value> {
        self.skip_space();
        let rest = &self.text[self.pos..];
        if rest.starts_with('\'') || rest.starts_with('"') {
            return self.string().map(Value::Str);
        }
        for (word, value) in [("True", true), ("False", false)] {
            if rest.starts_with(word) {
                self.pos += word.len();
                return Some(Value::Bool(value));
            }
        }
        if self.eat('(') {
            let mut items = Vec::new();
            loop {
                if self.eat(')') {
                    return Some(Value::Tuple(items));
                }
                self.skip_space();
                let digits = self.text[self.pos..]
                    .find(|c: char| !c.is_ascii_digit())
                    .unwrap_or(self.text.len() - self.pos);
                items.push(self.text[self.pos..self.pos + digits].parse().ok()?);
                self.pos += digits;
                if !self.eat(',') && !self.text[self.pos..].trim_start().starts_with(')') {
                    return None;
                }
            }
        }
        // Something else (e.g. the list of a structured dtype): take it up to the matching close bracket.
        let mut depth = 0usize;
        for (i, c) in rest.char_indices() {
            match c {
                '[' | '(' | '{' => depth += 1,
                ']' | ')' | '}' if depth > 0 => depth -= 1,
                ',' | '}' if depth == 0 => {
                    self.pos += i;
                    return Some(Value::Other(rest[..i].trim().to_string()));
                }
                _ => {}
            }
            if depth == 0 && matches!(c, ']' | ')') {
                self.pos += i + 1;
                return Some(Value::Other(rest[..=i].trim().to_string()));
            }
        }
        None
    }

    fn dict(mut self) -> Option<Vec<(String, Value)>> {
        if !self.eat('{') {
            return None;
        }
        let mut entries = Vec::new();
        loop {
            if self.eat('}') {
                return Some(entries);
            }
            let key = self.string()?;
            if !self.eat(':') {
                return None;
            }
            entries.push((key, self.value()?));
            if !self.eat(',') {
                return self.eat('}').then_some(entries);
            }
        }
    }
}

pub(super) fn decode(bytes: &[u8], path: &Path) -> Result<Decoded, CloudError> {
    if !bytes.starts_with(MAGIC) {
        return Err(bad_header(path, "missing the \\x93NUMPY magic"));
    }
    let short = || bad_header(path, "file ends inside the header");
    let major = *bytes.get(6).ok_or_else(short)?;
    let (header_len, header_start) = match major {
        1 => {
            let raw = bytes.get(8..10).ok_or_else(short)?;
            (usize::from(u16::from_le_bytes([raw[0], raw[1]])), 10)
        }
        2 | 3 => {
            let raw = bytes.get(8..12).ok_or_else(short)?;
            (
                u32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]) as usize,
                12,
            )
        }
        v => {
            return Err(bad_header(
                path,
                format!("unsupported npy format version {v}"),
            ));
        }
    };
    let header_bytes = bytes
        .get(header_start..header_start + header_len)
        .ok_or_else(short)?;
    let header =
        std::str::from_utf8(header_bytes).map_err(|_| bad_header(path, "header is not UTF-8"))?;
    let entries = DictParser {
        text: header,
        pos: 0,
    }
    .dict()
    .ok_or_else(|| {
        bad_header(
            path,
            format!("cannot parse the header dict `{}`", header.trim()),
        )
    })?;
    let get = |key: &str| {
        entries
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
            .ok_or_else(|| bad_header(path, format!("header has no `{key}`")))
    };
    let (scalar, big_endian) = match get("descr")? {
        Value::Str(descr) => match descr.as_str() {
            "<f4" => (Scalar::F32, false),
            ">f4" => (Scalar::F32, true),
            "<f8" => (Scalar::F64, false),
            ">f8" => (Scalar::F64, true),
            other => {
                return Err(CloudError::NpyDtype {
                    path: owned(path),
                    descr: other.to_string(),
                });
            }
        },
        other => {
            return Err(CloudError::NpyDtype {
                path: owned(path),
                descr: format!("{other:?}"),
            });
        }
    };
    let fortran_order = match get("fortran_order")? {
        Value::Bool(b) => *b,
        _ => return Err(bad_header(path, "`fortran_order` is not True or False")),
    };
    let shape = match get("shape")? {
        Value::Tuple(shape) => shape.clone(),
        _ => return Err(bad_header(path, "`shape` is not a tuple of integers")),
    };
    let [num_rows, num_cols] = shape[..] else {
        return Err(CloudError::NpyShape {
            path: owned(path),
            shape,
        });
    };
    if num_cols < 3 {
        return Err(CloudError::NpyShape {
            path: owned(path),
            shape,
        });
    }
    let data = &bytes[header_start + header_len..];
    let overflow = || bad_header(path, format!("shape {shape:?} overflows"));
    let row_bytes = num_cols.checked_mul(scalar.size()).ok_or_else(overflow)?;
    let expected = num_rows.checked_mul(row_bytes).ok_or_else(overflow)?;
    if data.len() < expected {
        return Err(CloudError::Truncated {
            path: owned(path),
            what: "array data",
            expected: num_rows,
            found: data.len() / row_bytes,
            unit: "rows".to_string(),
        });
    }
    if data.len() > expected {
        return Err(CloudError::TooMuchData {
            path: owned(path),
            declared: num_rows,
            unit: "rows".to_string(),
            extra: format!("{} bytes", data.len() - expected),
        });
    }
    let size = scalar.size();
    let at = |row: usize, col: usize| {
        let index = if fortran_order {
            col * num_rows + row
        } else {
            row * num_cols + col
        };
        scalar.read_f32(&data[index * size..], big_endian)
    };
    let points = (0..num_rows)
        .map(|r| [at(r, 0), at(r, 1), at(r, 2)])
        .collect();
    let intensity = (num_cols == 4).then(|| (0..num_rows).map(|r| at(r, 3)).collect());
    let mut fields: Vec<String> = ["x", "y", "z"].map(String::from).to_vec();
    fields.extend((3..num_cols).map(|c| {
        if num_cols == 4 {
            "intensity".to_string()
        } else {
            format!("column_{c}")
        }
    }));
    Ok(Decoded {
        cloud: PointCloud {
            points,
            intensity,
            ..PointCloud::default()
        },
        encoding: if big_endian {
            Encoding::BinaryBigEndian
        } else {
            Encoding::Binary
        },
        fields,
    })
}

pub(super) fn encode(cloud: &PointCloud, encoding: Encoding) -> Vec<u8> {
    let big_endian = encoding == Encoding::BinaryBigEndian;
    let num_cols = if cloud.intensity.is_some() { 4 } else { 3 };
    let descr = if big_endian { ">f4" } else { "<f4" };
    let mut header = format!(
        "{{'descr': '{descr}', 'fortran_order': False, 'shape': ({}, {num_cols}), }}",
        cloud.len()
    );
    // numpy pads the header with spaces and a newline so that the data starts on a 64-byte boundary.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let mut out = MAGIC.to_vec();
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    let mut push = |v: f32| {
        out.extend_from_slice(&if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        })
    };
    for (i, point) in cloud.points.iter().enumerate() {
        point.iter().for_each(|&v| push(v));
        if let Some(intensity) = &cloud.intensity {
            push(intensity[i]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dict_parser_reads_numpy_headers_with_either_quote_and_odd_spacing() {
        let parse = |s: &str| DictParser { text: s, pos: 0 }.dict();
        let entries =
            parse("{'descr': '<f4', 'fortran_order': False, 'shape': (18977, 3), }").unwrap();
        assert_eq!(
            entries[0],
            ("descr".to_string(), Value::Str("<f4".to_string()))
        );
        assert_eq!(entries[1].1, Value::Bool(false));
        assert_eq!(entries[2].1, Value::Tuple(vec![18977, 3]));
        let entries = parse("{ \"shape\" : ( 5 , ) , \"fortran_order\":True}").unwrap();
        assert_eq!(entries[0].1, Value::Tuple(vec![5]));
        assert_eq!(entries[1].1, Value::Bool(true));
        let entries = parse("{'descr': [('x', '<f4'), ('y', '<f4')], 'shape': ()}").unwrap();
        assert!(matches!(&entries[0].1, Value::Other(s) if s.starts_with('[')));
        assert_eq!(entries[1].1, Value::Tuple(vec![]));
        for bad in [
            "",
            "{",
            "{'a' 1}",
            "{'shape': (1, x)}",
            "{'a': 'unterminated}",
        ] {
            assert!(parse(bad).is_none(), "{bad}");
        }
    }
}
