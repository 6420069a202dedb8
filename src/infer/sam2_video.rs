//! `lastmeter infer sam2_video`.

use std::path::Path;

use burn::tensor::Device;

use super::{finish_inputs, take_f32};
use crate::checkpoint::{Checkpoint, HostTensor, TensorFile, to_device};
use crate::error::{Error, Result};
use crate::models::sam2::video::{Sam2VideoModel, VideoSession, validate_video};
use crate::models::sam2::{Sam2Config, check_pixel_values};

/// `lastmeter infer sam2_video`: `pixel_values` `[T, 3, S, S]` (the frames of one video),
/// `input_boxes` `[1, N, 4]` prompting frame 0, one object per box -> `pred_masks`
/// `[T, N, h, w]`, `object_score_logits` `[T, N]`: an inference session over the
/// video, the boxes on frame 0, propagated forward (`propagate_in_video_iterator`).
pub fn infer(checkpoint: &Path, mut inputs: TensorFile, device: &Device) -> Result<Vec<(String, HostTensor)>> {
    let ckpt = Checkpoint::open(checkpoint)?;
    let config = ckpt.validated_config(|c: &Sam2Config, p| {
        c.validate(p)?;
        validate_video(c, p)
    })?;
    let px = take_f32(&mut inputs, "pixel_values", |s| check_pixel_values(&config, s).map_err(|e| format!("{e}, the T frames in order")))?;
    let boxes = take_f32(&mut inputs, "input_boxes", |s| match *s {
        [1, n, 4] if n > 0 => Ok(()),
        _ => Err("[1, N>=1, 4] (x1, y1, x2, y2 per object, prompting frame 0)".into()),
    })?;
    finish_inputs(inputs, &["pixel_values", "input_boxes"])?;
    let box_data = boxes.to_f32().expect("checked F32");
    if let Some(v) = box_data.iter().find(|v| !v.is_finite()) {
        return Err(Error::Input(format!("input_boxes: coordinate {v} is not finite")));
    }
    let model = ckpt.weights(device)?.build(|w| Sam2VideoModel::load(w, config))?;
    let (t, s) = (px.shape[0], px.shape[2]);
    let n = boxes.shape[1];
    let frames = px.to_f32().expect("checked F32");
    let mut sessions: Vec<VideoSession> = (0..n).map(|_| VideoSession::for_video(t)).collect();
    let (mut masks, mut scores, mut hw) = (Vec::new(), Vec::with_capacity(t * n), (0, 0));
    for (f, frame) in frames.chunks_exact(3 * s * s).enumerate() {
        let emb = model.image.image_embeddings(to_device(frame.to_vec(), [1, 3, s, s], device))?;
        for (o, session) in sessions.iter_mut().enumerate() {
            let prompt = (f == 0).then(|| [box_data[4 * o], box_data[4 * o + 1], box_data[4 * o + 2], box_data[4 * o + 3]]);
            let out = model.track_embedded(session, &emb, prompt)?;
            hw = out.mask_hw;
            masks.extend_from_slice(&out.pred_masks);
            scores.push(out.object_score_logit);
        }
    }
    Ok(vec![
        ("pred_masks".into(), HostTensor::f32(vec![t, n, hw.0, hw.1], masks)),
        ("object_score_logits".into(), HostTensor::f32(vec![t, n], scores)),
    ])
}
