//! `Owlv2Config` with its text and vision sub-configs, as `config.json` spells them.

use std::path::Path;

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::nn::Activation;

fn d_vocab() -> usize { 49408 }
fn d_text_hidden() -> usize { 512 }
fn d_text_inter() -> usize { 2048 }
fn d_text_layers() -> usize { 12 }
fn d_text_heads() -> usize { 8 }
fn d_max_pos() -> usize { 16 }
fn d_act() -> String { "quick_gelu".into() }
fn d_eps() -> f64 { 1e-5 }
fn d_pad() -> Option<i64> { Some(0) }
fn d_bos() -> Option<i64> { Some(49406) }
fn d_eos() -> Option<serde_json::Value> { Some(serde_json::json!(49407)) }
fn d_vision_hidden() -> usize { 768 }
fn d_vision_inter() -> usize { 3072 }
fn d_vision_layers() -> usize { 12 }
fn d_vision_heads() -> usize { 12 }
fn d_channels() -> usize { 3 }
fn d_image() -> usize { 768 }
fn d_patch() -> usize { 16 }
fn d_projection() -> usize { 512 }
fn d_logit_scale() -> f64 { 2.6592 }
fn d_model_type() -> String { "owlv2".into() }

/// `Owlv2TextConfig` (defaults as transformers 5.27.1 has them).
#[derive(Debug, Clone, Deserialize)]
pub struct Owlv2TextConfig {
    /// Token vocabulary size (49408 for the CLIP BPE).
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    /// Token width.
    #[serde(default = "d_text_hidden")]
    pub hidden_size: usize,
    /// MLP hidden width.
    #[serde(default = "d_text_inter")]
    pub intermediate_size: usize,
    /// Number of encoder layers.
    #[serde(default = "d_text_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads.
    #[serde(default = "d_text_heads")]
    pub num_attention_heads: usize,
    /// Longest token sequence (the position table's length).
    #[serde(default = "d_max_pos")]
    pub max_position_embeddings: usize,
    /// MLP activation.
    #[serde(default = "d_act")]
    pub hidden_act: String,
    /// LayerNorm epsilon.
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// Padding token id (informational: the model pools at the argmax id, not at a named token).
    #[serde(default = "d_pad")]
    pub pad_token_id: Option<i64>,
    /// Start token id (informational).
    #[serde(default = "d_bos")]
    pub bos_token_id: Option<i64>,
    /// End token id(s) (informational).
    #[serde(default = "d_eos")]
    pub eos_token_id: Option<serde_json::Value>,
}

/// `Owlv2VisionConfig` (defaults as transformers 5.27.1 has them; the hub checkpoints set `image_size` 960).
#[derive(Debug, Clone, Deserialize)]
pub struct Owlv2VisionConfig {
    /// Token width.
    #[serde(default = "d_vision_hidden")]
    pub hidden_size: usize,
    /// MLP hidden width.
    #[serde(default = "d_vision_inter")]
    pub intermediate_size: usize,
    /// Number of encoder layers.
    #[serde(default = "d_vision_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads.
    #[serde(default = "d_vision_heads")]
    pub num_attention_heads: usize,
    /// Input channels.
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    /// Input side S: the model takes `S x S` images (no position interpolation).
    #[serde(default = "d_image")]
    pub image_size: usize,
    /// Patch side.
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    /// MLP activation.
    #[serde(default = "d_act")]
    pub hidden_act: String,
    /// LayerNorm epsilon (also of the detector's feature-map LayerNorm).
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
}

/// `Owlv2Config`: the `config.json` of `Owlv2ForObjectDetection`.
#[derive(Debug, Clone, Deserialize)]
pub struct Owlv2Config {
    /// Must be `owlv2`.
    #[serde(default = "d_model_type")]
    pub model_type: String,
    /// Text tower.
    #[serde(default = "Owlv2TextConfig::default_config")]
    pub text_config: Owlv2TextConfig,
    /// Vision tower.
    #[serde(default = "Owlv2VisionConfig::default_config")]
    pub vision_config: Owlv2VisionConfig,
    /// Width of the text (and image) projection.
    #[serde(default = "d_projection")]
    pub projection_dim: usize,
    /// Initial value of the CLIP logit scale (the tensor itself is loaded; unused by detection).
    #[serde(default = "d_logit_scale")]
    pub logit_scale_init_value: f64,
}

impl Owlv2TextConfig {
    fn default_config() -> Self {
        serde_json::from_value(serde_json::json!({})).expect("defaults")
    }
}

impl Owlv2VisionConfig {
    fn default_config() -> Self {
        serde_json::from_value(serde_json::json!({})).expect("defaults")
    }

    /// Patches per side.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Number of patches (= predicted boxes).
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }
}

impl Owlv2Config {
    /// `google/owlv2-base-patch16-ensemble`: ViT-B/16 at 960 (60 x 60 patches), text 512 wide, projection 512.
    pub fn base_patch16() -> Self {
        let mut c: Owlv2Config = serde_json::from_value(serde_json::json!({})).expect("defaults");
        c.vision_config.image_size = 960;
        c
    }

    /// Checks the values this implementation depends on; `path` names the config in errors.
    pub fn validate(&self, path: &Path) -> Result<()> {
        if self.model_type != "owlv2" {
            return Err(Error::config(path, "model_type", format!("expected \"owlv2\", found {:?}", self.model_type)));
        }
        let t = &self.text_config;
        let v = &self.vision_config;
        for (field, d, h) in [
            ("text_config.num_attention_heads", t.hidden_size, t.num_attention_heads),
            ("vision_config.num_attention_heads", v.hidden_size, v.num_attention_heads),
        ] {
            if d == 0 || h == 0 || d % h != 0 {
                return Err(Error::config(path, field, format!("hidden_size {d} must be a positive multiple of num_attention_heads {h}")));
            }
        }
        for (field, act) in [("text_config.hidden_act", &t.hidden_act), ("vision_config.hidden_act", &v.hidden_act)] {
            if Activation::from_name(act).is_none() {
                return Err(Error::config(path, field, format!("unsupported activation {act:?}")));
            }
        }
        if v.patch_size == 0 || v.image_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return Err(Error::config(
                path,
                "vision_config.image_size",
                format!("image_size {} must be a positive multiple of patch_size {}", v.image_size, v.patch_size),
            ));
        }
        if t.vocab_size == 0 || t.max_position_embeddings == 0 {
            return Err(Error::config(path, "text_config.vocab_size", "vocab_size and max_position_embeddings must be positive"));
        }
        // The class head compares projected text embeddings with image embeddings mapped to
        // text_config.hidden_size, so both widths must agree (they do in every released checkpoint).
        if self.projection_dim != t.hidden_size {
            return Err(Error::config(
                path,
                "projection_dim",
                format!("the class head needs projection_dim == text_config.hidden_size, found {} vs {}", self.projection_dim, t.hidden_size),
            ));
        }
        Ok(())
    }
}
