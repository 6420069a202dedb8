//! SAM2.1's video model (`Sam2VideoModel`) for one object in a stream of
//! frames, as transformers 5.27.1 computes it in streaming mode: a box prompt
//! makes a frame a conditioning frame; every other frame is segmented from the
//! memory of the conditioning frames, the `num_maskmem - 1` most recent
//! frames and up to `max_object_pointers_in_encoder` object pointers
//! ([`VideoSession::for_video`]: a video known in advance, as
//! `propagate_in_video_iterator` runs it).
//!
//! Per frame ([`Sam2VideoModel::track`]): the image side of [`Sam2Model`]; on a
//! tracked frame the memory attention conditions the lowest FPN level on the
//! bank ([`VideoSession`]); the SAM head (box prompt: single mask with the
//! stability fallback; no prompt: the best of the multimask outputs); the
//! object score decides presence (absent: mask logits -1024, the learned
//! no-object pointer, the occlusion embedding in the memory); then the memory
//! encoder turns the frame's mask and features into its memory.
//!
//! Top-level weight names beyond [`Sam2Model`]'s (hub = in-memory names; `C` the
//! FPN width, `K` the memory width):
//!
//! | tensor | shape | use |
//! |---|---|---|
//! | `memory_encoder.*` | see [`super::memory_encoder`] | a frame's memory |
//! | `memory_attention.*` | see [`super::memory_attention`] | conditioning on the bank |
//! | `memory_temporal_positional_encoding` | `[num_maskmem, 1, 1, K]` | by the memory's age |
//! | `object_pointer_proj.*` | 3-layer MLP `C -> C -> C` | the selected mask token -> pointer |
//! | `no_object_pointer` | `[1, C]` | the pointer of a frame without the object |
//! | `temporal_positional_encoding_projection_layer` | Linear `C -> K` | pointers' temporal encoding (when enabled) |
//! | `occlusion_spatial_embedding_parameter` | `[1, K]` | memory of a frame without the object (when enabled) |
//! | `no_memory_positional_encoding` `[1, 1, C]`, `mask_downsample` (Conv2d 1->1, 4x4) | | unused by box prompts: read and dropped |

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Device, Tensor};

use crate::checkpoint::{Checkpoint, ShapeList, TensorFile, Weights, to_device, to_host};
use crate::error::{Error, Result};
use crate::nn::interpolate::{Filter, resize};
use crate::nn::{Activation, Linear};

use super::config::{Sam2Config, VideoConfig};
use super::memory_attention::{MEMORY_KV_DIM, MemoryAttention, MemoryBank};
use super::memory_encoder::{EncodedMemory, MemoryEncoder};
use super::two_way::FeedForward;
use super::{ImageEmbeddings, Sam2Model};

/// The mask logit transformers writes where the object is absent (`NO_OBJ_SCORE`).
pub const NO_OBJECT_SCORE: f32 = -1024.0;

/// What the session keeps of one frame.
#[derive(Debug, Clone)]
pub struct FrameMemory {
    /// The memory encoder's output (bf16-rounded) and its position encoding, `[h*w, K]` each.
    pub memory: EncodedMemory,
    /// `[1, C]`.
    pub object_pointer: Tensor<2>,
    /// The frame's object-score logit.
    pub object_score_logit: f32,
}

/// The memory of one tracked object over a stream of frames
/// (`Sam2VideoInferenceSession` for one object, streaming).
#[derive(Debug, Default, Clone)]
pub struct VideoSession {
    /// Conditioning (prompted) frames in the order they came.
    cond: Vec<(usize, FrameMemory)>,
    /// Tracked frames still within reach of the memory or the pointers.
    tracked: BTreeMap<usize, FrameMemory>,
    frames: usize,
    /// The video's length when it is known in advance (`None`: a stream).
    video_frames: Option<usize>,
}

impl VideoSession {
    /// An empty session for a stream of frames (transformers' `model(session, frame=...)`).
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty session for a video of `frames` frames known in advance
    /// (`propagate_in_video_iterator`): object pointers reach at most the video's length.
    pub fn for_video(frames: usize) -> Self {
        VideoSession { video_frames: Some(frames), ..Self::default() }
    }

    /// Frames seen so far (the next frame's index).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Whether a prompt has been given (tracking needs one).
    pub fn has_prompt(&self) -> bool {
        !self.cond.is_empty()
    }

    /// The memory of `frame`, if the session still holds it.
    pub fn memory(&self, frame: usize) -> Option<&FrameMemory> {
        self.cond.iter().find(|(i, _)| *i == frame).map(|(_, m)| m).or_else(|| self.tracked.get(&frame))
    }

    /// The video's length, when it was known in advance ([`Self::for_video`]).
    pub fn video_frames(&self) -> Option<usize> {
        self.video_frames
    }

    /// Every held frame: (index, conditioning, memory), conditioning frames first in the order they came.
    pub fn held(&self) -> impl Iterator<Item = (usize, bool, &FrameMemory)> {
        self.cond.iter().map(|(i, m)| (*i, true, m)).chain(self.tracked.iter().map(|(i, m)| (*i, false, m)))
    }

    /// A session from saved parts (see [`Self::held`]); errors when they do not fit together.
    pub fn restore(frames: usize, video_frames: Option<usize>, held: Vec<(usize, bool, FrameMemory)>) -> Result<Self> {
        let mut s = VideoSession { frames, video_frames, ..Self::default() };
        for (i, conditioning, m) in held {
            if i >= frames || s.memory(i).is_some() {
                return Err(Error::Input(format!("sam2 video session: frame {i} held twice or beyond the {frames} frames seen")));
            }
            if conditioning {
                s.cond.push((i, m));
            } else {
                s.tracked.insert(i, m);
            }
        }
        Ok(s)
    }

    /// Bytes of tensor data the session holds.
    pub fn memory_bytes(&self) -> usize {
        let one = |m: &FrameMemory| 4 * (m.memory.features.dims().iter().product::<usize>() * 2 + m.object_pointer.dims().iter().product::<usize>());
        self.cond.iter().map(|(_, m)| one(m)).chain(self.tracked.values().map(one)).sum()
    }
}

/// One frame's result.
#[derive(Debug, Clone)]
pub struct TrackedFrame {
    /// The frame's index in the session.
    pub frame: usize,
    /// Whether it was prompted (a conditioning frame).
    pub conditioning: bool,
    /// `[4h, 4w]` low-resolution mask logits (all [`NO_OBJECT_SCORE`] when the object is absent).
    pub pred_masks: Vec<f32>,
    /// `(4h, 4w)`.
    pub mask_hw: (usize, usize),
    /// The object-score logit (`> 0`: present).
    pub object_score_logit: f32,
    /// The selected mask's predicted IoU.
    pub iou_score: f32,
    /// `[1, h, w, C]`: what the SAM head saw (the memory-conditioned features on a tracked frame).
    pub conditioned_features: Tensor<4>,
}

impl TrackedFrame {
    /// Whether the object score says the object is in the frame.
    pub fn object_present(&self) -> bool {
        self.object_score_logit > 0.0
    }
}

/// The video model's own parts (memory encoder, memory attention, object
/// pointers), run beside the image model they were loaded with.
#[derive(Debug)]
pub struct Sam2Memory {
    video: VideoConfig,
    memory_encoder: MemoryEncoder,
    memory_attention: MemoryAttention,
    /// `[num_maskmem, K]` host rows.
    temporal_encoding: Vec<f32>,
    object_pointer_proj: FeedForward,
    no_object_pointer: Tensor<2>,
    pointer_temporal_proj: Option<Linear>,
    occlusion: Option<Tensor<1>>,
    /// `[1, h*w, C]`: the lowest level's sine position encoding.
    features_pos: Tensor<3>,
}

/// `Sam2VideoModel` in eval mode for one object: the image model and the video parts.
#[derive(Debug)]
pub struct Sam2VideoModel {
    /// The image side, prompt encoder and mask decoder (`Sam2Model`'s).
    pub image: Sam2Model,
    /// The video parts.
    pub memory: Sam2Memory,
}

impl Sam2VideoModel {
    /// Loads a checkpoint directory (`config.json` + `model.safetensors`) of a `sam2_video` model.
    pub fn from_checkpoint(dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let ckpt = Checkpoint::open(dir)?;
        let config = ckpt.validated_config(|c: &Sam2Config, p| {
            c.validate(p)?;
            validate_video(c, p)
        })?;
        ckpt.weights(device)?.build(|w| Self::load(w, config))
    }

    /// Loads from weights with hub key names; the caller checks that every tensor was used.
    pub fn load(w: &Weights, config: Sam2Config) -> Result<Self> {
        let memory_config = config.clone();
        // The video parts first: the image model drops whatever video tensors remain.
        let memory = Sam2Memory::load_parts(w, &memory_config)?;
        let image = Sam2Model::load(w, config)?;
        let memory = memory.finish(&image);
        Ok(Sam2VideoModel { image, memory })
    }

    /// A model with seeded random weights (shape tests and benchmarks; never for results).
    pub fn random(config: Sam2Config, seed: u64, device: &Device) -> Result<Self> {
        let path = Path::new("<random config>");
        config.validate(path)?;
        validate_video(&config, path)?;
        Weights::new(random_checkpoint(&config, seed), device).build(|w| Self::load(w, config))
    }

    /// The device it runs on.
    pub fn device(&self) -> &Device {
        self.image.device()
    }

    /// One frame, `pixel_values` `[1, 3, S, S]`: [`Sam2Memory::track`] with this image model.
    pub fn track(&self, session: &mut VideoSession, pixel_values: Tensor<4>, prompt: Option<[f32; 4]>) -> Result<TrackedFrame> {
        self.memory.track(&self.image, session, pixel_values, prompt)
    }

    /// [`Sam2Memory::track_embedded`] with this image model.
    pub fn track_embedded(&self, session: &mut VideoSession, emb: &ImageEmbeddings, prompt: Option<[f32; 4]>) -> Result<TrackedFrame> {
        self.memory.track_embedded(&self.image, session, emb, prompt)
    }
}

/// [`Sam2Memory`] before the image model exists (it needs the neck's position encoding).
pub struct MemoryParts(Sam2Memory);

impl MemoryParts {
    /// Completes the parts with `image`'s lowest-level position encoding.
    pub fn finish(self, image: &Sam2Model) -> Sam2Memory {
        let mut m = self.0;
        let c = image.config.vision_config.fpn_hidden_size;
        let (h, wd) = image.config.embedding_grid();
        let pe = super::chw_to_hwc(&image.neck().position_encoding(h, wd), c);
        m.features_pos = to_device(pe, [1, h * wd, c], image.device());
        m
    }
}

impl Sam2Memory {
    /// Loads the video parts of a `sam2_video` checkpoint (the scope `w` is in: the top
    /// level); [`MemoryParts::finish`] completes them with the image model.
    pub fn load_parts(w: &Weights, config: &Sam2Config) -> Result<MemoryParts> {
        let v = config.video.clone();
        let c = config.vision_config.fpn_hidden_size;
        let k = v.memory_encoder_output_channels;
        let memory_encoder = MemoryEncoder::load(&w.pp("memory_encoder"), &v)?;
        let memory_attention = MemoryAttention::load(&w.pp("memory_attention"), &v)?;
        let temporal_encoding = w.host("memory_temporal_positional_encoding", &[v.num_maskmem, 1, 1, k])?;
        let object_pointer_proj = FeedForward::load(&w.pp("object_pointer_proj"), c, c, c, 3, Activation::Relu, false)?;
        let no_object_pointer = w.tensor_f32("no_object_pointer", [1, c])?;
        let pointer_temporal_proj = if v.enable_temporal_pos_encoding_for_object_pointers {
            Some(Linear::load(&w.pp("temporal_positional_encoding_projection_layer"), c, k, true)?)
        } else {
            None
        };
        let occlusion = if v.enable_occlusion_spatial_embedding {
            Some(w.tensor_as("occlusion_spatial_embedding_parameter", &[1, k], [k])?)
        } else {
            None
        };
        let features_pos = Tensor::zeros([1, 1, c], w.device());
        Ok(MemoryParts(Sam2Memory {
            video: v,
            memory_encoder,
            memory_attention,
            temporal_encoding,
            object_pointer_proj,
            no_object_pointer,
            pointer_temporal_proj,
            occlusion,
            features_pos,
        }))
    }

    /// The video fields of the config.
    pub fn video_config(&self) -> &VideoConfig {
        &self.video
    }

    /// The memory encoder (for stage-wise checks).
    pub fn memory_encoder(&self) -> &MemoryEncoder {
        &self.memory_encoder
    }

    /// The memory attention (for stage-wise checks).
    pub fn memory_attention(&self) -> &MemoryAttention {
        &self.memory_attention
    }

    /// One frame, `pixel_values` `[1, 3, S, S]`. With `prompt` (a box, x1 y1 x2 y2
    /// in model-input pixels) it becomes a conditioning frame; without, the
    /// object is tracked from the session's memory (which needs an earlier prompt).
    pub fn track(&self, image: &Sam2Model, session: &mut VideoSession, pixel_values: Tensor<4>, prompt: Option<[f32; 4]>) -> Result<TrackedFrame> {
        if prompt.is_none() && !session.has_prompt() {
            return Err(Error::Input("sam2 video: a frame to track before any prompt; the first frame needs a box".into()));
        }
        if pixel_values.dims()[0] != 1 {
            return Err(Error::Input(format!("sam2 video: {} frames at once; a session takes one frame at a time", pixel_values.dims()[0])));
        }
        let emb = image.image_embeddings(pixel_values)?;
        self.track_embedded(image, session, &emb, prompt)
    }

    /// [`Self::track`] on the frame's image embeddings (computed once for any number of objects).
    pub fn track_embedded(&self, image: &Sam2Model, session: &mut VideoSession, emb: &ImageEmbeddings, prompt: Option<[f32; 4]>) -> Result<TrackedFrame> {
        if prompt.is_none() && !session.has_prompt() {
            return Err(Error::Input("sam2 video: a frame to track before any prompt; the first frame needs a box".into()));
        }
        if let Some(n) = session.video_frames
            && session.frames >= n
        {
            return Err(Error::Input(format!("sam2 video: frame {} of a {n}-frame video", session.frames)));
        }
        if emb.batch() != 1 {
            return Err(Error::Input(format!("sam2 video: {} frames at once; a session takes one frame at a time", emb.batch())));
        }
        let t = session.frames;
        let [_, h, w, c] = emb.features.dims();
        let conditioning = prompt.is_some();

        let pix_feat = if conditioning || self.video.num_maskmem == 0 {
            // An initial conditioning frame sees no memory, only the no-memory embedding.
            if self.video.num_maskmem == 0 { emb.features.clone() } else { emb.image.clone() }
        } else {
            let bank = self.bank(image, session, t)?;
            let current = emb.features.clone().reshape([1, h * w, c]);
            self.memory_attention.forward(current, self.features_pos.clone(), &bank)?.reshape([1, h, w, c])
        };

        let pe = image.prompt_encoder();
        let (sparse, tokens, points) = match prompt {
            Some(b) => (pe.embed_boxes(&b)?, 3, 2),
            None => (pe.embed_nothing(), 2, 0),
        };
        let v = &self.video;
        let multimask = v.multimask_output_in_sam
            && (conditioning || v.multimask_output_for_tracking)
            && (v.multimask_min_pt_num..=v.multimask_max_pt_num).contains(&points);
        let out = image.decode(&pix_feat, emb, sparse, tokens, 1);
        let m = out.all_iou_scores.dims()[1];
        let host = |t: Tensor<2>| -> Result<Vec<f32>> { Ok(to_host(t)?.to_f32().expect("f32")) };
        let [_, _, mh, mw] = out.all_masks.dims();
        let object_score_logit = host(out.object_score_logits)?[0];
        let (mut low, iou_score, token) = if multimask && m > 1 {
            let ious = host(out.all_iou_scores)?;
            // torch.argmax: the first of equal maxima.
            let best = (1..m).fold(1, |b, i| if ious[i] > ious[b] { i } else { b });
            let masks = host(out.all_masks.narrow(1, best, 1).reshape([1, mh * mw]))?;
            (masks, ious[best], out.mask_tokens.narrow(1, best, 1))
        } else {
            let masks = host(out.masks.reshape([1, mh * mw]))?;
            (masks, host(out.iou_scores)?[0], out.mask_tokens.narrow(1, 0, 1))
        };
        let present = object_score_logit > 0.0;
        if !present {
            low.iter_mut().for_each(|v| *v = NO_OBJECT_SCORE);
        }
        let object_pointer = if present { self.object_pointer_proj.forward(token.reshape([1, c])) } else { self.no_object_pointer.clone() };

        // The frame's memory: the mask at the input size, binarised when it came from a
        // prompt, else its probabilities; scaled and biased into the SAM logit range.
        let s = image.input_size();
        let high = resize(&low, 1, (mh, mw), (s, s), Filter::Bilinear);
        let device = image.device().clone();
        let high = to_device(high, [1, 1, s, s], &device);
        let probs = if conditioning { high.greater_elem(0.0).float() } else { burn::tensor::activation::sigmoid(high) };
        let mask_for_mem = probs.mul_scalar(v.sigmoid_scale_for_mem_enc as f32).add_scalar(v.sigmoid_bias_for_mem_enc as f32);
        let occlusion = if present { None } else { self.occlusion.as_ref() };
        let memory = self.memory_encoder.encode(emb.features.clone(), mask_for_mem, occlusion)?;

        let frame = FrameMemory { memory, object_pointer, object_score_logit };
        if conditioning {
            session.cond.push((t, frame));
        } else {
            session.tracked.insert(t, frame);
        }
        session.frames += 1;
        // Older tracked frames are never read again: drop them.
        let reach = (v.num_maskmem.saturating_sub(1)).max(v.max_object_pointers_in_encoder.saturating_sub(1));
        let next = session.frames;
        session.tracked.retain(|&i, _| i + reach >= next);
        Ok(TrackedFrame { frame: t, conditioning, pred_masks: low, mask_hw: (mh, mw), object_score_logit, iou_score, conditioned_features: pix_feat })
    }

    /// `_prepare_memory_conditioned_features`' inputs for tracked frame `t`: the
    /// spatial memories (conditioning frames, then the recent frames oldest
    /// first) with their temporal encodings, then the object pointers.
    pub fn bank(&self, image: &Sam2Model, session: &VideoSession, t: usize) -> Result<MemoryBank> {
        let v = &self.video;
        let k = v.memory_encoder_output_channels;
        let c = image.config.vision_config.fpn_hidden_size;
        let (selected, unselected) = select_closest_cond_frames(t, &session.cond, v.max_cond_frame_num);
        let tpos = |row: usize| &self.temporal_encoding[row * k..(row + 1) * k];
        let mut spatial: Vec<(&FrameMemory, &[f32])> = selected.iter().map(|&(_, m)| (m, tpos(v.num_maskmem - 1))).collect();
        for offset in (1..v.num_maskmem).rev() {
            let Some(prev) = t.checked_sub(offset) else { continue };
            let found = session.tracked.get(&prev).or_else(|| unselected.iter().find(|(i, _)| *i == prev).map(|(_, m)| *m));
            if let Some(m) = found {
                spatial.push((m, tpos(offset - 1)));
            }
        }
        let (h, w) = image.config.embedding_grid();
        for (m, _) in &spatial {
            let (f, p) = (m.memory.features.dims(), m.memory.pos_enc.dims());
            if f != [h * w, k] || p != [h * w, k] {
                return Err(Error::Input(format!("sam2 video: a held memory is {f:?} / {p:?}, this model makes [{}, {k}]", h * w)));
            }
        }
        for (_, _, m) in session.held() {
            let d = m.object_pointer.dims();
            if d != [1, c] {
                return Err(Error::Input(format!("sam2 video: a held object pointer is {d:?}, this model makes [1, {c}]")));
            }
        }
        let device = image.device().clone();
        let mut memory = Vec::with_capacity(spatial.len() + 1);
        let mut pos = Vec::with_capacity(spatial.len() + 1);
        for (m, enc) in &spatial {
            memory.push(m.memory.features.clone());
            pos.push(m.memory.pos_enc.clone() + to_device(enc.to_vec(), [1, k], &device));
        }

        // Object pointers: every conditioning frame up to t, then tracked frames up to
        // max_pointers - 1 back (in a stream, max_object_pointers_in_encoder; in a video
        // known in advance, no more than its length).
        let max_ptrs = session.video_frames.map_or(v.max_object_pointers_in_encoder, |n| n.min(v.max_object_pointers_in_encoder));
        let mut offsets = Vec::new();
        let mut pointers = Vec::new();
        for (i, m) in session.cond.iter().filter(|(i, _)| *i <= t) {
            offsets.push((t - i) as f32);
            pointers.push(m.object_pointer.clone());
        }
        for d in 1..max_ptrs {
            let Some(r) = t.checked_sub(d) else { break };
            if let Some(m) = session.tracked.get(&r) {
                offsets.push(d as f32);
                pointers.push(m.object_pointer.clone());
            }
        }
        let mut pointer_tokens = 0;
        if !pointers.is_empty() {
            let p = pointers.len();
            let ptr = Tensor::cat(pointers, 0); // [P, C]
            let ptr_pos = match &self.pointer_temporal_proj {
                Some(proj) => {
                    let denom = (max_ptrs - 1) as f32;
                    let normalized: Vec<f32> = offsets.iter().map(|o| o / denom).collect();
                    proj.forward(to_device(sine_pe_1d(&normalized, c), [p, c], &device))
                }
                None => Tensor::zeros([p, k], &device),
            };
            let splits = c / k;
            // A pointer wider than the memory becomes `C / K` tokens, its encoding repeated.
            let ptr = ptr.reshape([p * splits, k]);
            let ptr_pos = if splits > 1 { ptr_pos.reshape([p, 1, k]).expand([p, splits, k]).reshape([p * splits, k]) } else { ptr_pos };
            pointer_tokens = p * splits;
            memory.push(ptr);
            pos.push(ptr_pos);
        }
        let n = spatial.len();
        let memory = Tensor::cat(memory, 0).unsqueeze::<3>();
        let pos = Tensor::cat(pos, 0).unsqueeze::<3>();
        Ok(MemoryBank { memory, pos, spatial: n, pointers: pointer_tokens })
    }
}

/// `_select_closest_cond_frames`: all conditioning frames when `max` is -1 or not
/// exceeded; else the closest before `t`, the closest at or after, then the
/// nearest others. Returns (selected, unselected), each in transformers' order.
type CondRef<'a> = (usize, &'a FrameMemory);
fn select_closest_cond_frames(t: usize, cond: &[(usize, FrameMemory)], max: i64) -> (Vec<CondRef<'_>>, Vec<CondRef<'_>>) {
    let all: Vec<CondRef<'_>> = cond.iter().map(|(i, m)| (*i, m)).collect();
    if max < 0 || all.len() <= max as usize {
        return (all, Vec::new());
    }
    let mut selected: Vec<CondRef<'_>> = Vec::new();
    if let Some(b) = all.iter().filter(|(i, _)| *i < t).max_by_key(|(i, _)| *i) {
        selected.push(*b);
    }
    if let Some(a) = all.iter().filter(|(i, _)| *i >= t).min_by_key(|(i, _)| *i) {
        selected.push(*a);
    }
    let remain = (max as usize).saturating_sub(selected.len());
    let mut rest: Vec<CondRef<'_>> = all.iter().filter(|(i, _)| !selected.iter().any(|(s, _)| s == i)).copied().collect();
    // Python's sorted() is stable: ties keep ascending frame order.
    rest.sort_by_key(|(i, _)| i.abs_diff(t));
    selected.extend(rest.into_iter().take(remain));
    let unselected = all.into_iter().filter(|(i, _)| !selected.iter().any(|(s, _)| s == i)).collect();
    (selected, unselected)
}

/// `get_1d_sine_pe(pos, dim)`: `[sin(pos / 10000^(2 (i // 2) / (dim/2))) ..., cos(...) ...]`, `[n, dim]`.
fn sine_pe_1d(pos: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let dim_t: Vec<f32> = (0..half).map(|i| 10000f32.powf((2 * (i / 2)) as f32 / half as f32)).collect();
    let mut out = Vec::with_capacity(pos.len() * dim);
    for &p in pos {
        out.extend(dim_t.iter().map(|d| (p / d).sin()));
        out.extend(dim_t.iter().map(|d| (p / d).cos()));
    }
    out
}

/// Checks what the video model needs beyond [`Sam2Config::validate`].
pub fn validate_video(cfg: &Sam2Config, path: &Path) -> Result<()> {
    let err = |field: &str, msg: String| Err(Error::config(path, field, msg));
    let v = &cfg.video;
    let c = cfg.vision_config.fpn_hidden_size;
    if cfg.model_type != "sam2_video" {
        return err("model_type", format!("the video model needs a \"sam2_video\" checkpoint, found {:?}", cfg.model_type));
    }
    for (field, value) in [
        ("memory_attention_hidden_size", v.memory_attention_hidden_size),
        ("memory_encoder_hidden_size", v.memory_encoder_hidden_size),
        ("mask_downsampler_embed_dim", v.mask_downsampler_embed_dim),
        ("memory_fuser_embed_dim", v.memory_fuser_embed_dim),
    ] {
        if value != c {
            return err(field, format!("must equal vision_config.fpn_hidden_size = {c}, found {value}"));
        }
    }
    let k = v.memory_encoder_output_channels;
    if k != MEMORY_KV_DIM {
        return err("memory_encoder_output_channels", format!("transformers builds the memory attention's keys {MEMORY_KV_DIM} wide; found {k}"));
    }
    if k >= c || !c.is_multiple_of(k) {
        // transformers only turns object pointers into memory tokens by splitting them.
        return err("vision_config.fpn_hidden_size", format!("the video model needs an FPN width that is a multiple of {k} and larger, found {c}"));
    }
    let heads = v.memory_attention_num_attention_heads;
    let rate = v.memory_attention_downsample_rate;
    if heads == 0 || rate == 0 || !c.is_multiple_of(rate) || !(c / rate).is_multiple_of(heads) || !v.memory_head_dim().is_multiple_of(4) {
        return err(
            "memory_attention_num_attention_heads",
            format!("{heads} heads at downsample rate {rate} must split {c} into heads a multiple of 4 wide (axial RoPE)"),
        );
    }
    let grid = cfg.embedding_grid();
    if v.memory_attention_rope_feat_sizes.len() != 2 || (v.memory_attention_rope_feat_sizes[1], v.memory_attention_rope_feat_sizes[0]) != grid {
        return err("memory_attention_rope_feat_sizes", format!("must be the lowest FPN level [{}, {}], found {:?}", grid.1, grid.0, v.memory_attention_rope_feat_sizes));
    }
    if let Some(t) = v.rope_parameters.as_ref().and_then(|p| p.get("rope_type")).and_then(|t| t.as_str())
        && t != "axial"
    {
        return err("rope_parameters", format!("only axial RoPE exists for SAM2, found {t:?}"));
    }
    if v.num_maskmem == 0 {
        return err("num_maskmem", "tracking needs a memory (num_maskmem >= 1)".into());
    }
    if v.enable_temporal_pos_encoding_for_object_pointers && v.max_object_pointers_in_encoder < 2 {
        return err(
            "max_object_pointers_in_encoder",
            format!("{} divides the pointers' temporal offsets by zero; needs at least 2", v.max_object_pointers_in_encoder),
        );
    }
    if v.mask_downsampler_stride < 2 || v.mask_downsampler_layers() == 0 {
        return err("mask_downsampler_stride", format!("stride {} and total stride {} give no layer", v.mask_downsampler_stride, v.mask_downsampler_total_stride));
    }
    let s = cfg.input_size();
    if s / v.mask_downsampler_stride.pow(v.mask_downsampler_layers() as u32) != grid.0 {
        return err(
            "mask_downsampler_total_stride",
            format!("brings the {s}x{s} mask to {0}x{0}, not the lowest FPN level {1}x{1}", s / v.mask_downsampler_total_stride.max(1), grid.0),
        );
    }
    for (field, name) in [
        ("memory_attention_feed_forward_hidden_act", &v.memory_attention_feed_forward_hidden_act),
        ("mask_downsampler_hidden_act", &v.mask_downsampler_hidden_act),
        ("memory_fuser_hidden_act", &v.memory_fuser_hidden_act),
    ] {
        if Activation::from_name(name).is_none() {
            return err(field, format!("unsupported activation {name:?}"));
        }
    }
    Ok(())
}

/// Names and shapes of every tensor a video checkpoint of `cfg` holds (hub names).
pub fn checkpoint_shapes(cfg: &Sam2Config) -> Vec<(String, Vec<usize>)> {
    let v = &cfg.video;
    let c = cfg.vision_config.fpn_hidden_size;
    let k = v.memory_encoder_output_channels;
    let s = ShapeList::default();
    for (name, shape) in super::checkpoint_shapes(cfg) {
        s.add(&name, shape);
    }
    MemoryEncoder::shapes(&s.pp("memory_encoder"), v);
    MemoryAttention::shapes(&s.pp("memory_attention"), v);
    s.add("memory_temporal_positional_encoding", [v.num_maskmem, 1, 1, k]);
    FeedForward::shapes(&s.pp("object_pointer_proj"), c, c, c, 3);
    s.add("no_object_pointer", [1, c]);
    s.add("no_memory_positional_encoding", [1, 1, c]);
    s.add("mask_downsample.weight", [1, 1, 4, 4]);
    s.add("mask_downsample.bias", [1]);
    if v.enable_temporal_pos_encoding_for_object_pointers {
        s.linear("temporal_positional_encoding_projection_layer", c, k);
    }
    if v.enable_occlusion_spatial_embedding {
        s.add("occlusion_spatial_embedding_parameter", [1, k]);
    }
    s.into_vec()
}

/// A checkpoint of seeded random weights with the hub's names and shapes.
pub fn random_checkpoint(cfg: &Sam2Config, seed: u64) -> TensorFile {
    crate::checkpoint::random_file(&checkpoint_shapes(cfg), seed, 0.02)
}

impl Sam2Config {
    /// `facebook/sam2.1-hiera-large` as the video model (`sam2_video`, transformers' video defaults).
    pub fn hiera_large_video() -> Self {
        let mut cfg = Self::hiera_large();
        cfg.model_type = "sam2_video".into();
        cfg
    }
}
