//! `lastmeter infer`: one model, raw tensors in and out (docs/DESIGN.md). The adapters from
//! input tensors to each model live here, one file per model, so that the models know nothing of
//! this command.

pub mod decoder;
pub mod dinov2;
pub mod owlv2;
pub mod sam2;
pub mod sam2_video;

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
    /// SAM2.1's video model: box prompts on frame 0, propagated through the frames.
    #[value(name = "sam2_video")]
    Sam2Video,
}

/// Runs `model` from `checkpoint` on the tensors of `inputs` and writes its
/// outputs to `output` (only once everything succeeded); returns them too.
pub fn run(model: ModelKind, checkpoint: &Path, inputs: &Path, output: &Path, device: &Device) -> Result<Vec<(String, HostTensor)>> {
    let inputs = TensorFile::open(inputs)?;
    let outputs = match model {
        ModelKind::Dinov2 => dinov2::infer(checkpoint, inputs, device)?,
        ModelKind::Decoder => decoder::infer(checkpoint, inputs, device)?,
        ModelKind::Owlv2 => owlv2::infer(checkpoint, inputs, device)?,
        ModelKind::Sam2 => sam2::infer(checkpoint, inputs, device)?,
        ModelKind::Sam2Video => sam2_video::infer(checkpoint, inputs, device)?,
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

/// docs/DESIGN.md's error of `got` against `expected`: max |got - expected| / max(1, max |expected|),
/// infinite where `got` holds a NaN or an infinity. Entries that say "never" (OWLv2's padded
/// queries: `f32::MIN` from transformers, `-inf` under `--precision f16`) must say it on both
/// sides and stay out of the scale, which they would otherwise make meaningless.
pub fn rel_err(got: &[f32], expected: &[f32]) -> f32 {
    let never = |x: f32| x == f32::MIN || x == f32::NEG_INFINITY;
    let scale = expected.iter().filter(|x| !never(**x)).fold(1.0f32, |m, x| m.max(x.abs()));
    let diff = got.iter().zip(expected).fold(0.0f32, |m, (&g, &e)| match (never(g), never(e)) {
        (true, true) => m,
        (false, false) if g.is_finite() => m.max((g - e).abs()),
        _ => f32::INFINITY,
    });
    diff / scale
}

/// `lastmeter compare`: [`rel_err`] of each tensor of `expected` against the same name in
/// `got` (both safetensors files, e.g. an `infer` output and a PyTorch fixture), by name.
/// Errors on a tensor missing from `got`, a shape mismatch or a non-float tensor.
pub fn compare(got: &Path, expected: &Path) -> Result<Vec<(String, f32)>> {
    let mut g = TensorFile::open(got)?;
    let mut e = TensorFile::open(expected)?;
    let mut out = Vec::new();
    for key in e.remaining() {
        let et = e.take(&key, &[])?;
        let gt = g.take(&key, &et.shape)?;
        let (Some(gv), Some(ev)) = (gt.to_f32(), et.to_f32()) else {
            return Err(Error::Input(format!("{key}: compare takes float tensors, found {} and {}", gt.data.dtype_name(), et.data.dtype_name())));
        };
        out.push((key, rel_err(&gv, &ev)));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::rel_err;

    #[test]
    fn rel_err_scales_by_the_largest_expected_value_but_never_by_a_padded_logit() {
        assert_eq!(rel_err(&[1.0, 2.5], &[1.0, 2.0]), 0.25);
        assert_eq!(rel_err(&[0.5], &[0.25]), 0.25, "scale at least 1");
        // f32::MIN (transformers) and -inf (f16) both mean a padded query: equal, out of the scale.
        assert_eq!(rel_err(&[f32::NEG_INFINITY, 2.5], &[f32::MIN, 2.0]), 0.25);
        assert_eq!(rel_err(&[0.0, 2.0], &[f32::MIN, 2.0]), f32::INFINITY);
        assert_eq!(rel_err(&[f32::NAN], &[1.0]), f32::INFINITY);
    }
}
