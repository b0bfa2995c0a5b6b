//! The values a pickle decodes to: Python's plain data and numpy's arrays and dtypes.

/// A decoded pickle value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer (also numpy integer scalars).
    Int(i64),
    /// A float (also numpy float scalars).
    Float(f64),
    /// A `str`.
    Str(String),
    /// A `bytes`.
    Bytes(Vec<u8>),
    /// A `list`.
    List(Vec<Value>),
    /// A `tuple`.
    Tuple(Vec<Value>),
    /// A `dict`, entries in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A numpy array.
    Array(NdArray),
    /// A numpy dtype.
    Dtype(Dtype),
    /// An allowed global before it is applied (an intermediate value).
    Global(AllowedGlobal),
    /// `_reconstruct(ndarray, ...)` before its `BUILD` (an intermediate value).
    PendingArray,
}

impl Value {
    /// The value of `key` in a dict with string keys.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(entries) => entries
                .iter()
                .find(|(k, _)| matches!(k, Value::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// A short name of the value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Dict(_) => "dict",
            Value::Array(_) => "ndarray",
            Value::Dtype(_) => "dtype",
            Value::Global(_) => "global",
            Value::PendingArray => "unbuilt ndarray",
        }
    }
}

/// The globals a dataset pickle may reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AllowedGlobal {
    /// `numpy.core.multiarray._reconstruct` (also `numpy._core.multiarray`).
    Reconstruct,
    /// `numpy.ndarray`.
    Ndarray,
    /// `numpy.dtype`.
    Dtype,
    /// `numpy.core.multiarray.scalar`.
    Scalar,
    /// `_codecs.encode` (protocol-2 pickles encode bytes as latin-1 text).
    CodecsEncode,
}

impl AllowedGlobal {
    pub(super) fn lookup(module: &str, name: &str) -> Option<Self> {
        match (module, name) {
            ("numpy.core.multiarray" | "numpy._core.multiarray", "_reconstruct") => {
                Some(Self::Reconstruct)
            }
            ("numpy.core.multiarray" | "numpy._core.multiarray", "scalar") => Some(Self::Scalar),
            ("numpy", "ndarray") => Some(Self::Ndarray),
            ("numpy", "dtype") => Some(Self::Dtype),
            ("_codecs", "encode") => Some(Self::CodecsEncode),
            _ => None,
        }
    }
}

/// Element type of a numpy array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarKind {
    /// IEEE float of `size` bytes (2, 4 or 8).
    Float,
    /// Signed integer.
    Int,
    /// Unsigned integer.
    UInt,
    /// Boolean (1 byte).
    Bool,
}

/// A numpy dtype (simple scalar types only).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    /// Element kind.
    pub kind: ScalarKind,
    /// Bytes per element.
    pub size: usize,
    /// Whether elements are big-endian.
    pub big_endian: bool,
}

impl Dtype {
    pub(super) fn parse(descr: &str) -> Option<Self> {
        let (big_endian, body) = match descr.as_bytes().first() {
            Some(b'>') => (true, &descr[1..]),
            Some(b'<' | b'=' | b'|') => (false, &descr[1..]),
            _ => (false, descr),
        };
        let (kind, size) = match body {
            "f2" => (ScalarKind::Float, 2),
            "f4" => (ScalarKind::Float, 4),
            "f8" => (ScalarKind::Float, 8),
            "i1" => (ScalarKind::Int, 1),
            "i2" => (ScalarKind::Int, 2),
            "i4" => (ScalarKind::Int, 4),
            "i8" => (ScalarKind::Int, 8),
            "u1" => (ScalarKind::UInt, 1),
            "u2" => (ScalarKind::UInt, 2),
            "u4" => (ScalarKind::UInt, 4),
            "u8" => (ScalarKind::UInt, 8),
            "b1" => (ScalarKind::Bool, 1),
            _ => return None,
        };
        Some(Self {
            kind,
            size,
            big_endian,
        })
    }

    /// Decodes one element from exactly `self.size` bytes.
    pub(super) fn decode(&self, bytes: &[u8]) -> f64 {
        let mut buf = [0u8; 8];
        buf[..self.size].copy_from_slice(bytes);
        if self.big_endian {
            buf[..self.size].reverse();
        }
        match (self.kind, self.size) {
            (ScalarKind::Float, 2) => half_to_f64(u16::from_le_bytes([buf[0], buf[1]])),
            (ScalarKind::Float, 4) => {
                f64::from(f32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]))
            }
            (ScalarKind::Float, _) => f64::from_le_bytes(buf),
            (ScalarKind::Int, n) => {
                let shift = 64 - 8 * n as u32;
                ((i64::from_le_bytes(buf) << shift) >> shift) as f64
            }
            (ScalarKind::UInt | ScalarKind::Bool, _) => u64::from_le_bytes(buf) as f64,
        }
    }
}

pub(super) fn half_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f64::from(h & 0x3ff);
    match exp {
        0 => sign * frac * 2f64.powi(-24),
        31 if frac == 0.0 => sign * f64::INFINITY,
        31 => f64::NAN,
        _ => sign * (1.0 + frac / 1024.0) * 2f64.powi(exp - 15),
    }
}

/// A numpy array, elements widened to f64 in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// The shape.
    pub shape: Vec<usize>,
    /// The element type as stored.
    pub dtype: Dtype,
    /// Elements, row-major, as f64 (integers above 2^53 lose precision).
    pub data: Vec<f64>,
}
