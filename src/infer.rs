//! `lastmeter infer`: one model, raw tensors in and out (INTERFACES.md).

use std::path::Path;

use burn::tensor::Device;

use crate::checkpoint::{HostData, HostTensor, TensorFile, write_safetensors};
use crate::error::{Error, Result};

/// The models `infer` can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelKind {
    /// DINOv2 with registers.
    Dinov2,
    /// The score decoder.
    Decoder,
    /// OWLv2 open-vocabulary detection.
    Owlv2,
    /// SAM2.1 (Hiera), box prompts, single-mask output.
    Sam2,
}

/// Runs `model` from `checkpoint` on the tensors of `inputs` and writes its
/// outputs to `output` (only once everything succeeded); returns them too.
pub fn run(model: ModelKind, checkpoint: &Path, inputs: &Path, output: &Path, device: &Device) -> Result<Vec<(String, HostTensor)>> {
    let inputs = TensorFile::open(inputs)?;
    let outputs = match model {
        ModelKind::Dinov2 => crate::models::dinov2::infer(checkpoint, inputs, device)?,
        ModelKind::Decoder => crate::models::decoder::infer(checkpoint, inputs, device)?,
        ModelKind::Owlv2 => crate::models::owlv2::infer(checkpoint, inputs, device)?,
        ModelKind::Sam2 => crate::models::sam2::infer(checkpoint, inputs, device)?,
    };
    write_safetensors(output, &outputs)?;
    Ok(outputs)
}

/// `mean, std, min, max` of a tensor, for printing.
pub fn summary(t: &HostTensor) -> String {
    let v = t.to_f32().unwrap_or_default();
    let n = v.len().max(1) as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    let (lo, hi) = v.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    format!("mean {mean:.5} std {:.5} min {lo:.5} max {hi:.5}", var.sqrt())
}

/// Takes the input `key`, which must be F32 and whose shape `check` accepts
/// (`check` returns the expected shape in words when it does not).
pub fn take_f32(file: &mut TensorFile, key: &str, check: impl Fn(&[usize]) -> std::result::Result<(), String>) -> Result<HostTensor> {
    let t = file.take(key, &[])?;
    if let Err(expected) = check(&t.shape) {
        return Err(file.shape_error(key, expected, t.shape));
    }
    match t.data {
        HostData::F32(_) => Ok(t),
        other => Err(file.dtype_error(key, "F32", other.dtype_name())),
    }
}

/// Takes the integer input `key` (I64, or I32 widened), shape checked as in [`take_f32`].
pub fn take_i64(file: &mut TensorFile, key: &str, check: impl Fn(&[usize]) -> std::result::Result<(), String>) -> Result<(Vec<usize>, Vec<i64>)> {
    let t = file.take(key, &[])?;
    if let Err(expected) = check(&t.shape) {
        return Err(file.shape_error(key, expected, t.shape));
    }
    match t.data {
        HostData::I64(v) => Ok((t.shape, v)),
        HostData::I32(v) => Ok((t.shape, v.into_iter().map(i64::from).collect())),
        other => Err(file.dtype_error(key, "I64", other.dtype_name())),
    }
}

/// Errors if the input file holds tensors the model does not take.
pub fn finish_inputs(file: TensorFile, accepted: &[&str]) -> Result<()> {
    let extra = file.remaining();
    if extra.is_empty() {
        return Ok(());
    }
    Err(Error::Input(format!(
        "{}: unexpected input tensor(s) {}; this model takes {}",
        file.path().display(),
        extra.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", "),
        accepted.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ")
    )))
}
