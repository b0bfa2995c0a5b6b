//! Binary scalar types shared by the PLY and PCD readers.

/// A fixed-size numeric type in a binary record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    /// Size in bytes.
    pub(super) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    /// Decodes one value from the first [`Scalar::size`] bytes of `bytes`, widened to f64.
    ///
    /// Callers slice `bytes` to at least `size()` bytes after their own bounds check.
    pub(super) fn read(self, bytes: &[u8], big_endian: bool) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let mut raw = [0u8; $n];
                raw.copy_from_slice(&bytes[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(raw)
                } else {
                    <$t>::from_le_bytes(raw)
                }
            }};
        }
        match self {
            Scalar::I8 => f64::from(get!(i8, 1)),
            Scalar::U8 => f64::from(get!(u8, 1)),
            Scalar::I16 => f64::from(get!(i16, 2)),
            Scalar::U16 => f64::from(get!(u16, 2)),
            Scalar::I32 => f64::from(get!(i32, 4)),
            Scalar::U32 => f64::from(get!(u32, 4)),
            // 64-bit integers lose precision past 2^53; coordinates never need it.
            Scalar::I64 => get!(i64, 8) as f64,
            Scalar::U64 => get!(u64, 8) as f64,
            Scalar::F32 => f64::from(get!(f32, 4)),
            Scalar::F64 => get!(f64, 8),
        }
    }

    /// Decodes one value as f32 (exact for f32 data, rounded otherwise).
    pub(super) fn read_f32(self, bytes: &[u8], big_endian: bool) -> f32 {
        // f32 -> f64 -> f32 is exact, so the f32 case needs no special path.
        self.read(bytes, big_endian) as f32
    }

    /// Decodes one value's raw bits as u32 (for PCD's packed `rgb`, stored as a float or an integer).
    pub(super) fn read_bits_u32(self, bytes: &[u8], big_endian: bool) -> u32 {
        match self {
            // The raw bits, not through f64: an rgba with alpha 0xff is a NaN pattern whose payload must survive.
            Scalar::F32 | Scalar::I32 | Scalar::U32 => {
                let mut raw = [0u8; 4];
                raw.copy_from_slice(&bytes[..4]);
                if big_endian {
                    u32::from_be_bytes(raw)
                } else {
                    u32::from_le_bytes(raw)
                }
            }
            _ => self.read(bytes, big_endian) as u32,
        }
    }
}
