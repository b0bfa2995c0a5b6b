//! Helpers shared by the text formats and text headers: lines, UTF-8 and numbers.

use std::path::Path;
use std::str::FromStr;

use super::owned;
use crate::CloudError;

/// Iterates over `bytes` split at `\n` (a trailing `\r` removed), with 1-based line numbers starting after
/// `first_line - 1` lines. A final empty piece after a trailing newline is not yielded.
pub(super) fn lines(bytes: &[u8], first_line: usize) -> impl Iterator<Item = (usize, &[u8])> {
    let body = bytes.strip_suffix(b"\n").unwrap_or(bytes);
    let pieces = if bytes.is_empty() {
        None
    } else {
        Some(body.split(|&b| b == b'\n'))
    };
    pieces
        .into_iter()
        .flatten()
        .enumerate()
        .map(move |(i, line)| (first_line + i, line.strip_suffix(b"\r").unwrap_or(line)))
}

/// The line as UTF-8 text.
pub(super) fn utf8<'a>(path: &Path, line: usize, bytes: &'a [u8]) -> Result<&'a str, CloudError> {
    std::str::from_utf8(bytes).map_err(|_| CloudError::InvalidUtf8 {
        path: owned(path),
        line,
    })
}

/// Parses one token as a number of type `T`.
pub(super) fn number<T: FromStr>(path: &Path, line: usize, token: &str) -> Result<T, CloudError> {
    token.parse().map_err(|_| invalid_number(path, line, token))
}

/// The `InvalidNumber` error, the token shortened so that a huge garbage token stays readable.
pub(super) fn invalid_number(path: &Path, line: usize, token: &str) -> CloudError {
    CloudError::InvalidNumber {
        path: owned(path),
        line,
        token: token.chars().take(40).collect(),
    }
}

/// Position just past the first line that equals `marker` (after trimming), and the number of lines up to it.
pub(super) fn find_line_end(bytes: &[u8], start: usize, marker: &[u8]) -> Option<(usize, usize)> {
    let mut pos = start;
    let mut num_lines = 0;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |i| pos + i);
        num_lines += 1;
        if bytes[pos..end].trim_ascii() == marker {
            return Some(((end + 1).min(bytes.len()), num_lines));
        }
        pos = end + 1;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_strip_carriage_returns_and_skip_the_piece_after_the_last_newline() {
        let got: Vec<_> = lines(b"a\r\nb\n\nc\n", 5).collect();
        assert_eq!(
            got,
            vec![
                (5, &b"a"[..]),
                (6, &b"b"[..]),
                (7, &b""[..]),
                (8, &b"c"[..])
            ]
        );
        assert_eq!(lines(b"", 1).count(), 0);
        assert_eq!(lines(b"x", 1).collect::<Vec<_>>(), vec![(1, &b"x"[..])]);
    }

    #[test]
    fn find_line_end_returns_offset_after_marker_line_and_line_count() {
        let bytes = b"ply\nformat ascii 1.0\nend_header\r\n1 2 3\n";
        let (end, count) = find_line_end(bytes, 0, b"end_header").unwrap();
        assert_eq!(&bytes[end..], b"1 2 3\n");
        assert_eq!(count, 3);
        assert!(find_line_end(b"ply\nno marker", 0, b"end_header").is_none());
    }
}
