//! The CLIP vision tower (`Owlv2VisionTransformer`) and the detector's image
//! feature map (`Owlv2ForObjectDetection.image_embedder`).
//!
//! Patch embedding (a stride-`p` convolution without bias), a learned class
//! embedding in front, learned position embeddings for the configured size
//! (no interpolation: the input must be `image_size` square), `pre_layernorm`,
//! the encoder, `post_layernorm`. The feature map is then
//! `layer_norm(post_layernorm(h)[:, 1:] * post_layernorm(h)[:, :1])`.

use burn::tensor::Tensor;

use super::config::Owlv2VisionConfig;
use super::encoder::{Encoder, EncoderDims};
use crate::checkpoint::{ShapeList, Weights};
use crate::error::Result;
use crate::nn::{Activation, LayerNorm, Linear};

/// Vision-tower tensor names under `owlv2.vision_model` (hub = in-memory names).
/// `pre_layrnorm` (CLIP's spelling) is accepted for `pre_layernorm`.
pub const VISION_KEYS: [&str; 6] = [
    "embeddings.class_embedding",
    "embeddings.patch_embedding.weight",
    "embeddings.position_embedding.weight",
    "pre_layernorm",
    "encoder",
    "post_layernorm",
];

/// Prefix of the vision tower in `Owlv2ForObjectDetection` checkpoints.
pub const PREFIX: &str = "owlv2.vision_model";

pub(crate) fn dims(cfg: &Owlv2VisionConfig) -> EncoderDims {
    EncoderDims {
        hidden: cfg.hidden_size,
        intermediate: cfg.intermediate_size,
        heads: cfg.num_attention_heads,
        layers: cfg.num_hidden_layers,
        eps: cfg.layer_norm_eps,
        act: Activation::from_name(&cfg.hidden_act).expect("validated"),
    }
}

/// `Owlv2VisionTransformer` in eval mode.
#[derive(Debug)]
pub struct VisionTower {
    cfg: Owlv2VisionConfig,
    /// The patch convolution as a linear map over flattened `(c, ky, kx)` patches.
    patch_embed: Linear,
    /// `[1, 1, D]`.
    class_embedding: Tensor<3>,
    /// `[1, 1 + N, D]`.
    position_embedding: Tensor<3>,
    pre_layernorm: LayerNorm,
    encoder: Encoder,
    post_layernorm: LayerNorm,
}

impl VisionTower {
    /// Loads `owlv2.vision_model.*`.
    pub fn load(w: &Weights, cfg: &Owlv2VisionConfig) -> Result<Self> {
        let (d, c, p, n) = (cfg.hidden_size, cfg.num_channels, cfg.patch_size, cfg.num_patches());
        let [cls, patch, pos, pre, enc, post] = VISION_KEYS;
        let device = w.device().clone();
        let w = w.pp(PREFIX);
        let conv = w.host(patch, &[d, c, p, p])?;
        let patch_embed = Linear::from_pytorch(conv, None, c * p * p, d, &device);
        let class_embedding = w.tensor_as(cls, &[d], [1, 1, d])?;
        let position_embedding = w.tensor_as(pos, &[n + 1, d], [1, n + 1, d])?;
        let pre_key = if w.contains("pre_layrnorm.weight") { "pre_layrnorm" } else { pre };
        Ok(VisionTower {
            cfg: cfg.clone(),
            patch_embed,
            class_embedding,
            position_embedding,
            pre_layernorm: LayerNorm::load(&w.pp(pre_key), d, cfg.layer_norm_eps)?,
            encoder: Encoder::load(&w.pp(enc), dims(cfg))?,
            post_layernorm: LayerNorm::load(&w.pp(post), d, cfg.layer_norm_eps)?,
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &Owlv2VisionConfig) {
        let (d, c, p, n) = (cfg.hidden_size, cfg.num_channels, cfg.patch_size, cfg.num_patches());
        let s = s.pp(PREFIX);
        s.add("embeddings.class_embedding", [d]);
        s.add("embeddings.patch_embedding.weight", [d, c, p, p]);
        s.add("embeddings.position_embedding.weight", [n + 1, d]);
        for ln in ["pre_layernorm", "post_layernorm"] {
            s.norm(ln, d);
        }
        Encoder::shapes(&s.pp("encoder"), dims(cfg));
    }

    /// `last_hidden_state` `[B, 1 + N, D]` of `pixel_values` `[B, C, S, S]` (S = `image_size`, checked by the caller).
    pub fn forward(&self, pixel_values: Tensor<4>) -> Tensor<3> {
        let [b, c, h, w] = pixel_values.dims();
        let p = self.cfg.patch_size;
        let (gh, gw) = (h / p, w / p);
        let d = self.cfg.hidden_size;
        let patches = pixel_values.reshape([b, c, gh, p, gw, p]).permute([0, 2, 4, 1, 3, 5]).reshape([b, gh * gw, c * p * p]);
        let patches = self.patch_embed.forward(patches);
        let cls = self.class_embedding.clone().expand([b, 1, d]);
        let x = Tensor::cat(vec![cls, patches], 1) + self.position_embedding.clone();
        let x = self.pre_layernorm.forward(x);
        self.encoder.forward(x, None)
    }

    /// The detector's image features `[B, N, D]`: post-LayerNorm patch tokens times the
    /// post-LayerNorm class token, through the detector's `layer_norm`.
    pub fn feature_map(&self, pixel_values: Tensor<4>, layer_norm: &LayerNorm) -> Tensor<3> {
        let h = self.post_layernorm.forward(self.forward(pixel_values));
        let [b, n1, d] = h.dims();
        let cls = h.clone().narrow(1, 0, 1);
        let patches = h.narrow(1, 1, n1 - 1);
        layer_norm.forward(patches * cls.expand([b, n1 - 1, d]))
    }

    /// The config it was built from.
    pub fn config(&self) -> &Owlv2VisionConfig {
        &self.cfg
    }
}
