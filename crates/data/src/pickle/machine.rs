//! The pickle virtual machine: the opcodes the dataset pickles use, run on a bounded stack and
//! memo ([`PickleLimits`]).

use std::path::{Path, PathBuf};

use super::value::{AllowedGlobal, Dtype, NdArray, ScalarKind, Value};
use crate::error::{DataError, Result};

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
