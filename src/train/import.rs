//! `lastmeter import-decoder PTH --out DIR`: a score decoder trained by the PyTorch reference
//! (`torch.save(model.state_dict())`, a `.pth`) as a checkpoint directory (`config.json` +
//! `model.safetensors`, the ScoreMlp5 names), without Python: what `tools/fetch_weights.py
//! --decoder-pth` does with torch, on the robot itself.
//!
//! The state dict may be the decoder's own, or a whole model's with the decoder under
//! `action_decoder.`, with or without DataParallel's `module.`, also inside a checkpoint dict
//! (`state_dict`, `model_state_dict`, `model`). Its 18 tensors must have consistent shapes:
//! `box_hidden`, `hidden` and `pool_size` come from them (`box_fc_layer.2` is
//! `Linear(box_hidden, T*T)` with `T = pool_size²` tokens); `embed_dim` (the DINOv2 width the
//! decoder was trained on) leaves no trace in the weights and is given (`--embed-dim`, 1024).

use std::path::Path;

use serde_json::json;

use super::torch_pt::{self, PtTensor};
use crate::checkpoint::{HostTensor, write_safetensors};
use crate::error::{Error, Result};
use crate::models::decoder::DecoderConfig;

/// The layers of the score decoder, in the order of the reference's `ScoreMlp5`.
const LAYERS: [&str; 9] = ["box_fc_layer.0", "box_fc_layer.2", "fc_layer1.0", "fc_layer2.0", "fc_layer3.0", "fc_layer4.0", "fc_layer_x", "fc_layer_y", "fc_layer_r"];

/// What an import wrote.
#[derive(Debug, Clone)]
pub struct Imported {
    /// The architecture, from the shapes (and `embed_dim` as given).
    pub config: DecoderConfig,
    /// Keys of the file that are not the decoder's (a whole model's other parts), left out.
    pub ignored: Vec<String>,
}

/// Tensors of a state dict with their names.
type StateDict = Vec<(String, PtTensor)>;

/// The decoder's tensors of a state dict, by their ScoreMlp5 names.
fn decoder_tensors(pth: &Path, sd: StateDict) -> Result<(StateDict, Vec<String>)> {
    let strip = |k: &str| k.strip_prefix("module.").unwrap_or(k).to_string();
    let mut sd: Vec<(String, PtTensor)> = sd.into_iter().map(|(k, t)| (strip(&k), t)).collect();
    let mut ignored = Vec::new();
    if sd.iter().any(|(k, _)| k.starts_with("action_decoder.")) {
        let (dec, rest): (Vec<_>, Vec<_>) = sd.into_iter().partition(|(k, _)| k.starts_with("action_decoder."));
        ignored.extend(rest.into_iter().map(|(k, _)| k));
        sd = dec.into_iter().map(|(k, t)| (k["action_decoder.".len()..].to_string(), t)).collect();
    }
    let keys: Vec<String> = LAYERS.iter().flat_map(|l| [format!("{l}.weight"), format!("{l}.bias")]).collect();
    let missing: Vec<&String> = keys.iter().filter(|k| !sd.iter().any(|(n, _)| n == *k)).collect();
    if !missing.is_empty() {
        let mut found: Vec<&str> = sd.iter().map(|(k, _)| k.as_str()).collect();
        found.sort_unstable();
        let more = if found.len() > 8 { " ..." } else { "" };
        return Err(Error::Input(format!(
            "{}: not a score decoder: missing {} (found {} keys: {}{more})",
            pth.display(),
            missing.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", "),
            found.len(),
            found.iter().take(8).copied().collect::<Vec<_>>().join(", ")
        )));
    }
    let (take, rest): (Vec<_>, Vec<_>) = sd.into_iter().partition(|(k, _)| keys.contains(k));
    ignored.extend(rest.into_iter().map(|(k, _)| k));
    let mut ordered = Vec::with_capacity(keys.len());
    for k in &keys {
        let t = take.iter().find(|(n, _)| n == k).expect("checked above").1.clone();
        ordered.push((k.clone(), t));
    }
    Ok((ordered, ignored))
}

/// The architecture from the shapes, every tensor checked against it.
fn config_of(pth: &Path, tensors: &[(String, PtTensor)], embed_dim: usize) -> Result<DecoderConfig> {
    let shape = |k: &str| tensors.iter().find(|(n, _)| n == k).expect("all 18 present").1.shape.clone();
    let (w0, w2, w1) = (shape("box_fc_layer.0.weight"), shape("box_fc_layer.2.weight"), shape("fc_layer1.0.weight"));
    let (&[box_hidden, _], &[t2, _], &[hidden, _]) = (w0.as_slice(), w2.as_slice(), w1.as_slice()) else {
        return Err(Error::Input(format!(
            "{}: box_fc_layer.0/2 and fc_layer1.0 weights must be 2-d, found {w0:?}, {w2:?}, {w1:?}",
            pth.display()
        )));
    };
    let pool_size = (t2 as f64).powf(0.25).round() as usize;
    if pool_size == 0 || pool_size.pow(4) != t2 {
        return Err(Error::Input(format!(
            "{}: box_fc_layer.2.weight is {w2:?}: its {t2} outputs are not T*T with T = pool_size² tokens",
            pth.display()
        )));
    }
    let mut expected: Vec<(String, Vec<usize>)> = vec![
        ("box_fc_layer.0.weight".into(), vec![box_hidden, 8]),
        ("box_fc_layer.0.bias".into(), vec![box_hidden]),
        ("box_fc_layer.2.weight".into(), vec![t2, box_hidden]),
        ("box_fc_layer.2.bias".into(), vec![t2]),
        ("fc_layer1.0.weight".into(), vec![hidden, 2 * t2]),
        ("fc_layer1.0.bias".into(), vec![hidden]),
    ];
    for l in ["fc_layer2.0", "fc_layer3.0", "fc_layer4.0"] {
        expected.push((format!("{l}.weight"), vec![hidden, hidden]));
        expected.push((format!("{l}.bias"), vec![hidden]));
    }
    for l in ["fc_layer_x", "fc_layer_y", "fc_layer_r"] {
        expected.push((format!("{l}.weight"), vec![3, hidden]));
        expected.push((format!("{l}.bias"), vec![3]));
    }
    let wrong: Vec<String> = expected.iter().filter(|(k, s)| shape(k) != *s).map(|(k, s)| format!("`{k}`: expected {s:?}, found {:?}", shape(k))).collect();
    if !wrong.is_empty() {
        return Err(Error::Input(format!(
            "{}: inconsistent decoder shapes (box_hidden {box_hidden}, pool_size {pool_size}, hidden {hidden}): {}",
            pth.display(),
            wrong.join("; ")
        )));
    }
    let config = DecoderConfig { embed_dim, pool_size, box_hidden, hidden };
    config.validate(pth)?;
    Ok(config)
}

/// Converts `pth` into the checkpoint directory `out` (new or empty; replaced only with `force`),
/// whole or not at all.
pub fn import_decoder(pth: &Path, out: &Path, embed_dim: usize, force: bool) -> Result<Imported> {
    crate::output::check_apart("--out", out, &[("--pth file", pth)])?;
    let bytes = std::fs::read(pth).map_err(|e| Error::io(pth, e))?;
    let sd = torch_pt::parse_state_dict(pth, &bytes)?;
    let (tensors, ignored) = decoder_tensors(pth, sd)?;
    if let Some((k, t)) = tensors.iter().find(|(_, t)| !t.dtype.is_float()) {
        return Err(Error::Input(format!("{}: `{k}` is {:?}; decoder tensors must be floating point", pth.display(), t.dtype)));
    }
    let config = config_of(pth, &tensors, embed_dim)?;
    let host: Vec<(String, HostTensor)> = tensors.iter().map(|(k, t)| (k.clone(), HostTensor::f32(t.shape.clone(), t.to_f32(&bytes)))).collect();
    if let Some((k, _)) = host.iter().find(|(_, t)| t.to_f32().expect("f32").iter().any(|v| !v.is_finite())) {
        return Err(Error::Input(format!("{}: `{k}` holds NaN or infinite values", pth.display())));
    }
    crate::output::fresh_dir("--out", out, force)?;
    write_safetensors(out.join("model.safetensors"), &host)?;
    let text = serde_json::to_string_pretty(&json!({"embed_dim": embed_dim, "pool_size": config.pool_size, "box_hidden": config.box_hidden, "hidden": config.hidden}))
        .expect("json");
    crate::output::write_atomic(&out.join("config.json"), format!("{text}\n").as_bytes())?;
    Ok(Imported { config, ignored })
}
