//! Hugging Face checkpoints: `config.json` + `model.safetensors`.
//!
//! A [`TensorFile`] reads a safetensors file's header and hands tensors out by
//! name, reading each one's bytes when it is taken (so loading a model holds
//! one tensor's bytes at a time, not the file). Every tensor is *taken* at most once, so after a
//! model has loaded, whatever is left in the file is a tensor the model does
//! not know about, and [`Weights::finish`] reports it: a checkpoint either
//! loads completely or fails with a message naming the file and the tensors.
//!
//! The name mapping itself lives next to each model (one table per model), so
//! this file knows nothing about any architecture.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;
use std::sync::{Arc, Mutex};
use std::path::{Path, PathBuf};

use burn::tensor::{DType, Device, Int, Tensor, TensorCreationOptions, TensorData};
use safetensors::Dtype;
use safetensors::tensor::Metadata;
use serde::de::DeserializeOwned;

use crate::error::{Error, Result};

/// Element data of one tensor, as stored in the file.
#[derive(Debug, Clone)]
pub enum HostData {
    /// 32-bit float.
    F32(Vec<f32>),
    /// 16-bit float, widened to f32 on use.
    F16(Vec<half::f16>),
    /// bfloat16, widened to f32 on use.
    BF16(Vec<half::bf16>),
    /// 64-bit integer.
    I64(Vec<i64>),
    /// 32-bit integer.
    I32(Vec<i32>),
    /// Boolean (one byte each).
    Bool(Vec<bool>),
    /// Anything else: kept only to be named in an error.
    Other(String),
}

impl HostData {
    /// The dtype as safetensors spells it.
    pub fn dtype_name(&self) -> String {
        match self {
            HostData::F32(_) => "F32".into(),
            HostData::F16(_) => "F16".into(),
            HostData::BF16(_) => "BF16".into(),
            HostData::I64(_) => "I64".into(),
            HostData::I32(_) => "I32".into(),
            HostData::Bool(_) => "BOOL".into(),
            HostData::Other(name) => name.clone(),
        }
    }
}

/// One tensor in host memory.
#[derive(Debug, Clone)]
pub struct HostTensor {
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its elements, row-major.
    pub data: HostData,
}

impl HostTensor {
    /// An f32 tensor.
    pub fn f32(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        HostTensor { shape, data: HostData::F32(data) }
    }

    /// Float elements widened to f32, or `None` for a non-float dtype.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        match &self.data {
            HostData::F32(v) => Some(v.clone()),
            HostData::F16(v) => Some(v.iter().map(|x| x.to_f32()).collect()),
            HostData::BF16(v) => Some(v.iter().map(|x| x.to_f32()).collect()),
            _ => None,
        }
    }

    fn into_f32(self) -> std::result::Result<Vec<f32>, String> {
        match self.data {
            HostData::F32(v) => Ok(v),
            HostData::F16(v) => Ok(v.iter().map(|x| x.to_f32()).collect()),
            HostData::BF16(v) => Ok(v.iter().map(|x| x.to_f32()).collect()),
            other => Err(other.dtype_name()),
        }
    }
}

fn from_le<T, const N: usize>(bytes: &[u8], f: fn([u8; N]) -> T) -> Vec<T> {
    bytes.chunks_exact(N).map(|c| f(c.try_into().expect("chunk of N bytes"))).collect()
}

/// Little-endian bytes of one stored tensor as host data.
fn decode(dtype: Dtype, raw: &[u8]) -> HostData {
    match dtype {
        Dtype::F32 => HostData::F32(from_le(raw, f32::from_le_bytes)),
        Dtype::F16 => HostData::F16(from_le(raw, |b: [u8; 2]| half::f16::from_le_bytes(b))),
        Dtype::BF16 => HostData::BF16(from_le(raw, |b: [u8; 2]| half::bf16::from_le_bytes(b))),
        Dtype::I64 => HostData::I64(from_le(raw, i64::from_le_bytes)),
        Dtype::I32 => HostData::I32(from_le(raw, i32::from_le_bytes)),
        Dtype::BOOL => HostData::Bool(raw.iter().map(|&b| b != 0).collect()),
        other => HostData::Other(format!("{other:?}")),
    }
}

/// Where a tensor's elements are until it is taken.
#[derive(Debug)]
enum Slot {
    /// In memory.
    Host(HostTensor),
    /// In the file: `len` bytes of `dtype` at byte `offset`.
    Stored { dtype: Dtype, shape: Vec<usize>, offset: u64, len: usize },
    /// Seeded noise, made on demand (see [`random_file`]).
    Random { shape: Vec<usize>, state: u64, half_width: f32 },
}

impl Slot {
    fn shape(&self) -> &[usize] {
        match self {
            Slot::Host(t) => &t.shape,
            Slot::Stored { shape, .. } | Slot::Random { shape, .. } => shape,
        }
    }
}

/// The largest safetensors header accepted (the `safetensors` crate's limit):
/// a header claiming more is an error before anything is allocated.
const MAX_HEADER: u64 = 100_000_000;

/// Tensors by name, from a safetensors file (read one tensor at a time, when
/// taken: a model loads with one tensor's bytes in memory besides what it
/// keeps), built in memory, or seeded noise.
#[derive(Debug)]
pub struct TensorFile {
    path: PathBuf,
    tensors: BTreeMap<String, Slot>,
    file: Option<std::fs::File>,
}

impl TensorFile {
    /// Opens `path` and reads its header. A missing or unreadable file, a
    /// malformed header, or a data section that does not match it (a truncated
    /// file) is an error naming the file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        use std::io::Read;
        let path = path.as_ref().to_path_buf();
        let bad = |message: String| Error::Safetensors { path: path.clone(), message };
        let mut file = std::fs::File::open(&path).map_err(|e| Error::io(&path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(&path, e))?.len();
        let mut n = [0u8; 8];
        file.read_exact(&mut n).map_err(|_| bad(format!("{file_len} bytes, too short for a header")))?;
        let n = u64::from_le_bytes(n);
        if n > MAX_HEADER || 8 + n > file_len {
            return Err(bad(format!("header claims {n} bytes; the file has {file_len} (truncated, or not a safetensors file)")));
        }
        let mut header = vec![0u8; n as usize];
        file.read_exact(&mut header).map_err(|e| Error::io(&path, e))?;
        let meta: Metadata = serde_json::from_slice(&header).map_err(|e| bad(format!("invalid header: {e}")))?;
        let data_len = meta.data_len() as u64;
        if 8 + n + data_len != file_len {
            return Err(bad(format!("header describes {} bytes of tensors, the file holds {} (truncated?)", data_len, file_len - 8 - n)));
        }
        let base = 8 + n;
        let tensors = meta
            .tensors()
            .into_iter()
            .map(|(name, info)| {
                let (start, end) = info.data_offsets;
                (name, Slot::Stored { dtype: info.dtype, shape: info.shape.clone(), offset: base + start as u64, len: end - start })
            })
            .collect();
        Ok(TensorFile { path, tensors, file: Some(file) })
    }

    /// A tensor file built in memory; `label` stands in for a path in messages.
    pub fn from_tensors(label: impl Into<PathBuf>, tensors: BTreeMap<String, HostTensor>) -> Self {
        TensorFile { path: label.into(), tensors: tensors.into_iter().map(|(k, t)| (k, Slot::Host(t))).collect(), file: None }
    }

    /// The file this came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether a tensor of that name is (still) in the file.
    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// Names of the tensors not taken yet.
    pub fn remaining(&self) -> Vec<String> {
        self.tensors.keys().cloned().collect()
    }

    /// Shape of a tensor not taken yet.
    pub fn shape_of(&self, key: &str) -> Option<&[usize]> {
        self.tensors.get(key).map(Slot::shape)
    }

    /// Takes a tensor out of the file. `expected` is only used in the error message.
    pub fn take(&mut self, key: &str, expected: &[usize]) -> Result<HostTensor> {
        let slot = self.tensors.remove(key).ok_or_else(|| Error::MissingTensor {
            path: self.path.clone(),
            key: key.to_string(),
            expected: expected.to_vec(),
        })?;
        self.load(slot)
    }

    fn load(&self, slot: Slot) -> Result<HostTensor> {
        match slot {
            Slot::Host(t) => Ok(t),
            Slot::Stored { dtype, shape, offset, len } => {
                let mut raw = vec![0u8; len];
                let file = self.file.as_ref().expect("stored tensors come with their file");
                read_at(file, &mut raw, offset).map_err(|e| Error::io(&self.path, e))?;
                Ok(HostTensor { shape, data: decode(dtype, &raw) })
            }
            Slot::Random { shape, state, half_width } => {
                let n = shape.iter().product();
                Ok(HostTensor::f32(shape, noise(state, n, half_width)))
            }
        }
    }

    /// Takes a float tensor of exactly `shape`, widened to f32 (the shape is checked before its bytes are read).
    pub fn take_f32(&mut self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        if let Some(found) = self.shape_of(key)
            && found != shape
        {
            let found = found.to_vec();
            self.tensors.remove(key);
            return Err(self.shape_error(key, format!("{shape:?}"), found));
        }
        let t = self.take(key, shape)?;
        t.into_f32().map_err(|found| Error::DType {
            path: self.path.clone(),
            key: key.to_string(),
            expected: "F32, F16 or BF16".into(),
            found,
        })
    }

    /// A shape error about `key` in this file.
    pub fn shape_error(&self, key: &str, expected: impl Into<String>, found: Vec<usize>) -> Error {
        Error::Shape { path: self.path.clone(), key: key.to_string(), expected: expected.into(), found }
    }

    /// A dtype error about `key` in this file.
    pub fn dtype_error(&self, key: &str, expected: impl Into<String>, found: impl Into<String>) -> Error {
        Error::DType { path: self.path.clone(), key: key.to_string(), expected: expected.into(), found: found.into() }
    }

    /// Errors if any tensor was left untaken.
    pub fn finish(self) -> Result<()> {
        self.check_used()
    }

    /// Errors if any tensor is still untaken.
    fn check_used(&self) -> Result<()> {
        if self.tensors.is_empty() {
            Ok(())
        } else {
            Err(Error::UnexpectedTensors { path: self.path.clone(), keys: self.remaining() })
        }
    }
}

/// `pread` of the whole buffer at `offset`.
#[cfg(unix)]
fn read_at(file: &std::fs::File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

/// Seek + read of the whole buffer at `offset`.
#[cfg(not(unix))]
fn read_at(file: &std::fs::File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = file;
    f.seek(SeekFrom::Start(offset))?;
    f.read_exact(buf)
}

/// `name` inside the dot-joined scope `prefix` (`""`: the top).
fn scoped(prefix: &str, name: impl std::fmt::Display) -> String {
    if prefix.is_empty() { name.to_string() } else { format!("{prefix}.{name}") }
}

/// Model weights on a device: a [`TensorFile`] plus the device to put tensors on, seen from one
/// scope of the module tree.
///
/// Names are taken inside the scope: as candle's `VarBuilder::pp`, `w.pp("mlp").pp("fc1")` is
/// the same weights seen from `mlp.fc1`, so a layer's loader reads `weight` and `bias` of the
/// scope it is given, and an error names the whole key. Scopes share the file (taking a tensor
/// through one takes it for all), so a loader can hand several to its parts in one expression.
#[derive(Debug, Clone)]
pub struct Weights {
    file: Arc<Mutex<TensorFile>>,
    device: Device,
    /// The float dtype of the tensors made from it; `None`: the device's default.
    dtype: Option<DType>,
    /// `config.json` and the fields it lacks (their defaults were used), named when the tensors
    /// do not fit: a missing field, not a shape, is then what to fix.
    defaulted: Option<(PathBuf, Vec<(String, serde_json::Value)>)>,
    /// The scope, dot-joined (`vision_model.encoder.layers.3`; `""`: the top).
    prefix: String,
}

impl Weights {
    /// Weights from a tensor file, to be placed on `device`.
    pub fn new(file: TensorFile, device: &Device) -> Self {
        Weights { file: Arc::new(Mutex::new(file)), device: device.clone(), dtype: None, defaulted: None, prefix: String::new() }
    }

    /// The same weights seen from the scope `name` inside this one (a module path such as
    /// `encoder.layers`, or a layer index).
    pub fn pp(&self, name: impl std::fmt::Display) -> Weights {
        Weights { prefix: scoped(&self.prefix, name), defaulted: None, ..self.clone() }
    }

    /// `name` inside this scope: the key in the file.
    pub fn key(&self, name: &str) -> String {
        scoped(&self.prefix, name)
    }

    /// The file, locked (scopes only share it within one loader's thread, so never contended).
    fn file(&self) -> std::sync::MutexGuard<'_, TensorFile> {
        self.file.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Whether the file holds `name` (inside this scope), for optional tensors.
    pub fn contains(&self, name: &str) -> bool {
        self.file().contains(&self.key(name))
    }

    /// The keys of the file not yet taken (whole keys, whatever the scope).
    pub fn remaining(&self) -> Vec<String> {
        self.file().remaining()
    }

    /// The stored shape of `name` (inside this scope), if the file holds it.
    pub fn shape_of(&self, name: &str) -> Option<Vec<usize>> {
        self.file().shape_of(&self.key(name)).map(<[usize]>::to_vec)
    }

    /// The same weights, making float tensors in `dtype` whatever the device's default (`None`:
    /// the default again). The score decoder loads in f32 under `--precision f16`.
    pub fn with_dtype(&self, dtype: Option<DType>) -> Weights {
        Weights { dtype, ..self.clone() }
    }

    /// Where and how its float tensors are made: the device, and the dtype if one is set.
    pub fn options(&self) -> TensorCreationOptions {
        match self.dtype {
            Some(dtype) => (&self.device, dtype).into(),
            None => (&self.device).into(),
        }
    }

    /// The device the tensors go to.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Takes `key` (inside this scope) with exactly `shape` as an f32 tensor on the device.
    pub fn tensor<const D: usize>(&self, key: &str, shape: [usize; D]) -> Result<Tensor<D>> {
        self.tensor_as(key, &shape, shape)
    }

    /// Like [`Weights::tensor`] but always f32, whatever the device's default float dtype
    /// (the weights of the ops `nn::half` keeps in f32).
    pub fn tensor_f32<const D: usize>(&self, key: &str, shape: [usize; D]) -> Result<Tensor<D>> {
        let data = self.host(key, &shape)?;
        Ok(Tensor::from_data(TensorData::new(data, shape), (&self.device, DType::F32)))
    }

    /// Like [`Weights::tensor`] but reshaped: for tensors stored with extra unit
    /// dimensions (e.g. `cls_token` as `[1, 1, D]`).
    pub fn tensor_as<const D: usize>(&self, key: &str, stored: &[usize], shape: [usize; D]) -> Result<Tensor<D>> {
        let data = self.host(key, stored)?;
        Ok(Tensor::from_data(TensorData::new(data, shape), self.options()))
    }

    /// Takes `key` (inside this scope) with exactly `shape` as host f32 data (for weights that
    /// are rearranged before they go to the device).
    pub fn host(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let key = self.key(key);
        self.file().take_f32(&key, shape)
    }

    /// Errors if the file holds tensors that were not loaded (through any scope).
    pub fn finish(self) -> Result<()> {
        self.file().check_used()
    }

    /// A model built by `load` from these weights, which must then all be used: a tensor left
    /// over means the config and the checkpoint disagree (the error of [`Weights::finish`]).
    pub fn build<M>(mut self, load: impl FnOnce(&mut Self) -> Result<M>) -> Result<M> {
        let defaulted = self.defaulted.take();
        let explain = |e: Error| match (&e, defaulted.clone()) {
            (Error::Shape { .. } | Error::MissingTensor { .. } | Error::UnexpectedTensors { .. }, Some((config, fields))) if !fields.is_empty() => {
                let list = fields.iter().map(|(k, v)| format!("`{k}` (default {v} used)")).collect::<Vec<_>>().join(", ");
                Error::config(
                    config,
                    &fields[0].0,
                    format!("missing, and the weights do not fit the defaults; set the fields the checkpoint was made with (missing: {list}): {e}"),
                )
            }
            _ => e,
        };
        let model = load(&mut self).map_err(&explain)?;
        self.finish().map_err(explain)?;
        Ok(model)
    }
}

/// A tensor's name and shape.
pub type NamedShape = (String, Vec<usize>);

/// Tensor names and shapes of a checkpoint, listed in the scopes its loader reads them in, as
/// [`Weights::pp`] (for random checkpoints: the list's order is the order values are drawn in).
#[derive(Debug, Clone, Default)]
pub struct ShapeList {
    list: Rc<RefCell<Vec<NamedShape>>>,
    prefix: String,
}

impl ShapeList {
    /// The same list seen from the scope `name` inside this one.
    pub fn pp(&self, name: impl std::fmt::Display) -> ShapeList {
        ShapeList { list: Rc::clone(&self.list), prefix: scoped(&self.prefix, name) }
    }

    /// `name` (inside this scope) with `shape`.
    pub fn add(&self, name: &str, shape: impl Into<Vec<usize>>) {
        self.list.borrow_mut().push((scoped(&self.prefix, name), shape.into()));
    }

    /// A PyTorch linear `name`: `weight` `[d_out, d_in]`, then `bias` `[d_out]`.
    pub fn linear(&self, name: impl std::fmt::Display, d_in: usize, d_out: usize) {
        let s = self.pp(name);
        s.add("weight", [d_out, d_in]);
        s.add("bias", [d_out]);
    }

    /// A norm `name`: `weight`, then `bias`, both `[d]`.
    pub fn norm(&self, name: impl std::fmt::Display, d: usize) {
        let s = self.pp(name);
        s.add("weight", [d]);
        s.add("bias", [d]);
    }

    /// Everything listed through this list and its scopes (all of them share one list).
    pub fn into_vec(self) -> Vec<NamedShape> {
        std::mem::take(&mut *self.list.borrow_mut())
    }
}

/// A checkpoint directory as `save_pretrained` writes it.
#[derive(Debug)]
pub struct Checkpoint {
    /// The directory.
    pub dir: PathBuf,
    /// Path of `config.json`.
    pub config_path: PathBuf,
    /// The parsed `config.json`.
    pub config: serde_json::Value,
    /// Fields the typed config took from its defaults (set by [`Checkpoint::validated_config`]).
    defaulted: std::cell::RefCell<Vec<(String, serde_json::Value)>>,
    /// Path of `model.safetensors`.
    pub weights_path: PathBuf,
}

impl Checkpoint {
    /// Opens `dir`, reading and parsing `config.json` (the weights are read by [`Checkpoint::weights`]).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        if !dir.is_dir() {
            return Err(Error::io(&dir, std::io::Error::new(std::io::ErrorKind::NotFound, "checkpoint directory not found")));
        }
        let config_path = dir.join("config.json");
        if !config_path.exists()
            && let Some(hint) = checkpoint_hint(&dir)
        {
            return Err(Error::Input(format!("{}: not a checkpoint directory (no config.json); {hint}", dir.display())));
        }
        let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
        let config = serde_json::from_str(&text).map_err(|e| Error::Json { path: config_path.clone(), source: e })?;
        let weights_path = dir.join("model.safetensors");
        Ok(Checkpoint { dir, config_path, config, weights_path, defaulted: Default::default() })
    }

    /// The config parsed into a typed struct.
    pub fn config<T: DeserializeOwned>(&self) -> Result<T> {
        serde_json::from_value(self.config.clone()).map_err(|e| Error::Json { path: self.config_path.clone(), source: e })
    }

    /// The config parsed into its typed struct and checked by `validate` (the config type's
    /// own `validate`, which names `config.json` in its errors).
    pub fn validated_config<T: DeserializeOwned + serde::Serialize>(&self, validate: impl FnOnce(&T, &Path) -> Result<()>) -> Result<T> {
        let config: T = self.config()?;
        let mut missing = Vec::new();
        if let Ok(typed) = serde_json::to_value(&config) {
            defaulted_fields("", &self.config, &typed, &mut missing);
        }
        *self.defaulted.borrow_mut() = missing;
        validate(&config, &self.config_path)?;
        Ok(config)
    }

    /// Reads `model.safetensors` for loading onto `device`.
    pub fn weights(&self, device: &Device) -> Result<Weights> {
        Ok(self.weights_of(TensorFile::open(&self.weights_path)?, device))
    }

    /// Weights from `file` (this checkpoint's tensors, e.g. with legacy buffers dropped), which
    /// name this config's defaulted fields when they do not fit.
    pub fn weights_of(&self, file: TensorFile, device: &Device) -> Weights {
        let mut w = Weights::new(file, device);
        w.defaulted = Some((self.config_path.clone(), self.defaulted.borrow().clone()));
        w
    }
}

/// What a directory without `config.json` probably is, and the checkpoint inside it to give
/// instead: a training run (`RUN/weights/E`) or a weights directory (`W/decoder`, ...).
fn checkpoint_hint(dir: &Path) -> Option<String> {
    let runs = dir.join("weights");
    if runs.is_dir() {
        let mut epochs: Vec<u64> = std::fs::read_dir(&runs).ok()?.filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok()).collect();
        epochs.sort_unstable();
        if let Some(last) = epochs.last() {
            let all = epochs.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
            return Some(format!(
                "it is a training run: give one of its checkpoints, RUN/weights/E, e.g. {} (epochs saved: {all})",
                runs.join(last.to_string()).display()
            ));
        }
    }
    let models: Vec<&str> = ["dinov2", "owlv2", "sam2", "decoder"].into_iter().filter(|m| dir.join(m).join("config.json").is_file()).collect();
    if !models.is_empty() {
        return Some(format!("it is a weights directory: give one model's checkpoint inside it ({})", models.iter().map(|m| dir.join(m).display().to_string()).collect::<Vec<_>>().join(", ")));
    }
    None
}

/// The fields of `typed` (a config as parsed, defaults filled in) that `raw` (the file) lacks,
/// with the default used, as dotted paths (`vision_config.hidden_size`).
fn defaulted_fields(prefix: &str, raw: &serde_json::Value, typed: &serde_json::Value, out: &mut Vec<(String, serde_json::Value)>) {
    let (Some(raw), Some(typed)) = (raw.as_object(), typed.as_object()) else { return };
    for (k, v) in typed {
        let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match raw.get(k) {
            None => out.push((path, v.clone())),
            Some(r) => defaulted_fields(&path, r, v, out),
        }
    }
}

/// Host data to a device tensor of the given shape: `&device` (its default float dtype), or
/// `(&device, dtype)`.
pub fn to_device<const D: usize>(data: Vec<f32>, shape: [usize; D], options: impl Into<TensorCreationOptions>) -> Tensor<D> {
    Tensor::from_data(TensorData::new(data, shape), options)
}

/// Host i64 data to a device int tensor of the given shape.
pub fn to_device_int<const D: usize>(data: Vec<i64>, shape: [usize; D], device: &Device) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// A device tensor back to host f32 data (widened from f16 under `--precision f16`).
pub fn to_host<const D: usize>(t: Tensor<D>) -> Result<HostTensor> {
    let shape = t.dims().to_vec();
    let data = t.try_into_data().map_err(|e| Error::Backend(format!("{e:?}")))?;
    let data = if data.dtype() == DType::F32 { data } else { data.convert::<f32>() };
    let data = data.try_into_vec::<f32>().map_err(|e| Error::Backend(format!("{e:?}")))?;
    Ok(HostTensor::f32(shape, data))
}

/// Writes f32 tensors to a safetensors file, atomically: the file appears
/// whole or not at all (written next to its destination, then renamed).
pub fn write_safetensors(path: impl AsRef<Path>, tensors: &[(String, HostTensor)]) -> Result<()> {
    let path = path.as_ref();
    let mut views = Vec::new();
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| {
            let data = t.to_f32().expect("outputs are f32");
            (name.clone(), t.shape.clone(), data.iter().flat_map(|x| x.to_le_bytes()).collect())
        })
        .collect();
    for (name, shape, data) in &bytes {
        let view = safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), data)
            .map_err(|e| Error::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
        views.push((name.clone(), view));
    }
    let serialized = safetensors::tensor::serialize(views, None)
        .map_err(|e| Error::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
    crate::output::write_atomic(path, &serialized)
}

use crate::rng::GAMMA as SPLITMIX_GAMMA;

/// `n` values of the stream from `state` on, uniform in `[-half_width, half_width]`.
fn noise(state: u64, n: usize, half_width: f32) -> Vec<f32> {
    let mut rng = crate::rng::SplitMix64(state);
    (0..n).map(|_| rng.symmetric_f32(half_width)).collect()
}

/// Seeded pseudo-random f32 tensors of the given names and shapes, uniform in
/// `[-scale*sqrt(3), scale*sqrt(3)]` (std `scale`): for shape tests and
/// benchmarks of full-size architectures, where no real weights may be downloaded.
/// One splitmix64 stream runs over the tensors in the order given (mirrored
/// bit for bit by `tools/fixtures/decoder.py`); each tensor is generated when
/// taken, from its place in the stream, so a model never holds the whole file.
pub fn random_file(shapes: &[(String, Vec<usize>)], seed: u64, scale: f32) -> TensorFile {
    let mut state = seed ^ SPLITMIX_GAMMA;
    let half_width = scale * 3f32.sqrt();
    let tensors = shapes
        .iter()
        .map(|(name, shape)| {
            let slot = Slot::Random { shape: shape.clone(), state, half_width };
            let n: usize = shape.iter().product();
            state = state.wrapping_add(SPLITMIX_GAMMA.wrapping_mul(n as u64));
            (name.clone(), slot)
        })
        .collect();
    TensorFile { path: format!("<random weights, seed {seed}>").into(), tensors, file: None }
}
