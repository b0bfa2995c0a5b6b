//! A small, safe reader for the Python pickles the datasets ship (metadata lists, legacy `.pth`).
//!
//! Only the opcodes those files use are executed, and only an allow-list of globals is
//! recognised: numpy's `_reconstruct`, `ndarray`, `dtype`, `scalar` and `_codecs.encode`. They
//! are interpreted as data constructors, never imported or called; anything else is a typed
//! [`DataError`]. Every allocation is bounded by the input size and the [`PickleLimits`].

mod machine;
mod value;

use std::path::Path;

pub use machine::{PickleLimits, decode};
pub use value::{AllowedGlobal, Dtype, NdArray, ScalarKind, Value};

use crate::error::{DataError, Result};

/// Reads a file holding exactly one pickle (trailing bytes are an error).
///
/// # Errors
/// [`DataError::Io`] or any error of [`decode`].
pub fn read(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let (value, used) = decode(&bytes, path, &PickleLimits::default())?;
    if used != bytes.len() {
        return Err(DataError::PickleMalformed {
            path: path.to_path_buf(),
            offset: used,
            reason: format!("{} trailing bytes after STOP", bytes.len() - used),
        });
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::value::half_to_f64;
    use super::*;

    fn decode_all(bytes: &[u8]) -> Result<Value> {
        decode(bytes, Path::new("test.pkl"), &PickleLimits::default()).map(|(v, _)| v)
    }

    #[test]
    fn protocol2_dict_list_and_scalars_decode_to_their_values() {
        // pickle.dumps({'a': [1, -2, 3.5, 'x'], 'b': (True, None)}, protocol=2)
        let bytes = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01J\xfe\xff\xff\xffG@\x0c\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x03eX\x01\x00\x00\x00bq\x04\x88N\x86q\x05u.";
        let v = decode_all(bytes).unwrap();
        assert_eq!(
            v.get("a"),
            Some(&Value::List(vec![
                Value::Int(1),
                Value::Int(-2),
                Value::Float(3.5),
                Value::Str("x".into())
            ]))
        );
        assert_eq!(
            v.get("b"),
            Some(&Value::Tuple(vec![Value::Bool(true), Value::None]))
        );
    }

    #[test]
    fn os_system_global_is_refused_before_anything_runs() {
        // pickle.dumps of a class whose __reduce__ returns (os.system, ('echo pwned',)), protocol 0-style GLOBAL.
        let bytes = b"cos\nsystem\n(S'echo pwned'\ntR.";
        match decode_all(bytes) {
            Err(DataError::PickleGlobal { module, name, .. }) => {
                assert_eq!((module.as_str(), name.as_str()), ("os", "system"));
            }
            other => panic!("expected PickleGlobal, got {other:?}"),
        }
        // The same through STACK_GLOBAL (protocol 4).
        let bytes =
            b"\x80\x04\x8c\x05posix\x94\x8c\x06system\x94\x93\x94\x8c\x02id\x94\x85\x94R\x94.";
        assert!(matches!(
            decode_all(bytes),
            Err(DataError::PickleGlobal { .. })
        ));
    }

    #[test]
    fn truncated_and_unknown_opcodes_give_typed_errors() {
        assert!(matches!(
            decode_all(b"\x80\x02X\x10\x00\x00\x00abc"),
            Err(DataError::PickleTruncated { needed: 13, .. })
        ));
        assert!(matches!(
            decode_all(b"\x80\x02"),
            Err(DataError::PickleTruncated { .. })
        ));
        assert!(matches!(
            decode_all(b"\x80\x02\x00."),
            Err(DataError::PickleOpcode {
                opcode: 0,
                offset: 2,
                ..
            })
        ));
        // INST (protocol 0 class instantiation) is outside the subset.
        assert!(matches!(
            decode_all(b"ios\nsystem\n."),
            Err(DataError::PickleOpcode { opcode: b'i', .. })
        ));
        assert!(matches!(
            decode_all(b"."),
            Err(DataError::PickleMalformed { .. })
        ));
        assert!(matches!(
            decode_all(b"h\x05."),
            Err(DataError::PickleMalformed { .. })
        ));
    }

    #[test]
    fn array_with_wrong_byte_count_or_huge_shape_is_rejected() {
        let array = |shape: &[u8], data_len: u8| {
            let mut b = b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R(K\x01(".to_vec();
            for d in shape {
                b.extend_from_slice(&[b'K', *d]);
            }
            b.extend_from_slice(b"tcnumpy\ndtype\nX\x02\x00\x00\x00f4K\x00K\x01\x87R(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89C");
            b.push(data_len);
            b.extend(std::iter::repeat_n(0u8, usize::from(data_len)));
            b.extend_from_slice(b"tb.");
            b
        };
        let ok = decode_all(&array(&[2, 1], 8)).unwrap();
        assert!(matches!(ok, Value::Array(NdArray { ref shape, .. }) if shape == &[2, 1]));
        assert!(matches!(
            decode_all(&array(&[2, 1], 7)),
            Err(DataError::PickleMalformed { .. })
        ));
        let limits = PickleLimits {
            max_array_elements: 100,
            ..PickleLimits::default()
        };
        let err = decode(&array(&[255, 255], 0), Path::new("x"), &limits).unwrap_err();
        assert!(matches!(
            err,
            DataError::PickleLimit {
                what: "array elements",
                ..
            }
        ));
    }

    #[test]
    fn deep_nesting_and_shared_mutable_references_are_refused() {
        // 1000 nested lists: "]" x 1000 then "a" x 999 (each appends the inner list to its parent).
        let mut deep = b"\x80\x02".to_vec();
        deep.extend(std::iter::repeat_n(b']', 1000));
        deep.extend(std::iter::repeat_n(b'a', 999));
        deep.push(b'.');
        assert!(matches!(
            decode_all(&deep),
            Err(DataError::PickleLimit {
                what: "nesting depth",
                ..
            })
        ));
        // A list memoized, filled, then fetched again: Python would share it; refused here.
        let shared = b"\x80\x02]q\x00K\x01ah\x00\x86.";
        assert!(matches!(
            decode_all(shared),
            Err(DataError::PickleMalformed { .. })
        ));
        // Copy amplification: one memoized string fetched many times stays within the budget.
        let mut copies = b"\x80\x02X\x40\x00\x00\x00".to_vec();
        copies.extend(std::iter::repeat_n(b'x', 64));
        copies.extend_from_slice(b"q\x00(");
        copies.extend(std::iter::repeat_n(*b"h\x00", 100).flatten());
        copies.extend_from_slice(b"l.");
        let limits = PickleLimits {
            max_copied_nodes: 500,
            ..PickleLimits::default()
        };
        let err = decode(&copies, Path::new("x"), &limits).unwrap_err();
        assert!(matches!(
            err,
            DataError::PickleLimit {
                what: "copied memo nodes",
                ..
            }
        ));
    }

    #[test]
    fn a_memoized_dtype_fetched_after_its_build_keeps_the_byte_order() {
        // dtype('f4') memoized before BUILD sets '>', then fetched for a numpy scalar.
        let bytes = b"\x80\x02cnumpy.core.multiarray\nscalar\nq\x00cnumpy\ndtype\nX\x02\x00\x00\x00f4K\x00K\x01\x87Rq\x01(K\x03X\x01\x00\x00\x00>NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb0h\x00h\x01C\x04\x3f\x80\x00\x00\x86R.";
        assert_eq!(decode_all(bytes).unwrap(), Value::Float(1.0));
    }

    #[test]
    fn half_precision_decoding_matches_known_values() {
        assert_eq!(half_to_f64(0x3c00), 1.0);
        assert_eq!(half_to_f64(0xc000), -2.0);
        assert_eq!(half_to_f64(0x3555), 0.333251953125);
        assert!(half_to_f64(0x7c00).is_infinite());
    }
}
