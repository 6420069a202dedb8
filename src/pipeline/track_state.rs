//! The tracking state of `lastmeter step --state FILE`: the target's SAM2.1 video
//! memory and the steps since the last prompt, carried from one `step` process to
//! the next in one safetensors file (its header's metadata says which goal,
//! prompt and weights it belongs to, so a state is never mixed into another episode).

use std::collections::HashMap;
use std::path::Path;

use burn::tensor::Device;
use safetensors::{Dtype, SafeTensors};
use serde_json::{Value, json};

use super::policy::TrackState;
use crate::checkpoint::{to_device, to_host};
use crate::error::{Error, Result};
use crate::models::sam2::memory_encoder::EncodedMemory;
use crate::models::sam2::video::{FrameMemory, VideoSession};

const KEY: &str = "lastmeter_track_state";

/// Writes `state` to `path` atomically; `identity` names what it belongs to (compared on load).
pub fn save(path: &Path, state: &TrackState, identity: &Value) -> Result<()> {
    let mut bytes: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut held = Vec::new();
    for (i, conditioning, m) in state.session.held() {
        for (name, t) in [("features", m.memory.features.clone()), ("pos_enc", m.memory.pos_enc.clone()), ("pointer", m.object_pointer.clone())] {
            let h = to_host(t)?;
            bytes.push((format!("frame{i}.{name}"), h.shape.clone(), h.to_f32().expect("f32").iter().flat_map(|x| x.to_le_bytes()).collect()));
        }
        held.push(json!({"frame": i, "conditioning": conditioning, "object_score_logit": m.object_score_logit}));
    }
    let meta = json!({
        "version": 1,
        "identity": identity,
        "frames": state.session.frames(),
        "video_frames": state.session.video_frames(),
        "since_prompt": state.since_prompt,
        "held": held,
    });
    let mut views = Vec::new();
    for (name, shape, data) in &bytes {
        let view = safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), data)
            .map_err(|e| Error::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
        views.push((name.clone(), view));
    }
    let metadata: HashMap<String, String> = [(KEY.to_string(), meta.to_string())].into();
    let serialized =
        safetensors::tensor::serialize(views, Some(metadata)).map_err(|e| Error::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
    crate::output::write_atomic(path, &serialized)
}

/// Reads a state written by [`save`]; `None` when `path` does not exist (a new episode).
/// A state of another goal, prompt or weights is an error naming what differs.
pub fn load(path: &Path, identity: &Value, device: &Device) -> Result<Option<TrackState>> {
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |message: String| Error::Safetensors { path: path.to_path_buf(), message };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("not a tracking state: {e}")))?;
    let meta: Value = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(KEY))
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| bad(format!("not a tracking state (no {KEY} metadata)")))?;
    if meta["version"] != 1 {
        return Err(bad(format!("tracking state version {}, expected 1", meta["version"])));
    }
    if let (Some(saved), Some(now)) = (meta["identity"].as_object(), identity.as_object()) {
        for (k, v) in now {
            if saved.get(k) != Some(v) {
                return Err(Error::Input(format!(
                    "{}: the tracking state belongs to {k} {}, this step has {v}; remove the file to start a new episode",
                    path.display(),
                    saved.get(k).unwrap_or(&Value::Null)
                )));
            }
        }
    }
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let take = |name: &str| -> Result<(Vec<usize>, Vec<f32>)> {
        let t = tensors.tensor(name).map_err(|e| bad(format!("{name}: {e}")))?;
        if t.dtype() != Dtype::F32 {
            return Err(bad(format!("{name}: dtype {:?}, expected F32", t.dtype())));
        }
        Ok((t.shape().to_vec(), t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
    };
    let mut held = Vec::new();
    for h in meta["held"].as_array().ok_or_else(|| bad("no held frames".into()))? {
        let (Some(i), Some(conditioning), Some(score)) = (h["frame"].as_u64(), h["conditioning"].as_bool(), h["object_score_logit"].as_f64()) else {
            return Err(bad(format!("a held frame without frame/conditioning/object_score_logit: {h}")));
        };
        let two = |name: &str| -> Result<burn::tensor::Tensor<2>> {
            let (shape, data) = take(&format!("frame{i}.{name}"))?;
            let [a, b] = shape[..] else { return Err(bad(format!("frame{i}.{name}: shape {shape:?}, expected 2-D"))) };
            Ok(to_device(data, [a, b], device))
        };
        let memory = EncodedMemory { features: two("features")?, pos_enc: two("pos_enc")? };
        held.push((i as usize, conditioning, FrameMemory { memory, object_pointer: two("pointer")?, object_score_logit: score as f32 }));
    }
    let frames = meta["frames"].as_u64().ok_or_else(|| bad("no frame count".into()))? as usize;
    let video_frames = meta["video_frames"].as_u64().map(|v| v as usize);
    let session = VideoSession::restore(frames, video_frames, held)?;
    let since_prompt = meta["since_prompt"].as_u64().unwrap_or(0) as u32;
    Ok(Some(TrackState { session, since_prompt }))
}
