//! Prompt encoder (`Sam2PromptEncoder`) for box prompts, and the random-Fourier
//! positional embedding (`Sam2PositionalEmbedding`) it shares in kind with the
//! model's image-wide positional grid.
//!
//! Everything here is a handful of vectors, so it runs on the host in f32 with
//! transformers' order of operations, and the results go to the device once.
//!
//! Weight names under `prompt_encoder` (hub = in-memory names):
//!
//! | tensor | shape | use |
//! |---|---|---|
//! | `shared_embedding.positional_embedding` | `[2, C/2]` | random-Fourier matrix for prompt coordinates |
//! | `point_embed.weight` | `[P, C]` | rows 2, 3 added to the box corners |
//! | `not_a_point_embed.weight` | `[1, C]` | the padding point after the corners |
//! | `no_mask_embed.weight` | `[1, C]` | dense embedding when no mask is given |
//! | `mask_embed.*` | | mask prompts (loaded, not used by box prompting) |
//!
//! and `shared_image_embedding.positional_embedding` `[2, C/2]` at the top level
//! for the image-wide grid.

use crate::checkpoint::{ShapeList, Weights};
use crate::error::{Error, Result};

use super::config::PromptEncoderConfig;

/// `Sam2PositionalEmbedding`: `[sin(2 pi (2c - 1) P), cos(...)]` of coordinates in `[0, 1]^2`.
#[derive(Debug, Clone)]
pub struct RandomFourier {
    /// `[2, C/2]`, row-major.
    matrix: Vec<f32>,
    half: usize,
}

impl RandomFourier {
    /// Loads `key` `[2, C/2]` (inside the scope `w` is in).
    pub fn load(w: &Weights, key: &str, hidden: usize) -> Result<Self> {
        Ok(RandomFourier { matrix: w.host(key, &[2, hidden / 2])?, half: hidden / 2 })
    }

    /// Embedding width `C`.
    pub fn width(&self) -> usize {
        2 * self.half
    }

    /// Appends the `C` values of the normalised point `(x, y)` to `out`.
    pub fn encode_into(&self, x: f32, y: f32, out: &mut Vec<f32>) {
        let (cx, cy) = (2.0 * x - 1.0, 2.0 * y - 1.0);
        // `2 * np.pi` is applied to the f32 product as an f32 scalar.
        let two_pi = std::f32::consts::TAU;
        let arg = |j: usize| two_pi * (cx * self.matrix[j] + cy * self.matrix[self.half + j]);
        out.extend((0..self.half).map(|j| arg(j).sin()));
        out.extend((0..self.half).map(|j| arg(j).cos()));
    }

    /// `Sam2Model.get_image_wide_positional_embeddings`: the embedding of every
    /// cell centre of an `h x w` grid, `[C, h, w]` row-major.
    pub fn grid(&self, h: usize, w: usize) -> Vec<f32> {
        let c = self.width();
        let mut hwc = Vec::with_capacity(h * w * c);
        for i in 0..h {
            for j in 0..w {
                // cumsum of ones minus 0.5, divided by the size: exact in f32.
                self.encode_into((j as f32 + 1.0 - 0.5) / w as f32, (i as f32 + 1.0 - 0.5) / h as f32, &mut hwc);
            }
        }
        let mut chw = vec![0.0f32; c * h * w];
        for p in 0..h * w {
            for ch in 0..c {
                chw[ch * h * w + p] = hwc[p * c + ch];
            }
        }
        chw
    }
}

/// Mask-prompt embedding tensors (`Sam2MaskEmbedding`): `(name, shape)` under `prompt_encoder.mask_embed`.
fn mask_embed_shapes(cfg: &PromptEncoderConfig) -> [(&'static str, Vec<usize>); 10] {
    let m = cfg.mask_input_channels;
    let q = m / 4;
    let c = cfg.hidden_size;
    [
        ("conv1.weight", vec![q, 1, 2, 2]),
        ("conv1.bias", vec![q]),
        ("conv2.weight", vec![m, q, 2, 2]),
        ("conv2.bias", vec![m]),
        ("conv3.weight", vec![c, m, 1, 1]),
        ("conv3.bias", vec![c]),
        ("layer_norm1.weight", vec![q]),
        ("layer_norm1.bias", vec![q]),
        ("layer_norm2.weight", vec![4 * q]),
        ("layer_norm2.bias", vec![4 * q]),
    ]
}

/// `Sam2PromptEncoder` for boxes (no point or mask prompts).
#[derive(Debug, Clone)]
pub struct PromptEncoder {
    shared_embedding: RandomFourier,
    /// `[P, C]`.
    point_embed: Vec<f32>,
    not_a_point: Vec<f32>,
    no_mask: Vec<f32>,
    input_size: f32,
    hidden: usize,
}

impl PromptEncoder {
    /// Loads the scope `w` is in (the mask embedding is read and dropped: box prompts never use it).
    pub fn load(w: &Weights, cfg: &PromptEncoderConfig) -> Result<Self> {
        let c = cfg.hidden_size;
        for (name, shape) in mask_embed_shapes(cfg) {
            w.pp("mask_embed").host(name, &shape)?;
        }
        Ok(PromptEncoder {
            shared_embedding: RandomFourier::load(w, "shared_embedding.positional_embedding", c)?,
            point_embed: w.host("point_embed.weight", &[cfg.num_point_embeddings, c])?,
            not_a_point: w.host("not_a_point_embed.weight", &[1, c])?,
            no_mask: w.host("no_mask_embed.weight", &[1, c])?,
            input_size: cfg.image_size.hw().0 as f32,
            hidden: c,
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &PromptEncoderConfig) {
        let c = cfg.hidden_size;
        for (name, shape) in mask_embed_shapes(cfg) {
            s.pp("mask_embed").add(name, shape);
        }
        s.add("shared_embedding.positional_embedding", [2, c / 2]);
        s.add("point_embed.weight", [cfg.num_point_embeddings, c]);
        s.add("not_a_point_embed.weight", [1, c]);
        s.add("no_mask_embed.weight", [1, c]);
    }

    /// The sparse embeddings of no prompt at all, `[2, C]`: the video model's
    /// tracked frames pass one padding point and `_embed_points` pads another,
    /// both `not_a_point_embed`.
    pub fn embed_nothing(&self) -> Vec<f32> {
        [self.not_a_point.as_slice(), self.not_a_point.as_slice()].concat()
    }

    /// `no_mask_embed`, the dense embedding added to every image-embedding cell, `[C]`.
    pub fn no_mask_embedding(&self) -> &[f32] {
        &self.no_mask
    }

    /// `_embed_boxes`: boxes `[n, 4]` (x1, y1, x2, y2 in input pixels) -> sparse
    /// embeddings `[n, 3, C]` row-major: the corners (+0.5, normalised by the
    /// input size, Fourier-encoded, plus `point_embed[2]` / `[3]`), then `not_a_point`.
    pub fn embed_boxes(&self, boxes: &[f32]) -> Result<Vec<f32>> {
        let c = self.hidden;
        if !boxes.len().is_multiple_of(4) {
            return Err(Error::Input(format!("sam2: {} box coordinates is not a multiple of 4", boxes.len())));
        }
        if let Some(v) = boxes.iter().find(|v| !v.is_finite()) {
            return Err(Error::Input(format!("sam2: box coordinate {v} is not finite")));
        }
        let mut out = Vec::with_capacity(boxes.len() / 4 * 3 * c);
        for b in boxes.chunks_exact(4) {
            for (corner, (x, y)) in [(b[0], b[1]), (b[2], b[3])].into_iter().enumerate() {
                let start = out.len();
                self.shared_embedding.encode_into((x + 0.5) / self.input_size, (y + 0.5) / self.input_size, &mut out);
                let row = &self.point_embed[(2 + corner) * c..][..c];
                for (o, p) in out[start..].iter_mut().zip(row) {
                    *o += p;
                }
            }
            out.extend_from_slice(&self.not_a_point);
        }
        Ok(out)
    }
}
