//! A small, safe reader for the Python pickles the datasets ship (metadata lists, legacy `.pth`).
//!
//! Only the opcodes those files use are executed, and only an allow-list of globals is
//! recognised: numpy's `_reconstruct`, `ndarray`, `dtype`, `scalar` and `_codecs.encode`. They
//! are interpreted as data constructors, never imported or called; anything else is a typed
//! [`DataError`]. Every allocation is bounded by the input size and the [`PickleLimits`].

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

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
    fn lookup(module: &str, name: &str) -> Option<Self> {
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
    fn parse(descr: &str) -> Option<Self> {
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
    fn decode(&self, bytes: &[u8]) -> f64 {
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

fn half_to_f64(h: u16) -> f64 {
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

/// Bounds that keep a hostile pickle from exhausting memory.
#[derive(Debug, Clone, Copy)]
pub struct PickleLimits {
    /// Most values on the stack (including marks).
    pub max_stack: usize,
    /// Highest memo index.
    pub max_memo: usize,
    /// Most array elements in one array.
    pub max_array_elements: usize,
    /// Deepest nesting of containers (keeps drops and walks off the call stack's limit).
    pub max_depth: usize,
    /// Most value nodes copied by memo puts and gets in total (array elements count as nodes).
    pub max_copied_nodes: usize,
}

impl Default for PickleLimits {
    fn default() -> Self {
        Self {
            max_stack: 1 << 20,
            max_memo: 1 << 22,
            max_array_elements: 1 << 28,
            max_depth: 200,
            max_copied_nodes: 1 << 28,
        }
    }
}

/// Decodes one pickle from `bytes`; returns the value and the number of bytes consumed.
///
/// # Errors
/// [`DataError::PickleTruncated`], [`DataError::PickleOpcode`], [`DataError::PickleGlobal`],
/// [`DataError::PickleMalformed`] or [`DataError::PickleLimit`]; `name` labels the error.
pub fn decode(bytes: &[u8], name: &Path, limits: &PickleLimits) -> Result<(Value, usize)> {
    Machine {
        bytes,
        pos: 0,
        name,
        limits,
        stack: Vec::new(),
        memo: Vec::new(),
        copied_nodes: 0,
        pending_dtypes: Vec::new(),
    }
    .run()
}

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

enum Slot {
    Mark,
    Value(Value),
}

struct Machine<'a> {
    bytes: &'a [u8],
    pos: usize,
    name: &'a Path,
    limits: &'a PickleLimits,
    stack: Vec<Slot>,
    memo: Vec<Option<MemoEntry>>,
    copied_nodes: usize,
    /// Memo slots of dtypes memoized but not yet built, innermost last.
    pending_dtypes: Vec<usize>,
}

/// A memo slot. Containers that later opcodes mutate in place (lists, dicts, arrays before their
/// BUILD) are not copied: fetching one back is refused, since a snapshot would silently differ
/// from Python's shared reference; the dataset pickles never fetch them. A dtype is memoized
/// between its REDUCE and its BUILD (numpy's order) and fetched again for later arrays, so its
/// memo slot is updated by that BUILD (see `pending_dtypes`).
#[derive(Clone)]
enum MemoEntry {
    Value(Value),
    Mutable(&'static str),
}

/// Node count and nesting depth of a value (recursion bounded by `PickleLimits::max_depth`,
/// which every container built by the machine respects).
fn measure(value: &Value) -> (usize, usize) {
    let children = |items: &mut dyn Iterator<Item = &Value>| {
        items.fold((1, 1), |(n, d), v| {
            let (vn, vd) = measure(v);
            (n + vn, d.max(vd + 1))
        })
    };
    match value {
        Value::List(items) | Value::Tuple(items) => children(&mut items.iter()),
        Value::Dict(entries) => children(&mut entries.iter().flat_map(|(k, v)| [k, v])),
        Value::Array(a) => (1 + a.data.len(), 1),
        Value::Bytes(b) => (1 + b.len() / 8, 1),
        Value::Str(t) => (1 + t.len() / 8, 1),
        _ => (1, 1),
    }
}

impl Machine<'_> {
    fn path(&self) -> PathBuf {
        self.name.to_path_buf()
    }

    fn malformed(&self, offset: usize, reason: impl Into<String>) -> DataError {
        DataError::PickleMalformed {
            path: self.path(),
            offset,
            reason: reason.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&[u8]> {
        let remaining = self.bytes.len() - self.pos;
        if n > remaining {
            return Err(DataError::PickleTruncated {
                path: self.path(),
                offset: self.pos,
                needed: n - remaining,
            });
        }
        let slice = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(slice)
    }

    fn take_array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn take_len(&mut self, width: usize) -> Result<usize> {
        let mut buf = [0u8; 8];
        buf[..width].copy_from_slice(self.take(width)?);
        usize::try_from(u64::from_le_bytes(buf)).map_err(|_| DataError::PickleTruncated {
            path: self.path(),
            offset: self.pos,
            needed: usize::MAX,
        })
    }

    fn take_line(&mut self) -> Result<String> {
        let rest = &self.bytes[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return Err(DataError::PickleTruncated {
                path: self.path(),
                offset: self.bytes.len(),
                needed: 1,
            });
        };
        let line = std::str::from_utf8(&rest[..end])
            .map_err(|_| self.malformed(self.pos, "GLOBAL name is not UTF-8"))?
            .to_owned();
        self.pos += end + 1;
        Ok(line)
    }

    fn text(&self, offset: usize, raw: &[u8]) -> Result<String> {
        std::str::from_utf8(raw)
            .map(str::to_owned)
            .map_err(|_| self.malformed(offset, "string is not valid UTF-8"))
    }

    fn push(&mut self, value: Value) -> Result<()> {
        if self.stack.len() >= self.limits.max_stack {
            return Err(DataError::PickleLimit {
                path: self.path(),
                what: "stack depth",
                limit: self.limits.max_stack,
            });
        }
        self.stack.push(Slot::Value(value));
        Ok(())
    }

    fn pop(&mut self, offset: usize) -> Result<Value> {
        match self.stack.pop() {
            Some(Slot::Value(v)) => Ok(v),
            Some(Slot::Mark) => Err(self.malformed(offset, "unexpected MARK on the stack")),
            None => Err(self.malformed(offset, "stack underflow")),
        }
    }

    fn top(&mut self, offset: usize) -> Result<&mut Value> {
        match self.stack.last_mut() {
            Some(Slot::Value(v)) => Ok(v),
            _ => Err(DataError::PickleMalformed {
                path: self.name.to_path_buf(),
                offset,
                reason: "expected a value on top of the stack".into(),
            }),
        }
    }

    fn pop_mark(&mut self, offset: usize) -> Result<Vec<Value>> {
        let Some(mark) = self.stack.iter().rposition(|s| matches!(s, Slot::Mark)) else {
            return Err(self.malformed(offset, "no MARK on the stack"));
        };
        let items = self
            .stack
            .drain(mark + 1..)
            .map(|s| match s {
                Slot::Value(v) => v,
                Slot::Mark => Value::None,
            })
            .collect();
        self.stack.pop();
        Ok(items)
    }

    fn memo_put(&mut self, index: usize, offset: usize) -> Result<()> {
        if index >= self.limits.max_memo {
            return Err(DataError::PickleLimit {
                path: self.path(),
                what: "memo size",
                limit: self.limits.max_memo,
            });
        }
        let entry = match self.stack.last() {
            Some(Slot::Value(v @ (Value::List(_) | Value::Dict(_) | Value::PendingArray))) => {
                MemoEntry::Mutable(v.type_name())
            }
            Some(Slot::Value(v @ Value::Dtype(_))) => {
                self.pending_dtypes.push(index);
                MemoEntry::Value(v.clone())
            }
            Some(Slot::Value(v)) => MemoEntry::Value(v.clone()),
            _ => return Err(self.malformed(offset, "memoize with no value on the stack")),
        };
        if let MemoEntry::Value(v) = &entry {
            self.charge_copy(v)?;
        }
        if index >= self.memo.len() {
            self.memo.resize(index + 1, None);
        }
        self.memo[index] = Some(entry);
        Ok(())
    }

    fn memo_get(&mut self, index: usize, offset: usize) -> Result<()> {
        let value = match self.memo.get(index).and_then(Option::as_ref) {
            Some(MemoEntry::Value(v)) => v.clone(),
            Some(MemoEntry::Mutable(kind)) => {
                return Err(self.malformed(
                    offset,
                    format!(
                        "memo {index} is a shared reference to a mutable {kind} (not supported)"
                    ),
                ));
            }
            None => {
                return Err(self.malformed(offset, format!("memo {index} read before it was set")));
            }
        };
        self.charge_copy(&value)?;
        self.push(value)
    }

    fn charge_copy(&mut self, value: &Value) -> Result<()> {
        self.copied_nodes = self.copied_nodes.saturating_add(measure(value).0);
        if self.copied_nodes > self.limits.max_copied_nodes {
            return Err(DataError::PickleLimit {
                path: self.path(),
                what: "copied memo nodes",
                limit: self.limits.max_copied_nodes,
            });
        }
        Ok(())
    }

    /// Refuses to nest `items` one level deeper than the depth limit.
    fn check_nesting<'v>(&self, items: impl IntoIterator<Item = &'v Value>) -> Result<()> {
        let depth = items.into_iter().map(|v| measure(v).1).max().unwrap_or(0);
        if depth + 1 > self.limits.max_depth {
            return Err(DataError::PickleLimit {
                path: self.path(),
                what: "nesting depth",
                limit: self.limits.max_depth,
            });
        }
        Ok(())
    }

    fn global(&mut self, module: String, name: String, offset: usize) -> Result<()> {
        match AllowedGlobal::lookup(&module, &name) {
            Some(g) => self.push(Value::Global(g)),
            None => Err(DataError::PickleGlobal {
                path: self.path(),
                module,
                name,
                offset,
            }),
        }
    }

    fn run(mut self) -> Result<(Value, usize)> {
        loop {
            let offset = self.pos;
            let [op] = self.take_array::<1>()?;
            match op {
                0x80 => {
                    let [proto] = self.take_array::<1>()?;
                    if proto > 5 {
                        return Err(self.malformed(offset, format!("protocol {proto}")));
                    }
                }
                0x95 => {
                    self.take(8)?;
                }
                b'.' => {
                    let value = self.pop(offset)?;
                    return Ok((value, self.pos));
                }
                b'(' => {
                    if self.stack.len() >= self.limits.max_stack {
                        return Err(DataError::PickleLimit {
                            path: self.path(),
                            what: "stack depth",
                            limit: self.limits.max_stack,
                        });
                    }
                    self.stack.push(Slot::Mark);
                }
                b'0' => {
                    if self.stack.pop().is_none() {
                        return Err(self.malformed(offset, "POP on an empty stack"));
                    }
                }
                b']' => self.push(Value::List(Vec::new()))?,
                b'}' => self.push(Value::Dict(Vec::new()))?,
                b')' => self.push(Value::Tuple(Vec::new()))?,
                b'N' => self.push(Value::None)?,
                0x88 => self.push(Value::Bool(true))?,
                0x89 => self.push(Value::Bool(false))?,
                b'K' => {
                    let [v] = self.take_array::<1>()?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.take_array::<2>()?);
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'J' => {
                    let v = i32::from_le_bytes(self.take_array::<4>()?);
                    self.push(Value::Int(i64::from(v)))?;
                }
                0x8a => {
                    let [n] = self.take_array::<1>()?;
                    let raw = self.take(usize::from(n))?;
                    // Python longs wider than 64 bits only appear as torch's magic number;
                    // they are kept as their low 64 bits (sign-extended from the top byte).
                    let mut buf = [0u8; 8];
                    let keep = raw.len().min(8);
                    buf[..keep].copy_from_slice(&raw[..keep]);
                    if raw.len() < 8 && raw.last().is_some_and(|b| b & 0x80 != 0) {
                        buf[keep..].fill(0xff);
                    }
                    let v = i64::from_le_bytes(buf);
                    self.push(Value::Int(v))?;
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.take_array::<8>()?);
                    self.push(Value::Float(v))?;
                }
                0x8c | b'X' | 0x8d => {
                    let width = match op {
                        0x8c => 1,
                        b'X' => 4,
                        _ => 8,
                    };
                    let n = self.take_len(width)?;
                    let raw = self.take(n)?.to_vec();
                    let s = self.text(offset, &raw)?;
                    self.push(Value::Str(s))?;
                }
                b'C' | b'B' | 0x8e => {
                    let width = match op {
                        b'C' => 1,
                        b'B' => 4,
                        _ => 8,
                    };
                    let n = self.take_len(width)?;
                    let raw = self.take(n)?.to_vec();
                    self.push(Value::Bytes(raw))?;
                }
                0x94 => {
                    let index = self.memo.len();
                    self.memo_put(index, offset)?;
                }
                b'q' => {
                    let [i] = self.take_array::<1>()?;
                    self.memo_put(usize::from(i), offset)?;
                }
                b'r' => {
                    let i = u32::from_le_bytes(self.take_array::<4>()?) as usize;
                    self.memo_put(i, offset)?;
                }
                b'h' => {
                    let [i] = self.take_array::<1>()?;
                    self.memo_get(usize::from(i), offset)?;
                }
                b'j' => {
                    let i = u32::from_le_bytes(self.take_array::<4>()?) as usize;
                    self.memo_get(i, offset)?;
                }
                b'c' => {
                    let module = self.take_line()?;
                    let name = self.take_line()?;
                    self.global(module, name, offset)?;
                }
                0x93 => {
                    let name = self.pop(offset)?;
                    let module = self.pop(offset)?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.global(m, n, offset)?,
                        _ => return Err(self.malformed(offset, "STACK_GLOBAL needs two strings")),
                    }
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    if self.stack.len() < n {
                        return Err(self.malformed(offset, "stack underflow"));
                    }
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop(offset)?);
                    }
                    items.reverse();
                    self.check_nesting(&items)?;
                    self.push(Value::Tuple(items))?;
                }
                b't' => {
                    let items = self.pop_mark(offset)?;
                    self.check_nesting(&items)?;
                    self.push(Value::Tuple(items))?;
                }
                b'l' => {
                    let items = self.pop_mark(offset)?;
                    self.check_nesting(&items)?;
                    self.push(Value::List(items))?;
                }
                b'a' => {
                    let item = self.pop(offset)?;
                    self.check_nesting([&item])?;
                    match self.top(offset)? {
                        Value::List(list) => list.push(item),
                        _ => return Err(self.malformed(offset, "APPEND to a non-list")),
                    }
                }
                b'e' => {
                    let items = self.pop_mark(offset)?;
                    self.check_nesting(&items)?;
                    match self.top(offset)? {
                        Value::List(list) => list.extend(items),
                        _ => return Err(self.malformed(offset, "APPENDS to a non-list")),
                    }
                }
                b's' => {
                    let value = self.pop(offset)?;
                    let key = self.pop(offset)?;
                    self.check_nesting([&key, &value])?;
                    match self.top(offset)? {
                        Value::Dict(d) => d.push((key, value)),
                        _ => return Err(self.malformed(offset, "SETITEM on a non-dict")),
                    }
                }
                b'u' => {
                    let items = self.pop_mark(offset)?;
                    if items.len() % 2 != 0 {
                        return Err(self.malformed(offset, "SETITEMS with an odd number of items"));
                    }
                    self.check_nesting(&items)?;
                    let mut it = items.into_iter();
                    let mut pairs = Vec::new();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        pairs.push((k, v));
                    }
                    match self.top(offset)? {
                        Value::Dict(d) => d.extend(pairs),
                        _ => return Err(self.malformed(offset, "SETITEMS on a non-dict")),
                    }
                }
                b'R' => {
                    let args = self.pop(offset)?;
                    let func = self.pop(offset)?;
                    let value = self.reduce(func, args, offset)?;
                    self.push(value)?;
                }
                b'b' => {
                    let state = self.pop(offset)?;
                    let target = self.pop(offset)?;
                    let is_dtype = matches!(target, Value::Dtype(_));
                    let value = self.build(target, state, offset)?;
                    if is_dtype && let Some(index) = self.pending_dtypes.pop() {
                        self.memo[index] = Some(MemoEntry::Value(value.clone()));
                    }
                    self.push(value)?;
                }
                _ => {
                    return Err(DataError::PickleOpcode {
                        path: self.path(),
                        opcode: op,
                        offset,
                    });
                }
            }
        }
    }

    fn reduce(&self, func: Value, args: Value, offset: usize) -> Result<Value> {
        let Value::Global(global) = func else {
            return Err(self.malformed(offset, format!("REDUCE on a {}", func.type_name())));
        };
        let Value::Tuple(args) = args else {
            return Err(self.malformed(offset, "REDUCE arguments are not a tuple"));
        };
        match (global, args.as_slice()) {
            (AllowedGlobal::Reconstruct, [Value::Global(AllowedGlobal::Ndarray), ..]) => {
                Ok(Value::PendingArray)
            }
            (AllowedGlobal::Dtype, [Value::Str(descr), ..]) => Dtype::parse(descr)
                .map(Value::Dtype)
                .ok_or_else(|| self.malformed(offset, format!("unsupported dtype `{descr}`"))),
            (AllowedGlobal::Scalar, [Value::Dtype(dtype), Value::Bytes(raw)]) => {
                if raw.len() != dtype.size {
                    return Err(self.malformed(offset, "numpy scalar of the wrong byte length"));
                }
                let v = dtype.decode(raw);
                Ok(match dtype.kind {
                    ScalarKind::Float => Value::Float(v),
                    ScalarKind::Bool => Value::Bool(v != 0.0),
                    ScalarKind::Int | ScalarKind::UInt => {
                        let mut buf = [0u8; 8];
                        buf[..dtype.size].copy_from_slice(raw);
                        if dtype.big_endian {
                            buf[..dtype.size].reverse();
                        }
                        let shift = 64 - 8 * dtype.size as u32;
                        let raw_int = i64::from_le_bytes(buf) << shift;
                        Value::Int(if dtype.kind == ScalarKind::Int {
                            raw_int >> shift
                        } else {
                            ((raw_int as u64) >> shift) as i64
                        })
                    }
                })
            }
            (AllowedGlobal::CodecsEncode, [Value::Str(text), Value::Str(codec)])
                if codec == "latin1" || codec == "latin-1" =>
            {
                text.chars()
                    .map(|c| u8::try_from(u32::from(c)).ok())
                    .collect::<Option<Vec<u8>>>()
                    .map(Value::Bytes)
                    .ok_or_else(|| self.malformed(offset, "latin1 text with a char above U+00FF"))
            }
            (g, a) => Err(self.malformed(
                offset,
                format!("unsupported call {g:?} with {} arguments", a.len()),
            )),
        }
    }

    fn build(&self, target: Value, state: Value, offset: usize) -> Result<Value> {
        match (target, state) {
            // numpy dtype __setstate__: (version, byteorder, ...).
            (Value::Dtype(mut dtype), Value::Tuple(state)) => {
                match state.get(1) {
                    Some(Value::Str(order)) => match order.as_str() {
                        ">" => dtype.big_endian = true,
                        "<" | "|" | "=" => dtype.big_endian = false,
                        other => {
                            return Err(
                                self.malformed(offset, format!("dtype byte order `{other}`"))
                            );
                        }
                    },
                    _ => return Err(self.malformed(offset, "dtype state without a byte order")),
                }
                Ok(Value::Dtype(dtype))
            }
            // ndarray __setstate__: (version, shape, dtype, is_fortran, raw bytes).
            (Value::PendingArray, Value::Tuple(state)) => self.build_array(&state, offset),
            (t, _) => Err(self.malformed(offset, format!("BUILD on a {}", t.type_name()))),
        }
    }

    fn build_array(&self, state: &[Value], offset: usize) -> Result<Value> {
        let [
            _,
            Value::Tuple(shape),
            Value::Dtype(dtype),
            Value::Bool(fortran),
            Value::Bytes(raw),
        ] = state
        else {
            return Err(self.malformed(
                offset,
                "ndarray state is not (version, shape, dtype, fortran, bytes)",
            ));
        };
        if *fortran {
            return Err(self.malformed(offset, "Fortran-ordered arrays are not supported"));
        }
        let shape = shape
            .iter()
            .map(|d| match d {
                Value::Int(n) => usize::try_from(*n).ok(),
                _ => None,
            })
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| self.malformed(offset, "ndarray shape is not non-negative ints"))?;
        let count = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .filter(|&c| c <= self.limits.max_array_elements)
            .ok_or(DataError::PickleLimit {
                path: self.path(),
                what: "array elements",
                limit: self.limits.max_array_elements,
            })?;
        if raw.len() != count * dtype.size {
            return Err(self.malformed(
                offset,
                format!(
                    "ndarray of shape {shape:?} needs {} bytes, found {}",
                    count * dtype.size,
                    raw.len()
                ),
            ));
        }
        let data = raw
            .chunks_exact(dtype.size)
            .map(|c| dtype.decode(c))
            .collect();
        Ok(Value::Array(NdArray {
            shape,
            dtype: *dtype,
            data,
        }))
    }
}

#[cfg(test)]
mod tests {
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
