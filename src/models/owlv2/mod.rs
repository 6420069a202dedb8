//! OWLv2 open-vocabulary detection (`Owlv2ForObjectDetection`), as transformers 5.27.1 computes it.
//!
//! - [`config`]: `config.json` (`Owlv2Config` and its text / vision sub-configs).
//! - [`encoder`]: the CLIP encoder both towers share.
//! - [`vision`]: the vision tower and the detector's image feature map.
//! - [`text`]: the text tower, projection and normalisation.
//! - [`heads`]: class, box and objectness heads, box bias.
//! - [`tokenizer`]: the CLIP BPE tokenizer, from the checkpoint's tokenizer files.
//! - [`processing`]: `Owlv2ImageProcessor` pre-processing and the detection post-processing.
//!
//! Text embeddings depend only on the prompt: [`Owlv2ForObjectDetection::encode_text`]
//! once, then [`Owlv2ForObjectDetection::detect`] per frame.
//!
//! Weight names: the tables next to each component ([`vision::VISION_KEYS`],
//! [`text::TEXT_KEYS`], [`encoder::LAYER_KEYS`], [`heads::HEAD_KEYS`]) and [`TOP_KEYS`]
//! here. `save_pretrained` in 5.27.1 writes the in-memory names, which are also the hub's.

pub mod config;
pub mod encoder;
pub mod heads;
pub mod processing;
pub mod text;
pub mod tokenizer;
pub mod vision;

use std::path::Path;

use burn::tensor::{Device, Tensor};

pub use config::{Owlv2Config, Owlv2TextConfig, Owlv2VisionConfig};
pub use text::{TextEmbeds, TextInput};
pub use tokenizer::ClipTokenizer;

use crate::checkpoint::{Checkpoint, ShapeList, TensorFile, Weights};
use crate::error::{Error, Result};
use crate::nn::LayerNorm;
use heads::{ClassHead, MlpHead};
use text::TextTower;
use vision::VisionTower;

/// Tensors outside the towers and heads: the detector's feature-map LayerNorm, and two tensors
/// of `Owlv2Model` that detection never uses (loaded so that a checkpoint is consumed whole).
pub const TOP_KEYS: [&str; 3] = ["layer_norm", "owlv2.visual_projection.weight", "owlv2.logit_scale"];

/// Buffers some checkpoints carry (older transformers saved them); recomputed here, so dropped.
const LEGACY_BUFFERS: &[&str] =
    &["owlv2.text_model.embeddings.position_ids", "owlv2.vision_model.embeddings.position_ids", "box_bias"];

/// Outputs of the detector (`Owlv2ObjectDetectionOutput`'s fields of the same names).
#[derive(Debug, Clone)]
pub struct Owlv2Output {
    /// `[B, P, Q]` class logits; padded queries hold `f32::MIN`.
    pub logits: Tensor<3>,
    /// `[B, P, 4]` boxes `(cx, cy, w, h)` in `[0, 1]` of the (padded, square) input.
    pub pred_boxes: Tensor<3>,
    /// `[B, P]` objectness logits.
    pub objectness_logits: Tensor<2>,
}

/// `Owlv2ForObjectDetection` in eval mode.
#[derive(Debug)]
pub struct Owlv2ForObjectDetection {
    /// The config it was built from.
    pub config: Owlv2Config,
    text: TextTower,
    vision: VisionTower,
    layer_norm: LayerNorm,
    class_head: ClassHead,
    box_head: MlpHead,
    objectness_head: MlpHead,
    /// `[1, P, 4]`.
    box_bias: Tensor<3>,
    device: Device,
}

/// Reads a checkpoint's weights, dropping [`LEGACY_BUFFERS`].
pub fn open_weights(ckpt: &Checkpoint, device: &Device) -> Result<Weights> {
    let mut file = TensorFile::open(&ckpt.weights_path)?;
    for key in LEGACY_BUFFERS {
        if file.contains(key) {
            file.take(key, &[])?;
        }
    }
    Ok(ckpt.weights_of(file, device))
}

impl Owlv2ForObjectDetection {
    /// Loads a checkpoint directory (`config.json` + `model.safetensors`).
    pub fn from_checkpoint(dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let ckpt = Checkpoint::open(dir)?;
        let config = ckpt.validated_config(Owlv2Config::validate)?;
        open_weights(&ckpt, device)?.build(|w| Self::load(w, config))
    }

    /// Loads from weights with hub key names; the caller checks that every tensor was used ([`Weights::build`] does).
    pub fn load(w: &Weights, config: Owlv2Config) -> Result<Self> {
        let dv = config.vision_config.hidden_size;
        let dt = config.text_config.hidden_size;
        let device = w.device().clone();
        let text = TextTower::load(w, &config.text_config, config.projection_dim)?;
        let vision = VisionTower::load(w, &config.vision_config)?;
        let [ln, visual_projection, logit_scale] = TOP_KEYS;
        let layer_norm = LayerNorm::load(&w.pp(ln), dv, config.vision_config.layer_norm_eps)?;
        w.host(visual_projection, &[config.projection_dim, dv])?;
        w.host(logit_scale, &[])?;
        let class_head = ClassHead::load(&w.pp("class_head"), dv, dt)?;
        let box_head = MlpHead::load(&w.pp("box_head"), dv, 4)?;
        let objectness_head = MlpHead::load(&w.pp("objectness_head"), dv, 1)?;
        let g = config.vision_config.grid();
        Ok(Owlv2ForObjectDetection {
            box_bias: heads::box_bias_tensor(g, g, &device),
            config,
            text,
            vision,
            layer_norm,
            class_head,
            box_head,
            objectness_head,
            device,
        })
    }

    /// A model with seeded random weights (shape tests and benchmarks; never for results).
    pub fn random(config: Owlv2Config, seed: u64, device: &Device) -> Result<Self> {
        Weights::new(random_checkpoint(&config, seed), device).build(|w| Self::load(w, config))
    }

    /// The device it runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Checks a `pixel_values` shape: `[B >= 1, C, S, S]` with S = `image_size`.
    pub fn check_pixels(&self, dims: &[usize]) -> std::result::Result<(), String> {
        let v = &self.config.vision_config;
        match *dims {
            [b, c, h, w] if b > 0 && c == v.num_channels && h == v.image_size && w == v.image_size => Ok(()),
            _ => Err(format!("[B>=1, {}, {s}, {s}] (vision_config.image_size)", v.num_channels, s = v.image_size)),
        }
    }

    /// Embeddings of tokenised queries (the text half of the forward pass).
    pub fn encode_text(&self, text: &TextInput) -> Result<TextEmbeds> {
        self.text.encode(text)
    }

    /// Image features `[B, P, Dv]` (the feature map, flattened) of `pixel_values` `[B, C, S, S]`.
    pub fn image_features(&self, pixel_values: Tensor<4>) -> Result<Tensor<3>> {
        let dims = pixel_values.dims();
        self.check_pixels(&dims).map_err(|e| Error::Input(format!("owlv2: pixel_values {dims:?}, expected {e}")))?;
        Ok(self.vision.feature_map(pixel_values, &self.layer_norm))
    }

    /// The heads on image features `[B, P, Dv]` with `B * Q` query rows (image `b` gets rows `b*Q..(b+1)*Q`).
    pub fn heads(&self, feats: Tensor<3>, queries: &TextEmbeds) -> Result<Owlv2Output> {
        let [b, p, _] = feats.dims();
        let n = queries.rows();
        if n == 0 || !n.is_multiple_of(b) {
            return Err(Error::Input(format!("owlv2: {n} text queries for {b} images; expected a positive multiple of {b}")));
        }
        let q = n / b;
        let d = queries.embeds.dims()[1];
        let qe = queries.embeds.clone().reshape([b, q, d]);
        let invalid = heads::invalid_mask(&queries.valid, b, q, &self.device);
        let logits = self.class_head.forward(feats.clone(), qe, invalid);
        let objectness_logits = self.objectness_head.forward(feats.clone()).reshape([b, p]);
        let pred_boxes = heads::boxes(&self.box_head, feats, &self.box_bias);
        Ok(Owlv2Output { logits, pred_boxes, objectness_logits })
    }

    /// Detection on new frames with text embeddings computed before.
    pub fn detect(&self, pixel_values: Tensor<4>, queries: &TextEmbeds) -> Result<Owlv2Output> {
        let feats = self.image_features(pixel_values)?;
        self.heads(feats, queries)
    }

    /// The whole forward pass, as `Owlv2ForObjectDetection.forward(input_ids, pixel_values, attention_mask)`.
    pub fn forward(&self, pixel_values: Tensor<4>, text: &TextInput) -> Result<Owlv2Output> {
        let queries = self.encode_text(text)?;
        self.detect(pixel_values, &queries)
    }
}

/// A checkpoint of seeded random weights with the hub's names and shapes.
pub fn random_checkpoint(cfg: &Owlv2Config, seed: u64) -> TensorFile {
    let dv = cfg.vision_config.hidden_size;
    let dt = cfg.text_config.hidden_size;
    let s = ShapeList::default();
    TextTower::shapes(&s, &cfg.text_config, cfg.projection_dim);
    VisionTower::shapes(&s, &cfg.vision_config);
    s.norm("layer_norm", dv);
    s.add("owlv2.visual_projection.weight", [cfg.projection_dim, dv]);
    s.add("owlv2.logit_scale", Vec::new());
    for (head, layers) in heads::HEAD_KEYS {
        for layer in *layers {
            let out = match (*head, *layer) {
                ("class_head", "dense0") => dt,
                ("class_head", _) => 1,
                ("box_head", "dense2") => 4,
                ("objectness_head", "dense2") => 1,
                _ => dv,
            };
            s.pp(head).linear(layer, dv, out);
        }
    }
    crate::checkpoint::random_file(&s.into_vec(), seed, 0.02)
}
