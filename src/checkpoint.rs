//! Hugging Face checkpoints: `config.json` + `model.safetensors`.
//!
//! A [`TensorFile`] reads a whole safetensors file into host memory once and
//! hands tensors out by name. Every tensor is *taken* at most once, so after a
//! model has loaded, whatever is left in the file is a tensor the model does
//! not know about, and [`Weights::finish`] reports it: a checkpoint either
//! loads completely or fails with a message naming the file and the tensors.
//!
//! The name mapping itself lives next to each model (one table per model), so
//! this file knows nothing about any architecture.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Int, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};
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

/// A safetensors file held in memory, tensors taken out by name.
#[derive(Debug)]
pub struct TensorFile {
    path: PathBuf,
    tensors: BTreeMap<String, HostTensor>,
}

impl TensorFile {
    /// Reads and parses `path`. A missing, truncated or malformed file is an error.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::Safetensors { path: path.clone(), message: e.to_string() })?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let raw = view.data();
            let data = match view.dtype() {
                Dtype::F32 => HostData::F32(from_le(raw, f32::from_le_bytes)),
                Dtype::F16 => HostData::F16(from_le(raw, |b: [u8; 2]| half::f16::from_le_bytes(b))),
                Dtype::BF16 => HostData::BF16(from_le(raw, |b: [u8; 2]| half::bf16::from_le_bytes(b))),
                Dtype::I64 => HostData::I64(from_le(raw, i64::from_le_bytes)),
                Dtype::I32 => HostData::I32(from_le(raw, i32::from_le_bytes)),
                Dtype::BOOL => HostData::Bool(raw.iter().map(|&b| b != 0).collect()),
                other => HostData::Other(format!("{other:?}")),
            };
            tensors.insert(name, HostTensor { shape: view.shape().to_vec(), data });
        }
        Ok(TensorFile { path, tensors })
    }

    /// A tensor file built in memory; `label` stands in for a path in messages.
    pub fn from_tensors(label: impl Into<PathBuf>, tensors: BTreeMap<String, HostTensor>) -> Self {
        TensorFile { path: label.into(), tensors }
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
        self.tensors.get(key).map(|t| t.shape.as_slice())
    }

    /// Takes a tensor out of the file. `expected` is only used in the error message.
    pub fn take(&mut self, key: &str, expected: &[usize]) -> Result<HostTensor> {
        self.tensors.remove(key).ok_or_else(|| Error::MissingTensor {
            path: self.path.clone(),
            key: key.to_string(),
            expected: expected.to_vec(),
        })
    }

    /// Takes a float tensor of exactly `shape`, widened to f32.
    pub fn take_f32(&mut self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t = self.take(key, shape)?;
        if t.shape != shape {
            return Err(self.shape_error(key, format!("{shape:?}"), t.shape));
        }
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
        if self.tensors.is_empty() {
            Ok(())
        } else {
            Err(Error::UnexpectedTensors { path: self.path, keys: self.tensors.into_keys().collect() })
        }
    }
}

/// Model weights on a device: a [`TensorFile`] plus the device to put tensors on.
#[derive(Debug)]
pub struct Weights {
    file: TensorFile,
    device: Device,
}

impl Weights {
    /// Weights from a tensor file, to be placed on `device`.
    pub fn new(file: TensorFile, device: &Device) -> Self {
        Weights { file, device: device.clone() }
    }

    /// The device the tensors go to.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The underlying file (to probe for optional tensors).
    pub fn file(&self) -> &TensorFile {
        &self.file
    }

    /// Takes `key` with exactly `shape` as an f32 tensor on the device.
    pub fn tensor<const D: usize>(&mut self, key: &str, shape: [usize; D]) -> Result<Tensor<D>> {
        let data = self.file.take_f32(key, &shape)?;
        Ok(Tensor::from_data(TensorData::new(data, shape), &self.device))
    }

    /// Like [`Weights::tensor`] but reshaped: for tensors stored with extra unit
    /// dimensions (e.g. `cls_token` as `[1, 1, D]`).
    pub fn tensor_as<const D: usize>(&mut self, key: &str, stored: &[usize], shape: [usize; D]) -> Result<Tensor<D>> {
        let data = self.file.take_f32(key, stored)?;
        Ok(Tensor::from_data(TensorData::new(data, shape), &self.device))
    }

    /// Takes `key` with exactly `shape` as host f32 data (for weights that are
    /// rearranged before they go to the device).
    pub fn host(&mut self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        self.file.take_f32(key, shape)
    }

    /// Errors if the file holds tensors that were not loaded.
    pub fn finish(self) -> Result<()> {
        self.file.finish()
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
        let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
        let config = serde_json::from_str(&text).map_err(|e| Error::Json { path: config_path.clone(), source: e })?;
        let weights_path = dir.join("model.safetensors");
        Ok(Checkpoint { dir, config_path, config, weights_path })
    }

    /// The config parsed into a typed struct.
    pub fn config<T: DeserializeOwned>(&self) -> Result<T> {
        serde_json::from_value(self.config.clone()).map_err(|e| Error::Json { path: self.config_path.clone(), source: e })
    }

    /// Reads `model.safetensors` for loading onto `device`.
    pub fn weights(&self, device: &Device) -> Result<Weights> {
        Ok(Weights::new(TensorFile::open(&self.weights_path)?, device))
    }
}

/// Host data to a device tensor of the given shape.
pub fn to_device<const D: usize>(data: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// Host i64 data to a device int tensor of the given shape.
pub fn to_device_int<const D: usize>(data: Vec<i64>, shape: [usize; D], device: &Device) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// A device tensor back to host f32 data.
pub fn to_host<const D: usize>(t: Tensor<D>) -> Result<HostTensor> {
    let shape = t.dims().to_vec();
    let data = t.try_into_data().map_err(|e| Error::Backend(format!("{e:?}")))?;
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
    let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{file_name}.partial-{}", std::process::id()));
    std::fs::write(&tmp, serialized).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Seeded pseudo-random f32 tensors of the given names and shapes, uniform in
/// `[-scale*sqrt(3), scale*sqrt(3)]` (std `scale`): for shape tests and
/// benchmarks of full-size architectures, where no real weights may be downloaded.
pub fn random_file(shapes: &[(String, Vec<usize>)], seed: u64, scale: f32) -> TensorFile {
    let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        // splitmix64
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let half_width = scale * 3f32.sqrt();
    let tensors = shapes
        .iter()
        .map(|(name, shape)| {
            let n = shape.iter().product();
            let data = (0..n).map(|_| ((next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * half_width).collect();
            (name.clone(), HostTensor::f32(shape.clone(), data))
        })
        .collect();
    TensorFile::from_tensors(format!("<random weights, seed {seed}>"), tensors)
}
