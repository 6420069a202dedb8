//! SAM2.1 (`Sam2Model`) for single images with box prompts, as transformers
//! 5.27.1 computes it with `multimask_output=False`.
//!
//! The image side ([`Sam2Model::image_embeddings`]: Hiera trunk, FPN neck,
//! `no_memory_embedding` on the lowest level used, `conv_s0`/`conv_s1` on the
//! two high-resolution levels) runs once per image; the prompt side
//! ([`Sam2Model::predict`]: prompt encoder, two-way mask decoder, single-mask
//! selection) runs per set of boxes on those embeddings.
//!
//! Top-level weight names (hub = in-memory names; see each component's module
//! for its own table):
//!
//! | prefix | component |
//! |---|---|
//! | `vision_encoder.backbone.*` | [`hiera::Hiera`] |
//! | `vision_encoder.neck.*` | [`neck::Neck`] |
//! | `prompt_encoder.*` | [`prompt_encoder::PromptEncoder`] |
//! | `mask_decoder.*` | [`mask_decoder::MaskDecoder`] |
//! | `shared_image_embedding.positional_embedding` `[2, C/2]` | image-wide random-Fourier grid |
//! | `no_memory_embedding` `[1, 1, C]` | added to the lowest-resolution level |
//!
//! Video-model tensors that `Sam2Model` ignores on load (`memory_*`,
//! `mask_downsample*`, `object_pointer_proj*`, ...) are skipped the same way.

pub mod config;
pub mod hiera;
pub mod mask_decoder;
pub mod memory_attention;
pub mod memory_encoder;
pub mod neck;
pub mod processing;
pub mod prompt_encoder;
pub mod two_way;
pub mod video;

use std::path::Path;

use burn::tensor::{Device, Tensor};

use crate::checkpoint::{Checkpoint, ShapeList, TensorFile, Weights, to_device};
use crate::error::{Error, Result};

pub use config::Sam2Config;
use hiera::Hiera;
use mask_decoder::MaskDecoder;
use neck::Neck;
use prompt_encoder::{PromptEncoder, RandomFourier};

/// Tensors of a SAM2 checkpoint that `Sam2Model` does not use and transformers
/// drops on load (`_keys_to_ignore_on_load_unexpected`): the video model's.
fn ignored_on_load(key: &str) -> bool {
    ["memory_", "mask_downsample", "object_pointer_proj", "temporal_positional_encoding_projection_layer"]
        .iter()
        .any(|p| key.starts_with(p))
        || ["no_memory_positional_encoding", "no_object_pointer", "occlusion_spatial_embedding_parameter"]
            .iter()
            .any(|p| key.contains(p))
}

/// Image-side outputs, reusable for any number of prompts. Channels-last.
#[derive(Debug, Clone)]
pub struct ImageEmbeddings {
    /// `[B, h, w, C]`: the lowest FPN level used, plus `no_memory_embedding`.
    pub image: Tensor<4>,
    /// `[B, h, w, C]`: that level as the neck gives it (what the video model's
    /// memory encoder and memory attention take).
    pub features: Tensor<4>,
    /// `[B, 4h, 4w, C/8]`: `conv_s0` of the highest-resolution level.
    pub feat_s0: Tensor<4>,
    /// `[B, 2h, 2w, C/4]`: `conv_s1` of the second level.
    pub feat_s1: Tensor<4>,
}

impl ImageEmbeddings {
    /// Number of images.
    pub fn batch(&self) -> usize {
        self.image.dims()[0]
    }
}

/// Outputs of [`Sam2Model::predict`] (transformers' output field names).
#[derive(Debug, Clone)]
pub struct Sam2Prediction {
    /// `[B, N, 1, 4h, 4w]` low-resolution mask logits (256x256 for 1024 input).
    pub pred_masks: Tensor<5>,
    /// `[B, N, 1]` predicted IoU of each mask.
    pub iou_scores: Tensor<3>,
    /// `[B, N, 1]` object-presence logit of each box.
    pub object_score_logits: Tensor<3>,
    /// `[B, N, M, 4h, 4w]` every mask token's logits (single-mask token first), before selection.
    pub all_masks: Tensor<5>,
    /// `[B, N, M]` every mask token's predicted IoU.
    pub all_iou_scores: Tensor<3>,
}

/// `Sam2Model` in eval mode, single images, box prompts, single-mask output.
#[derive(Debug)]
pub struct Sam2Model {
    /// The config it was built from.
    pub config: Sam2Config,
    hiera: Hiera,
    neck: Neck,
    prompt_encoder: PromptEncoder,
    mask_decoder: MaskDecoder,
    /// `[C]`.
    no_memory_embedding: Tensor<1>,
    /// `[C]`: the prompt encoder's no-mask embedding.
    no_mask_embedding: Tensor<1>,
    /// `[C, h, w]` host copy and `[1, h*w, C]` device copy of the image-wide positional grid.
    image_pe_host: Vec<f32>,
    image_pe: Tensor<3>,
    device: Device,
}

impl Sam2Model {
    /// Loads a checkpoint directory (`config.json` + `model.safetensors`).
    pub fn from_checkpoint(dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let ckpt = Checkpoint::open(dir)?;
        let config = ckpt.validated_config(Sam2Config::validate)?;
        ckpt.weights(device)?.build(|w| Self::load(w, config))
    }

    /// Loads from weights with hub key names (dropping the video-model tensors
    /// transformers ignores); the caller checks that every tensor was used ([`Weights::build`] does).
    pub fn load(w: &Weights, config: Sam2Config) -> Result<Self> {
        let device = w.device().clone();
        let c = config.vision_config.fpn_hidden_size;
        let hiera = Hiera::load(&w.pp("vision_encoder.backbone"), &config.vision_config.backbone_config)?;
        let neck = Neck::load(&w.pp("vision_encoder.neck"), &config.vision_config)?;
        let prompt_encoder = PromptEncoder::load(&w.pp("prompt_encoder"), &config.prompt_encoder_config)?;
        let mask_decoder = MaskDecoder::load(&w.pp("mask_decoder"), &config.mask_decoder_config)?;
        let shared = RandomFourier::load(w, "shared_image_embedding.positional_embedding", c)?;
        let no_memory_embedding = w.tensor_as("no_memory_embedding", &[1, 1, c], [c])?;
        for key in w.remaining() {
            if ignored_on_load(&key) {
                let shape = w.shape_of(&key).unwrap_or_default();
                w.host(&key, &shape)?;
            }
        }
        let (h, wd) = config.embedding_grid();
        let image_pe_host = shared.grid(h, wd);
        let image_pe = to_device(chw_to_hwc(&image_pe_host, c), [1, h * wd, c], &device);
        let no_mask_embedding = to_device(prompt_encoder.no_mask_embedding().to_vec(), [c], &device);
        Ok(Sam2Model {
            config,
            hiera,
            neck,
            prompt_encoder,
            mask_decoder,
            no_memory_embedding,
            no_mask_embedding,
            image_pe_host,
            image_pe,
            device,
        })
    }

    /// A model with seeded random weights (shape tests and benchmarks; never for results).
    pub fn random(config: Sam2Config, seed: u64, device: &Device) -> Result<Self> {
        config.validate(Path::new("<random config>"))?;
        Weights::new(random_checkpoint(&config, seed), device).build(|w| Self::load(w, config))
    }

    /// The device it runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The input side `S`: `pixel_values` are `[B, 3, S, S]`.
    pub fn input_size(&self) -> usize {
        self.config.input_size()
    }

    /// Checks a `pixel_values` shape; `Err` holds the expected shape in words.
    pub fn check_pixel_values(&self, dims: &[usize]) -> std::result::Result<(), String> {
        check_pixel_values(&self.config, dims)
    }

    /// The neck (for its sine position encoding).
    pub fn neck(&self) -> &Neck {
        &self.neck
    }

    /// The prompt encoder.
    pub fn prompt_encoder(&self) -> &PromptEncoder {
        &self.prompt_encoder
    }

    /// `get_image_wide_positional_embeddings`: `[C, h, w]` row-major.
    pub fn image_positional_embeddings(&self) -> &[f32] {
        &self.image_pe_host
    }

    /// The Hiera trunk alone: each stage's output `[B, H_i, W_i, C_i]`.
    pub fn trunk(&self, pixel_values: Tensor<4>) -> Result<Vec<Tensor<4>>> {
        let dims = pixel_values.dims();
        self.check_pixel_values(&dims).map_err(|e| Error::Input(format!("sam2: pixel_values {dims:?}, expected {e}")))?;
        self.hiera.forward(pixel_values)
    }

    /// `get_image_embeddings`: the image side, computed once per image.
    pub fn image_embeddings(&self, pixel_values: Tensor<4>) -> Result<ImageEmbeddings> {
        let stages = self.trunk(pixel_values)?;
        let levels = self.neck.forward(&stages)?;
        // The model uses the first `num_feature_levels` (= 3) levels, highest resolution first.
        let sizes = &self.config.vision_config.backbone_feature_sizes;
        for (i, size) in sizes.iter().enumerate() {
            let [_, h, w, _] = levels[i].dims();
            if [h, w] != *size {
                return Err(Error::Input(format!(
                    "sam2: FPN level {i} is {h}x{w}, but the config's backbone_feature_sizes say {}x{}",
                    size[0], size[1]
                )));
            }
        }
        let c = self.config.vision_config.fpn_hidden_size;
        let features = levels[2].clone();
        let image = features.clone() + self.no_memory_embedding.clone().reshape([1, 1, 1, c]);
        let feat_s0 = self.mask_decoder.conv_s0.forward(levels[0].clone());
        let feat_s1 = self.mask_decoder.conv_s1.forward(levels[1].clone());
        Ok(ImageEmbeddings { image, features, feat_s0, feat_s1 })
    }

    /// The prompt encoder's sparse embeddings of `[B, N, 4]` boxes: `[B*N, 3, C]` host data.
    pub fn sparse_embeddings(&self, boxes: &[f32]) -> Result<Vec<f32>> {
        self.prompt_encoder.embed_boxes(boxes)
    }

    /// Masks for `n` boxes per image on precomputed embeddings. `boxes` is
    /// `[B, n, 4]` row-major (x1, y1, x2, y2 in input pixels, i.e. of the `S x S` model input).
    pub fn predict(&self, emb: &ImageEmbeddings, boxes: &[f32], n: usize) -> Result<Sam2Prediction> {
        let b = emb.batch();
        if n == 0 || boxes.len() != b * n * 4 {
            return Err(Error::Input(format!(
                "sam2: {} box coordinates for {b} image(s) x {n} box(es); expected {} (and at least one box)",
                boxes.len(),
                b * n * 4
            )));
        }
        let sparse = self.prompt_encoder.embed_boxes(boxes)?;
        let out = self.decode(&emb.image, emb, sparse, 3, n);
        let [_, _, mh, mw] = out.masks.dims();
        let m = self.mask_decoder.num_mask_tokens();
        Ok(Sam2Prediction {
            pred_masks: out.masks.reshape([b, n, 1, mh, mw]),
            iou_scores: out.iou_scores.reshape([b, n, 1]),
            object_score_logits: out.object_score_logits.reshape([b, n, 1]),
            all_masks: out.all_masks.reshape([b, n, m, mh, mw]),
            all_iou_scores: out.all_iou_scores.reshape([b, n, m]),
        })
    }

    /// The mask decoder on `image` `[B, h, w, C]` (the embeddings' `image`, or the video
    /// model's memory-conditioned features) with the high-resolution levels of `emb`
    /// and `sparse` prompt embeddings, `[B*n, tokens, C]` host data.
    pub(crate) fn decode(&self, image: &Tensor<4>, emb: &ImageEmbeddings, sparse: Vec<f32>, tokens: usize, n: usize) -> mask_decoder::DecoderOutput {
        let c = self.config.vision_config.fpn_hidden_size;
        let sparse = to_device(sparse, [image.dims()[0] * n, tokens, c], &self.device);
        self.mask_decoder.forward(image, &self.image_pe, sparse, &self.no_mask_embedding, &emb.feat_s0, &emb.feat_s1, n)
    }

    /// The whole model: `pixel_values` `[B, 3, S, S]` and `[B, n, 4]` boxes.
    pub fn forward(&self, pixel_values: Tensor<4>, boxes: &[f32], n: usize) -> Result<Sam2Prediction> {
        let emb = self.image_embeddings(pixel_values)?;
        self.predict(&emb, boxes, n)
    }
}

/// `[C, h, w]` row-major host data -> `[h*w, C]` (channels-last), for grids made channels-first.
pub fn chw_to_hwc(chw: &[f32], c: usize) -> Vec<f32> {
    let hw = chw.len() / c.max(1);
    let mut hwc = vec![0.0f32; chw.len()];
    for ch in 0..c {
        for p in 0..hw {
            hwc[p * c + ch] = chw[ch * hw + p];
        }
    }
    hwc
}

/// The accepted `pixel_values` shape for `config`: `[B >= 1, 3, S, S]`, `S` the prompt encoder's image size.
pub fn check_pixel_values(config: &Sam2Config, dims: &[usize]) -> std::result::Result<(), String> {
    let s = config.input_size();
    let c = config.vision_config.backbone_config.num_channels;
    match *dims {
        [b, ch, h, w] if b > 0 && ch == c && h == s && w == s => Ok(()),
        _ => Err(format!("[B>=1, {c}, {s}, {s}] (the config's prompt_encoder_config.image_size)")),
    }
}

/// Names and shapes of every tensor a checkpoint of `cfg` holds (hub names).
pub fn checkpoint_shapes(cfg: &Sam2Config) -> Vec<(String, Vec<usize>)> {
    let c = cfg.vision_config.fpn_hidden_size;
    let s = ShapeList::default();
    Hiera::shapes(&s.pp("vision_encoder.backbone"), &cfg.vision_config.backbone_config);
    Neck::shapes(&s.pp("vision_encoder.neck"), &cfg.vision_config);
    PromptEncoder::shapes(&s.pp("prompt_encoder"), &cfg.prompt_encoder_config);
    MaskDecoder::shapes(&s.pp("mask_decoder"), &cfg.mask_decoder_config);
    s.add("shared_image_embedding.positional_embedding", [2, c / 2]);
    s.add("no_memory_embedding", [1, 1, c]);
    s.into_vec()
}

/// A checkpoint of seeded random weights with the hub's names and shapes.
pub fn random_checkpoint(cfg: &Sam2Config, seed: u64) -> TensorFile {
    crate::checkpoint::random_file(&checkpoint_shapes(cfg), seed, 0.02)
}
