//! LZF (liblzf's format, as PCL's `binary_compressed` uses): a bounds-checked decompressor and a greedy compressor.
//!
//! A stream is a sequence of runs. A control byte `c < 32` is followed by `c + 1` literal bytes. Otherwise
//! `len = c >> 5` (7 means "add the next byte"), the next byte is the low half of the back-reference distance, and
//! `len + 2` bytes are copied from `distance = ((c & 31) << 8 | low) + 1` bytes back (overlap allowed).

/// Longest back-reference run: 7 + 255 + 2.
const MAX_MATCH: usize = 264;
/// Farthest back-reference distance: (31 << 8 | 255) + 1.
const MAX_DISTANCE: usize = 8192;
/// Longest literal run.
const MAX_LITERAL: usize = 32;
/// Largest expansion of one input byte: a 3-byte back-reference copies at most 264 bytes.
const MAX_RATIO: usize = 88;

/// Decompresses `input` into exactly `expected_len` bytes.
///
/// # Errors
/// A description of the first inconsistency: a run past the end of the input, a back-reference before the start of
/// the output, or an output length other than `expected_len`.
pub(super) fn decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, String> {
    let too_long = || format!("decompresses to more than the declared {expected_len} bytes");
    // The declared length comes from the file: cap the allocation by what the input can expand to.
    let mut out = Vec::with_capacity(expected_len.min(input.len().saturating_mul(MAX_RATIO)));
    let mut pos = 0;
    while pos < input.len() {
        let ctrl = usize::from(input[pos]);
        pos += 1;
        if ctrl < 32 {
            let len = ctrl + 1;
            let literal = input.get(pos..pos + len).ok_or_else(|| {
                format!(
                    "literal run at byte {} passes the end of the input",
                    pos - 1
                )
            })?;
            if out.len() + len > expected_len {
                return Err(too_long());
            }
            out.extend_from_slice(literal);
            pos += len;
        } else {
            let mut len = ctrl >> 5;
            let ctrl_pos = pos - 1;
            let truncated =
                || format!("back-reference at byte {ctrl_pos} passes the end of the input");
            if len == 7 {
                len += usize::from(*input.get(pos).ok_or_else(truncated)?);
                pos += 1;
            }
            len += 2;
            let low = usize::from(*input.get(pos).ok_or_else(truncated)?);
            pos += 1;
            let distance = ((ctrl & 0x1f) << 8 | low) + 1;
            if distance > out.len() {
                return Err(format!(
                    "back-reference {distance} bytes back at output byte {} points before the start",
                    out.len()
                ));
            }
            if out.len() + len > expected_len {
                return Err(too_long());
            }
            let start = out.len() - distance;
            // Byte by byte: the source may overlap the bytes being written (run-length style).
            for k in start..start + len {
                let byte = out[k];
                out.push(byte);
            }
        }
    }
    if out.len() != expected_len {
        return Err(format!(
            "decompresses to {} bytes but the header declares {expected_len}",
            out.len()
        ));
    }
    Ok(out)
}

/// Compresses `input` greedily with a hash of 3-byte prefixes (any valid LZF stream is accepted by PCL).
pub(super) fn compress(input: &[u8]) -> Vec<u8> {
    const HASH_BITS: u32 = 14;
    let hash = |i: usize| {
        let v = u32::from(input[i]) << 16 | u32::from(input[i + 1]) << 8 | u32::from(input[i + 2]);
        (v.wrapping_mul(2_654_435_761) >> (32 - HASH_BITS)) as usize
    };
    let mut table = vec![usize::MAX; 1 << HASH_BITS];
    let mut out = Vec::with_capacity(input.len() / 2 + 16);
    let mut literal_start = 0;
    let mut pos = 0;
    while pos + 2 < input.len() {
        let slot = hash(pos);
        let candidate = table[slot];
        table[slot] = pos;
        let found = candidate != usize::MAX
            && pos - candidate <= MAX_DISTANCE
            && input[candidate..candidate + 3] == input[pos..pos + 3];
        if !found {
            pos += 1;
            continue;
        }
        let max_len = (input.len() - pos).min(MAX_MATCH);
        let mut len = 3;
        while len < max_len && input[candidate + len] == input[pos + len] {
            len += 1;
        }
        push_literals(&mut out, &input[literal_start..pos]);
        let offset = pos - candidate - 1;
        let stored = len - 2;
        let high = (offset >> 8) as u8;
        if stored < 7 {
            out.push((stored as u8) << 5 | high);
        } else {
            out.push(7 << 5 | high);
            out.push((stored - 7) as u8);
        }
        out.push((offset & 0xff) as u8);
        pos += len;
        literal_start = pos;
    }
    push_literals(&mut out, &input[literal_start..]);
    out
}

fn push_literals(out: &mut Vec<u8>, literals: &[u8]) {
    for chunk in literals.chunks(MAX_LITERAL) {
        out.push((chunk.len() - 1) as u8);
        out.extend_from_slice(chunk);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decompress_expands_a_hand_assembled_stream_with_an_overlapping_back_reference() {
        // Literal "abc" (ctrl 2), then a 9-byte copy from 3 back: len field 7 + extra 0 -> 9, distance 2 + 1.
        let stream = [2, b'a', b'b', b'c', 0xe0, 0x00, 0x02];
        assert_eq!(decompress(&stream, 12).unwrap(), b"abcabcabcabc");
        // Short form: ctrl (1 << 5) | 0 -> len 3, distance 1: run-length of the last byte.
        assert_eq!(decompress(&[0, b'z', 0x20, 0x00], 4).unwrap(), b"zzzz");
    }

    #[test]
    fn decompress_rejects_bad_streams_without_panicking() {
        assert!(
            decompress(&[5, 1, 2], 6)
                .unwrap_err()
                .contains("passes the end")
        );
        assert!(
            decompress(&[0x20, 0x00], 3)
                .unwrap_err()
                .contains("before the start")
        );
        assert!(
            decompress(&[0, 1, 0xe0], 3)
                .unwrap_err()
                .contains("passes the end")
        );
        assert!(
            decompress(&[0, b'z', 0x20, 0x00], 3)
                .unwrap_err()
                .contains("more than")
        );
        assert!(
            decompress(&[0, b'z'], 2)
                .unwrap_err()
                .contains("declares 2")
        );
        assert_eq!(decompress(&[], 0).unwrap(), b"");
    }

    /// The data section of a PCD file: the bytes after the `DATA ...` line.
    fn pcd_data(file: &[u8]) -> &[u8] {
        let at = file.windows(5).position(|w| w == b"DATA ").unwrap();
        let newline = at + file[at..].iter().position(|&b| b == b'\n').unwrap();
        &file[newline + 1..]
    }

    #[test]
    fn decompress_matches_pcd_rs_streams_byte_for_byte() {
        // pcd-rs (an independent LZF encoder) wrote each cloud both compressed and uncompressed; its compressed
        // stream holds the records row by row, so it must decompress to exactly the binary file's data section.
        let pairs: [(&[u8], &[u8]); 2] = [
            (
                include_bytes!("../../tests/data/pcd_rs/output_compressed.pcd"),
                include_bytes!("../../tests/data/pcd_rs/output_binary.pcd"),
            ),
            (
                include_bytes!("../../tests/data/pcd_rs/highly_compressed.pcd"),
                include_bytes!("../../tests/data/pcd_rs/highly_uncompressed.pcd"),
            ),
        ];
        for (compressed, binary) in pairs {
            let data = pcd_data(compressed);
            let size = |k: usize| u32::from_le_bytes(data[k..k + 4].try_into().unwrap()) as usize;
            let stream = &data[8..8 + size(0)];
            assert_eq!(decompress(stream, size(4)).unwrap(), pcd_data(binary));
        }
        // 10,000 points x = 0.1 i, y = sin(0.2 i), z = cos(0.3 i), row by row.
        let data = pcd_data(include_bytes!(
            "../../tests/data/pcd_rs/large_compressed.pcd"
        ));
        let size = |k: usize| u32::from_le_bytes(data[k..k + 4].try_into().unwrap()) as usize;
        let raw = decompress(&data[8..8 + size(0)], size(4)).unwrap();
        assert_eq!(raw.len(), 10_000 * 12);
        for (i, record) in raw.chunks_exact(12).enumerate() {
            let f = i as f32;
            let got: Vec<f32> = record
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            let want = [f * 0.1, (f * 0.2).sin(), (f * 0.3).cos()];
            for k in 0..3 {
                assert!(
                    (got[k] - want[k]).abs() <= 1e-6,
                    "record {i}: {got:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn compress_then_decompress_is_identity_and_shrinks_repetitive_data() {
        let mut data: Vec<u8> = (0..20_000u32)
            .flat_map(|i| ((i / 7) as f32).to_le_bytes())
            .collect();
        data.extend(std::iter::repeat_n(0xab, 1000));
        data.extend((0..=255u8).cycle().take(5000));
        let packed = compress(&data);
        assert!(
            packed.len() < data.len() / 2,
            "{} vs {}",
            packed.len(),
            data.len()
        );
        assert_eq!(decompress(&packed, data.len()).unwrap(), data);
        for tiny in [&b""[..], b"a", b"ab", b"abc", b"aaaa"] {
            assert_eq!(decompress(&compress(tiny), tiny.len()).unwrap(), tiny);
        }
    }
}
