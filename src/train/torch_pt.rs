//! Reads one tensor from a `torch.save` file (the reference's `boxes.pt`,
//! `embeddings.pt`, `goal_box.pt`, `goal_embedding.pt`), without Python.
//!
//! Since torch 1.6 `torch.save` writes a zip archive (entries stored, not
//! compressed): `<name>/data.pkl` is a protocol-2 pickle whose tensors refer,
//! through persistent ids `('storage', torch.FloatStorage, key, location,
//! numel)`, to raw little-endian storages `<name>/data/<key>`; a tensor is
//! `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`.
//! This file has a zip directory reader (zip64 included) and a small pickle
//! machine that understands exactly what such a file holds, and rejects
//! anything else with a message naming the file. A contiguous tensor is
//! located in the file ([`PtTensor::file_offset`]) so that callers can
//! memory-map it instead of reading it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Element type of a torch storage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PtDType {
    /// `torch.float32` (`FloatStorage`).
    F32,
    /// `torch.float16` (`HalfStorage`).
    F16,
    /// `torch.bfloat16` (`BFloat16Storage`).
    BF16,
    /// `torch.float64` (`DoubleStorage`).
    F64,
    /// `torch.int64` (`LongStorage`).
    I64,
    /// `torch.int32` (`IntStorage`).
    I32,
}

impl PtDType {
    fn from_storage(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => PtDType::F32,
            "HalfStorage" => PtDType::F16,
            "BFloat16Storage" => PtDType::BF16,
            "DoubleStorage" => PtDType::F64,
            "LongStorage" => PtDType::I64,
            "IntStorage" => PtDType::I32,
            _ => return None,
        })
    }

    /// Whether it is a floating-point type.
    pub fn is_float(self) -> bool {
        matches!(self, PtDType::F32 | PtDType::F16 | PtDType::BF16 | PtDType::F64)
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            PtDType::F16 | PtDType::BF16 => 2,
            PtDType::F32 | PtDType::I32 => 4,
            PtDType::F64 | PtDType::I64 => 8,
        }
    }

    /// Element `i` of little-endian `bytes`, as f32 (integers and f64 converted).
    fn get(self, bytes: &[u8], i: usize) -> f32 {
        let s = self.size();
        let b = &bytes[i * s..(i + 1) * s];
        match self {
            PtDType::F32 => f32::from_le_bytes(b.try_into().expect("4 bytes")),
            PtDType::F16 => half::f16::from_le_bytes(b.try_into().expect("2 bytes")).to_f32(),
            PtDType::BF16 => half::bf16::from_le_bytes(b.try_into().expect("2 bytes")).to_f32(),
            PtDType::F64 => f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
            PtDType::I64 => i64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
            PtDType::I32 => i32::from_le_bytes(b.try_into().expect("4 bytes")) as f32,
        }
    }
}

/// A tensor found in a `.pt` file: where its storage lies and how it is viewed.
#[derive(Debug, Clone)]
pub struct PtTensor {
    /// The file.
    pub path: PathBuf,
    /// Element type.
    pub dtype: PtDType,
    /// Shape (`size`).
    pub shape: Vec<usize>,
    /// Strides in elements.
    pub stride: Vec<usize>,
    /// Offset of the first element in the storage, in elements.
    pub storage_offset: usize,
    /// Byte offset of the storage in the file.
    pub storage_start: usize,
    /// Elements in the storage.
    pub storage_numel: usize,
}

impl PtTensor {
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the elements lie in row-major order, without gaps.
    pub fn is_contiguous(&self) -> bool {
        let mut expected = 1;
        for (&d, &s) in self.shape.iter().zip(&self.stride).rev() {
            if d != 1 && s != expected {
                return false;
            }
            expected *= d;
        }
        true
    }

    /// Byte offset of the first element in the file when the tensor is contiguous.
    pub fn file_offset(&self) -> Option<usize> {
        self.is_contiguous().then(|| self.storage_start + self.storage_offset * self.dtype.size())
    }

    /// The elements' bytes in row-major order, in their own dtype: borrowed from the file when
    /// the tensor is contiguous, gathered through the strides otherwise.
    pub fn row_major_bytes<'a>(&self, file: &'a [u8]) -> std::borrow::Cow<'a, [u8]> {
        let s = self.dtype.size();
        if let Some(off) = self.file_offset() {
            return std::borrow::Cow::Borrowed(&file[off..off + self.numel() * s]);
        }
        let storage = &file[self.storage_start..self.storage_start + self.storage_numel * s];
        let mut out = Vec::with_capacity(self.numel() * s);
        let mut index = vec![0usize; self.shape.len()];
        for _ in 0..self.numel() {
            let e = self.storage_offset + index.iter().zip(&self.stride).map(|(i, st)| i * st).sum::<usize>();
            out.extend_from_slice(&storage[e * s..(e + 1) * s]);
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < self.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        std::borrow::Cow::Owned(out)
    }

    /// The elements in row-major order, as f32, from the file's bytes.
    pub fn to_f32(&self, file: &[u8]) -> Vec<f32> {
        let s = self.dtype.size();
        let storage = &file[self.storage_start..self.storage_start + self.storage_numel * s];
        if let Some(off) = self.file_offset() {
            let start = off - self.storage_start;
            let bytes = &storage[start..start + self.numel() * s];
            return (0..self.numel()).map(|i| self.dtype.get(bytes, i)).collect();
        }
        let n = self.numel();
        let mut out = Vec::with_capacity(n);
        let mut index = vec![0usize; self.shape.len()];
        for _ in 0..n {
            let e = self.storage_offset + index.iter().zip(&self.stride).map(|(i, s)| i * s).sum::<usize>();
            out.push(self.dtype.get(storage, e));
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < self.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        out
    }
}

fn bad(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Input(format!("{}: not a torch.save tensor file: {msg}", path.display()))
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// The entries of a zip archive: name -> (data start, size), stored entries only.
type Entries = HashMap<String, (usize, usize)>;

/// The stored entries of the zip archive `b` ([`Entries`]).
fn zip_entries(path: &Path, b: &[u8]) -> Result<Entries> {
    const EOCD: u32 = 0x0605_4b50;
    if b.len() < 22 {
        return Err(bad(path, format!("{} bytes, too short for a zip archive (truncated?)", b.len())));
    }
    let lowest = b.len().saturating_sub(22 + 65_535);
    let eocd = (lowest..=b.len() - 22)
        .rev()
        .find(|&i| u32_at(b, i) == EOCD)
        .ok_or_else(|| bad(path, "no zip end-of-directory record (truncated, or a pre-1.6 legacy torch file)"))?;
    let mut count = u16_at(b, eocd + 10) as u64;
    let mut cd_size = u32_at(b, eocd + 12) as u64;
    let mut cd_off = u32_at(b, eocd + 16) as u64;
    if count == 0xFFFF || cd_size == 0xFFFF_FFFF || cd_off == 0xFFFF_FFFF {
        // zip64: a locator right before the end record points at the zip64 end record.
        let loc = eocd.checked_sub(20).filter(|&l| u32_at(b, l) == 0x0706_4b50).ok_or_else(|| bad(path, "zip64 locator missing"))?;
        let rec = u64_at(b, loc + 8) as usize;
        if rec + 56 > b.len() || u32_at(b, rec) != 0x0606_4b50 {
            return Err(bad(path, "zip64 end record missing"));
        }
        count = u64_at(b, rec + 32);
        cd_size = u64_at(b, rec + 40);
        cd_off = u64_at(b, rec + 48);
    }
    let (mut at, end) = (cd_off as usize, (cd_off + cd_size) as usize);
    if end > b.len() {
        return Err(bad(path, "the zip directory lies past the end of the file (truncated)"));
    }
    let mut out = HashMap::new();
    for _ in 0..count {
        if at + 46 > end || u32_at(b, at) != 0x0201_4b50 {
            return Err(bad(path, "corrupt zip directory"));
        }
        let method = u16_at(b, at + 10);
        let mut comp = u32_at(b, at + 20) as u64;
        let mut size = u32_at(b, at + 24) as u64;
        let (nlen, xlen, clen) = (u16_at(b, at + 28) as usize, u16_at(b, at + 30) as usize, u16_at(b, at + 32) as usize);
        let mut local = u32_at(b, at + 42) as u64;
        if at + 46 + nlen + xlen > end {
            return Err(bad(path, "corrupt zip directory"));
        }
        let name = String::from_utf8_lossy(&b[at + 46..at + 46 + nlen]).into_owned();
        // zip64 extra field: the 0xFFFFFFFF fields, in the order size, compressed size, offset.
        let mut x = at + 46 + nlen;
        let xend = x + xlen;
        while x + 4 <= xend {
            let (id, len) = (u16_at(b, x), u16_at(b, x + 2) as usize);
            if id == 1 {
                let mut p = x + 4;
                for field in [&mut size, &mut comp, &mut local] {
                    if *field == 0xFFFF_FFFF && p + 8 <= x + 4 + len {
                        *field = u64_at(b, p);
                        p += 8;
                    }
                }
            }
            x += 4 + len;
        }
        if method != 0 {
            return Err(bad(path, format!("entry {name} is compressed (method {method}); torch.save stores entries uncompressed")));
        }
        let l = local as usize;
        if l + 30 > b.len() || u32_at(b, l) != 0x0403_4b50 {
            return Err(bad(path, format!("entry {name}: bad local header")));
        }
        let start = l + 30 + u16_at(b, l + 26) as usize + u16_at(b, l + 28) as usize;
        if start + size as usize > b.len() {
            return Err(bad(path, format!("entry {name} runs past the end of the file (truncated)")));
        }
        out.insert(name, (start, size as usize));
        at += 46 + nlen + xlen + clen;
    }
    Ok(out)
}

/// A pickle value, as far as tensor files need them (some payloads are kept only for messages).
#[allow(dead_code)]
#[derive(Debug, Clone)]
enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    /// `('storage', dtype, key, location, numel)`.
    Storage(PtDType, String, usize),
    /// `_rebuild_tensor_v2(storage, offset, size, stride, ...)`.
    Tensor { dtype: PtDType, key: String, numel: usize, offset: usize, size: Vec<usize>, stride: Vec<usize> },
    /// Any other call, kept so that it can be named.
    Object(String),
}

fn as_usize_list(v: &Value) -> Option<Vec<usize>> {
    match v {
        Value::Tuple(items) | Value::List(items) => items.iter().map(|x| if let Value::Int(i) = x { usize::try_from(*i).ok() } else { None }).collect(),
        _ => None,
    }
}

fn describe(v: &Value) -> String {
    match v {
        Value::Dict(_) => "a dict (e.g. a state dict), not a tensor".into(),
        Value::List(_) | Value::Tuple(_) => "a list/tuple, not a tensor".into(),
        Value::Object(name) => format!("an object {name}, not a tensor"),
        other => format!("{other:?}, not a tensor"),
    }
}

/// Runs the pickle program and returns the value it builds.
fn unpickle(path: &Path, p: &[u8]) -> Result<Value> {
    let err = |m: String| bad(path, format!("data.pkl: {m}"));
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    let mut i = 0usize;
    fn take<'a>(p: &'a [u8], i: &mut usize, n: usize, path: &Path) -> Result<&'a [u8]> {
        let s = p.get(*i..*i + n).ok_or_else(|| bad(path, "data.pkl: ends early (truncated)"))?;
        *i += n;
        Ok(s)
    }
    let pop = |stack: &mut Vec<Value>| stack.pop().ok_or_else(|| err("stack underflow".into()));
    let pop_mark = |stack: &mut Vec<Value>, marks: &mut Vec<usize>| -> Result<Vec<Value>> {
        let m = marks.pop().ok_or_else(|| err("no MARK".into()))?;
        Ok(stack.split_off(m.min(stack.len())))
    };
    loop {
        let op = take(p, &mut i, 1, path)?[0];
        match op {
            0x80 => {
                take(p, &mut i, 1, path)?; // PROTO
            }
            0x95 => {
                take(p, &mut i, 8, path)?; // FRAME
            }
            b'.' => return pop(&mut stack),
            b'(' => marks.push(stack.len()),
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'J' => stack.push(Value::Int(i32::from_le_bytes(take(p, &mut i, 4, path)?.try_into().expect("4")) as i64)),
            b'K' => stack.push(Value::Int(take(p, &mut i, 1, path)?[0] as i64)),
            b'M' => stack.push(Value::Int(u16::from_le_bytes(take(p, &mut i, 2, path)?.try_into().expect("2")) as i64)),
            0x8a => {
                // LONG1: little-endian two's complement of n bytes.
                let n = take(p, &mut i, 1, path)?[0] as usize;
                let bytes = take(p, &mut i, n, path)?;
                if n > 8 {
                    return Err(err(format!("integer of {n} bytes")));
                }
                let mut v: i64 = 0;
                for (k, &byte) in bytes.iter().enumerate() {
                    v |= (byte as i64) << (8 * k);
                }
                if n > 0 && n < 8 && bytes[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Value::Int(v));
            }
            b'G' => stack.push(Value::Float(f64::from_be_bytes(take(p, &mut i, 8, path)?.try_into().expect("8")))),
            b'X' | 0x8c | 0x8d | b'U' | b'T' | b'B' | b'C' => {
                let n = match op {
                    b'X' | b'T' | b'B' => u32::from_le_bytes(take(p, &mut i, 4, path)?.try_into().expect("4")) as usize,
                    0x8d => u64::from_le_bytes(take(p, &mut i, 8, path)?.try_into().expect("8")) as usize,
                    _ => take(p, &mut i, 1, path)?[0] as usize,
                };
                let s = String::from_utf8_lossy(take(p, &mut i, n, path)?).into_owned();
                stack.push(Value::Str(s));
            }
            b'c' => {
                // GLOBAL: "module\nname\n".
                let rest = &p[i..];
                let mut lines = rest.splitn(3, |&c| c == b'\n');
                let module = String::from_utf8_lossy(lines.next().unwrap_or_default()).into_owned();
                let name = String::from_utf8_lossy(lines.next().ok_or_else(|| err("bad GLOBAL".into()))?).into_owned();
                i += module.len() + name.len() + 2;
                stack.push(Value::Global(module, name));
            }
            0x93 => {
                // STACK_GLOBAL
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => stack.push(Value::Global(m, n)),
                    _ => return Err(err("bad STACK_GLOBAL".into())),
                }
            }
            b')' => stack.push(Value::Tuple(vec![])),
            b't' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(err("stack underflow".into()));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(items));
            }
            b']' => stack.push(Value::List(vec![])),
            b'l' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                stack.push(Value::List(items));
            }
            b'a' => {
                let v = pop(&mut stack)?;
                if let Some(Value::List(l)) = stack.last_mut() {
                    l.push(v);
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                if let Some(Value::List(l)) = stack.last_mut() {
                    l.extend(items);
                }
            }
            b'}' => stack.push(Value::Dict(vec![])),
            b'd' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                let mut it = items.into_iter();
                let mut d = Vec::new();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
                stack.push(Value::Dict(d));
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                if let Some(Value::Dict(d)) = stack.last_mut() {
                    d.push((k, v));
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                if let Some(Value::Dict(d)) = stack.last_mut() {
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        d.push((k, v));
                    }
                }
            }
            b'q' => {
                let k = take(p, &mut i, 1, path)?[0] as u32;
                memo.insert(k, stack.last().cloned().ok_or_else(|| err("BINPUT on an empty stack".into()))?);
            }
            b'r' => {
                let k = u32::from_le_bytes(take(p, &mut i, 4, path)?.try_into().expect("4"));
                memo.insert(k, stack.last().cloned().ok_or_else(|| err("LONG_BINPUT on an empty stack".into()))?);
            }
            0x94 => {
                let k = memo.len() as u32;
                memo.insert(k, stack.last().cloned().ok_or_else(|| err("MEMOIZE on an empty stack".into()))?);
            }
            b'h' | b'j' => {
                let k = if op == b'h' { take(p, &mut i, 1, path)?[0] as u32 } else { u32::from_le_bytes(take(p, &mut i, 4, path)?.try_into().expect("4")) };
                stack.push(memo.get(&k).cloned().ok_or_else(|| err(format!("memo {k} unset")))?);
            }
            b'Q' => {
                // BINPERSID: ('storage', storage_type, key, location, numel).
                let pid = pop(&mut stack)?;
                let Value::Tuple(t) = &pid else { return Err(err("persistent id is not a tuple".into())) };
                match t.as_slice() {
                    [Value::Str(tag), Value::Global(_, ty), Value::Str(key), _, Value::Int(n)] if tag == "storage" => {
                        let dtype = PtDType::from_storage(ty).ok_or_else(|| err(format!("storage type {ty} (expected Float, Half, BFloat16, Double, Long or Int)")))?;
                        stack.push(Value::Storage(dtype, key.clone(), usize::try_from(*n).map_err(|_| err(format!("storage of {n} elements")))?));
                    }
                    _ => return Err(err(format!("unknown persistent id {pid:?}"))),
                }
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let f = pop(&mut stack)?;
                let Value::Tuple(args) = args else { return Err(err("REDUCE arguments are not a tuple".into())) };
                let v = match &f {
                    Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_tensor_v2" => match args.as_slice() {
                        [Value::Storage(dtype, key, numel), Value::Int(offset), size, stride, ..] => Value::Tensor {
                            dtype: *dtype,
                            key: key.clone(),
                            numel: *numel,
                            offset: usize::try_from(*offset).map_err(|_| err(format!("storage offset {offset}")))?,
                            size: as_usize_list(size).ok_or_else(|| err("bad tensor size".into()))?,
                            stride: as_usize_list(stride).ok_or_else(|| err("bad tensor stride".into()))?,
                        },
                        _ => return Err(err("unexpected _rebuild_tensor_v2 arguments".into())),
                    },
                    Value::Global(m, n) if m == "collections" && n == "OrderedDict" => Value::Dict(vec![]),
                    Value::Global(m, n) => Value::Object(format!("{m}.{n}")),
                    other => Value::Object(format!("{other:?}")),
                };
                stack.push(v);
            }
            b'b' => {
                // BUILD (e.g. an OrderedDict's state): keep the object.
                pop(&mut stack)?;
            }
            0x81 => {
                // NEWOBJ
                let _args = pop(&mut stack)?;
                let cls = pop(&mut stack)?;
                stack.push(Value::Object(format!("{cls:?}")));
            }
            other => return Err(err(format!("unsupported pickle opcode 0x{other:02x} at byte {}", i - 1))),
        }
    }
}

/// The archive's pickle, run: the value it builds, its zip entries and their prefix (`<name>/`).
fn load(path: &Path, file: &[u8]) -> Result<(Value, Entries, String)> {
    let entries = zip_entries(path, file)?;
    let pkl = entries
        .keys()
        .find(|k| k.ends_with("/data.pkl") && k.matches('/').count() == 1)
        .cloned()
        .ok_or_else(|| bad(path, "no <name>/data.pkl entry"))?;
    let prefix = pkl[..pkl.len() - "data.pkl".len()].to_string();
    if let Some(&(s, n)) = entries.get(&format!("{prefix}byteorder")) {
        let order = &file[s..s + n];
        if order != b"little" {
            return Err(bad(path, format!("byte order {:?}; only little-endian files are supported", String::from_utf8_lossy(order))));
        }
    }
    let (s, n) = entries[&pkl];
    let value = unpickle(path, &file[s..s + n])?;
    Ok((value, entries, prefix))
}

/// Where the tensor `value` lies in the archive, checked against its storage.
fn locate(path: &Path, value: Value, entries: &Entries, prefix: &str, what: &str) -> Result<PtTensor> {
    let Value::Tensor { dtype, key, numel, offset, size, stride } = value else {
        return Err(bad(path, format!("{what} is {}", describe(&value))));
    };
    if size.len() != stride.len() {
        return Err(bad(path, format!("{what}: tensor size and stride differ in length")));
    }
    let name = format!("{prefix}data/{key}");
    let &(start, bytes) = entries.get(&name).ok_or_else(|| bad(path, format!("{what}: storage entry {name} missing")))?;
    let need = numel.checked_mul(dtype.size()).filter(|&n| n <= bytes);
    if need.is_none() {
        return Err(bad(path, format!("{what}: storage {name} has {bytes} bytes, too few for {numel} elements of {} bytes", dtype.size())));
    }
    // Sizes and strides from the file are untrusted: every product and sum is checked.
    let elements = size.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    let t = PtTensor { path: path.to_path_buf(), dtype, shape: size, stride, storage_offset: offset, storage_start: start, storage_numel: numel };
    match elements {
        None => return Err(bad(path, format!("{what}: tensor of shape {:?} has too many elements", t.shape))),
        Some(0) => {}
        Some(_) => {
            // The furthest element must lie inside the storage.
            let last = t.shape.iter().zip(&t.stride).try_fold(offset, |acc, (&d, &s)| (d - 1).checked_mul(s).and_then(|x| acc.checked_add(x)));
            match last {
                Some(last) if last < numel => {}
                _ => return Err(bad(path, format!("{what}: the tensor view {:?} (strides {:?}, offset {offset}) reaches past its {numel}-element storage", t.shape, t.stride))),
            }
        }
    }
    Ok(t)
}

/// Parses `file` (the bytes of `path`) and returns where its one tensor lies.
pub fn parse(path: &Path, file: &[u8]) -> Result<PtTensor> {
    let (value, entries, prefix) = load(path, file)?;
    if !matches!(value, Value::Tensor { .. }) {
        return Err(bad(path, format!("it holds {}", describe(&value))));
    }
    locate(path, value, &entries, &prefix, "its tensor")
}

/// Parses a state dict (`torch.save(model.state_dict())`: names to tensors, in file order), also
/// inside a checkpoint dict under `state_dict`, `model_state_dict` or `model`. Any value that is
/// not a tensor is an error naming its key.
pub fn parse_state_dict(path: &Path, file: &[u8]) -> Result<Vec<(String, PtTensor)>> {
    let (mut value, entries, prefix) = load(path, file)?;
    loop {
        let Value::Dict(items) = &value else {
            return Err(bad(path, format!("it holds {}, not a state dict", describe(&value).trim_end_matches(", not a tensor"))));
        };
        let wrapped = items.iter().find(|(k, v)| matches!(k, Value::Str(k) if ["state_dict", "model_state_dict", "model"].contains(&k.as_str())) && matches!(v, Value::Dict(_)));
        match wrapped {
            Some((_, inner)) => value = inner.clone(),
            None => break,
        }
    }
    let Value::Dict(items) = value else { unreachable!("checked above") };
    items
        .into_iter()
        .map(|(k, v)| {
            let Value::Str(name) = k else { return Err(bad(path, format!("a state dict key is {k:?}, not a string"))) };
            let t = locate(path, v, &entries, &prefix, &format!("`{name}`"))?;
            Ok((name, t))
        })
        .collect()
}

/// Reads the one tensor of a `.pt` file as f32, with its shape.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let t = parse(path, &bytes)?;
    Ok((t.shape.clone(), t.to_f32(&bytes)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every truncation and many single-byte changes of real files: an error or a value, never a
    /// panic (sizes, offsets and lengths in the file are untrusted).
    #[test]
    fn damaged_files_are_errors_not_panics() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        for f in [root.join("decoder/pth/wrapped.pth"), root.join("train/pt/slice.pt")] {
            let bytes = std::fs::read(&f).unwrap();
            let try_all = |b: &[u8]| {
                let r = std::panic::catch_unwind(|| {
                    let _ = parse_state_dict(&f, b);
                    let _ = parse(&f, b);
                });
                assert!(r.is_ok(), "{}: panicked on damaged bytes", f.display());
            };
            for n in (0..bytes.len()).step_by(7) {
                try_all(&bytes[..n]);
            }
            for i in (0..bytes.len()).step_by(3) {
                for v in [0x00, 0xFF, 0x7F, 0x80, bytes[i].wrapping_add(1)] {
                    let mut b = bytes.clone();
                    b[i] = v;
                    try_all(&b);
                }
            }
        }
    }
}
