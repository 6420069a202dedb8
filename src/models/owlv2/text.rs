//! The CLIP text tower (`Owlv2TextTransformer`) with the text projection.
//!
//! Token + position embeddings, the encoder under a causal mask combined with
//! the attention (padding) mask, `final_layer_norm`, pooling at the position
//! of the *largest token id* of each row (transformers takes
//! `input_ids.argmax(-1)`, the first maximum: the end token, 49407, is the
//! vocabulary's last id), `text_projection`, and the L2 normalisation
//! `Owlv2Model` applies before the detector sees the embeddings.

use burn::tensor::{Device, Int, Tensor, TensorData};

use super::config::Owlv2TextConfig;
use super::encoder::{Encoder, EncoderDims};
use crate::checkpoint::{ShapeList, Weights, to_device};
use crate::error::{Error, Result};
use crate::nn::attention::AttnMask;
use crate::nn::{Activation, LayerNorm, Linear};

/// Text-tower tensor names under `owlv2.text_model` (hub = in-memory names), then the projection.
pub const TEXT_KEYS: [&str; 4] = [
    "embeddings.token_embedding.weight",
    "embeddings.position_embedding.weight",
    "encoder",
    "final_layer_norm",
];

/// Prefix of the text tower in `Owlv2ForObjectDetection` checkpoints.
pub const PREFIX: &str = "owlv2.text_model";

/// The text projection (no bias), `[projection_dim, hidden]`.
pub const PROJECTION_KEY: &str = "owlv2.text_projection.weight";

pub(crate) fn dims(cfg: &Owlv2TextConfig) -> EncoderDims {
    EncoderDims {
        hidden: cfg.hidden_size,
        intermediate: cfg.intermediate_size,
        heads: cfg.num_attention_heads,
        layers: cfg.num_hidden_layers,
        eps: cfg.layer_norm_eps,
        act: Activation::from_name(&cfg.hidden_act).expect("validated"),
    }
}

/// Tokenised text queries: `rows x len` ids and attention mask, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TextInput {
    /// Token ids.
    pub input_ids: Vec<i64>,
    /// 1 where a token is attended to, 0 for padding (any non-zero value counts as 1).
    pub attention_mask: Vec<i64>,
    /// Number of rows (queries).
    pub rows: usize,
    /// Tokens per row.
    pub len: usize,
}

/// Projected, L2-normalised text embeddings of some queries: compute once per
/// prompt, reuse for every frame ([`super::Owlv2ForObjectDetection::detect`]).
#[derive(Debug, Clone)]
pub struct TextEmbeds {
    /// `[rows, projection_dim]`, each row of unit length (`Owlv2Output.text_embeds`).
    pub embeds: Tensor<2>,
    /// Per row: whether it is a real query (`input_ids[row][0] > 0`); the others are
    /// padding and get the most negative logit.
    pub valid: Vec<bool>,
}

impl TextEmbeds {
    /// Number of queries.
    pub fn rows(&self) -> usize {
        self.valid.len()
    }

    /// The same queries repeated for `times` images (rows `[q0.., q0.., ...]`), as
    /// `forward` expects `B * Q` rows for `B` images.
    pub fn repeat(&self, times: usize) -> TextEmbeds {
        let embeds = Tensor::cat(vec![self.embeds.clone(); times], 0);
        let valid = (0..times).flat_map(|_| self.valid.iter().copied()).collect();
        TextEmbeds { embeds, valid }
    }
}

/// Checks a [`TextInput`]'s shape and ids against `cfg`: `Err` says what was expected and found
/// (the caller names the file and tensor).
pub fn check_input(cfg: &Owlv2TextConfig, text: &TextInput) -> std::result::Result<(), String> {
    let (n, l) = (text.rows, text.len);
    if n == 0 || l == 0 || l > cfg.max_position_embeddings {
        return Err(format!("[rows>=1, L] with 1 <= L <= {} (max_position_embeddings), found [{n}, {l}]", cfg.max_position_embeddings));
    }
    if text.input_ids.len() != n * l || text.attention_mask.len() != n * l {
        return Err(format!("{n} x {l} ids and mask values, found {} and {}", text.input_ids.len(), text.attention_mask.len()));
    }
    if let Some((i, id)) = text.input_ids.iter().enumerate().find(|(_, id)| **id < 0 || **id as usize >= cfg.vocab_size) {
        return Err(format!("token ids in [0, {}) (vocab_size), found {id} at row {}, position {}", cfg.vocab_size, i / l, i % l));
    }
    Ok(())
}

/// `Owlv2TextTransformer` + `text_projection` in eval mode.
#[derive(Debug)]
pub struct TextTower {
    cfg: Owlv2TextConfig,
    /// `[vocab, D]` on the host: rows are gathered there, then uploaded.
    token_embedding: Vec<f32>,
    /// `[max_positions, D]`.
    position_embedding: Tensor<2>,
    encoder: Encoder,
    final_layer_norm: LayerNorm,
    projection: Linear,
    device: Device,
}

impl TextTower {
    /// Loads `owlv2.text_model.*` and `owlv2.text_projection.weight`.
    pub fn load(w: &Weights, cfg: &Owlv2TextConfig, projection_dim: usize) -> Result<Self> {
        let d = cfg.hidden_size;
        let [tok, pos, enc, fln] = TEXT_KEYS;
        let t = w.pp(PREFIX);
        Ok(TextTower {
            cfg: cfg.clone(),
            token_embedding: t.host(tok, &[cfg.vocab_size, d])?,
            position_embedding: t.tensor(pos, [cfg.max_position_embeddings, d])?,
            encoder: Encoder::load(&t.pp(enc), dims(cfg))?,
            final_layer_norm: LayerNorm::load(&t.pp(fln), d, cfg.layer_norm_eps)?,
            projection: Linear::load(&w.pp(PROJECTION_KEY.trim_end_matches(".weight")), d, projection_dim, false)?,
            device: t.device().clone(),
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &Owlv2TextConfig, projection_dim: usize) {
        let d = cfg.hidden_size;
        let t = s.pp(PREFIX);
        t.add("embeddings.token_embedding.weight", [cfg.vocab_size, d]);
        t.add("embeddings.position_embedding.weight", [cfg.max_position_embeddings, d]);
        t.norm("final_layer_norm", d);
        s.add(PROJECTION_KEY, [projection_dim, d]);
        Encoder::shapes(&s.pp(PREFIX).pp("encoder"), dims(cfg));
    }

    /// Checks ids and shapes against the config (see [`check_input`]).
    pub fn check(&self, text: &TextInput) -> std::result::Result<(), String> {
        check_input(&self.cfg, text)
    }

    /// Projected, normalised embeddings of tokenised queries.
    pub fn encode(&self, text: &TextInput) -> Result<TextEmbeds> {
        self.check(text).map_err(|e| Error::Input(format!("owlv2 text queries: expected {e}")))?;
        let (n, l, d) = (text.rows, text.len, self.cfg.hidden_size);
        let mut emb = Vec::with_capacity(n * l * d);
        for &id in &text.input_ids {
            let id = id as usize;
            emb.extend_from_slice(&self.token_embedding[id * d..(id + 1) * d]);
        }
        let x = to_device(emb, [n, l, d], &self.device) + self.position_embedding.clone().narrow(0, 0, l).unsqueeze::<3>();
        // Causal mask combined with the padding mask: true where key j is hidden from query i.
        let mut hidden = Vec::with_capacity(n * l * l);
        for r in 0..n {
            let mask = &text.attention_mask[r * l..(r + 1) * l];
            for i in 0..l {
                hidden.extend((0..l).map(|j| !(j <= i && mask[j] != 0)));
            }
        }
        let hidden = AttnMask::new(hidden, [n, 1, l, l]);
        let h = self.encoder.forward(x, Some(&hidden));
        // Pool first (the LayerNorm acts per token, so normalising only the pooled rows is the same).
        let pooled_rows: Vec<i64> = (0..n)
            .map(|r| {
                let ids = &text.input_ids[r * l..(r + 1) * l];
                let mut best = 0;
                for (j, &id) in ids.iter().enumerate() {
                    if id > ids[best] {
                        best = j;
                    }
                }
                (r * l + best) as i64
            })
            .collect();
        let index = Tensor::<1, Int>::from_data(TensorData::new(pooled_rows, [n]), &self.device);
        let pooled = self.final_layer_norm.forward(h.reshape([n * l, d]).select(0, index));
        let embeds = self.projection.forward(pooled);
        let embeds = crate::nn::half::in_f32(embeds, |e| e.clone() / (e.clone() * e).sum_dim(1).sqrt());
        let valid = (0..n).map(|r| text.input_ids[r * l] > 0).collect();
        Ok(TextEmbeds { embeds, valid })
    }

    /// The config it was built from.
    pub fn config(&self) -> &Owlv2TextConfig {
        &self.cfg
    }
}
