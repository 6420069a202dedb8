//! The mask decoder's two-way transformer (`Sam2TwoWayTransformer`), its attention
//! (`Sam2Attention`, with the inner width downsampled) and `Sam2FeedForward`, the
//! MLP that the trunk, the two-way blocks and the decoder heads share.
//!
//! Weight names under `{prefix}` (hub = in-memory names):
//!
//! | module | tensors |
//! |---|---|
//! | `Sam2FeedForward` | `proj_in`, `layers.{i}` (`num_layers - 2` of them), `proj_out` |
//! | `Sam2Attention` | `q_proj`, `k_proj`, `v_proj`, `o_proj` |
//! | block `layers.{i}` | `self_attn`, `layer_norm1`, `cross_attn_token_to_image`, `layer_norm2`, `mlp`, `layer_norm3`, `layer_norm4`, `cross_attn_image_to_token` |
//! | transformer | `layers.{i}`, `final_attn_token_to_image`, `layer_norm_final_attn` |

use burn::tensor::Tensor;
use burn::tensor::activation;

use crate::checkpoint::{ShapeList, Weights};
use crate::error::Result;
use crate::nn::attention::{Operand, multi_head};
use crate::nn::{Activation, LayerNorm, Linear};

use super::config::MaskDecoderConfig;

/// `Sam2FeedForward`: `proj_in`, `num_layers - 2` hidden layers, `proj_out`, the
/// activation after every layer but the last, optionally a sigmoid at the end.
#[derive(Debug)]
pub struct FeedForward {
    proj_in: Linear,
    layers: Vec<Linear>,
    proj_out: Linear,
    act: Activation,
    sigmoid_output: bool,
}

impl FeedForward {
    /// Loads `proj_in`, `layers.{i}` and `proj_out` of the scope `w` is in.
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        w: &Weights,
        d_in: usize,
        hidden: usize,
        d_out: usize,
        num_layers: usize,
        act: Activation,
        sigmoid_output: bool,
    ) -> Result<Self> {
        let proj_in = Linear::load(&w.pp("proj_in"), d_in, hidden, true)?;
        let layers = (0..num_layers.saturating_sub(2))
            .map(|i| Linear::load(&w.pp("layers").pp(i), hidden, hidden, true))
            .collect::<Result<Vec<_>>>()?;
        let proj_out = Linear::load(&w.pp("proj_out"), hidden, d_out, true)?;
        Ok(FeedForward { proj_in, layers, proj_out, act, sigmoid_output })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, d_in: usize, hidden: usize, d_out: usize, num_layers: usize) {
        s.linear("proj_in", d_in, hidden);
        for i in 0..num_layers.saturating_sub(2) {
            s.pp("layers").linear(i, hidden, hidden);
        }
        s.linear("proj_out", hidden, d_out);
    }

    /// `[..., d_in] -> [..., d_out]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let h = self.proj_out.forward(self.hidden(x));
        if self.sigmoid_output { activation::sigmoid(h) } else { h }
    }

    /// `residual + forward(x)` (the add fused into the last layer; no sigmoid output).
    pub fn forward_add<const D: usize>(&self, x: Tensor<D>, residual: Tensor<D>) -> Tensor<D> {
        assert!(!self.sigmoid_output, "FeedForward::forward_add on a sigmoid-output MLP");
        self.proj_out.forward_add(self.hidden(x), residual)
    }

    /// Every layer but the last, each with its activation.
    fn hidden<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let mut h = self.proj_in.forward_act(x, self.act);
        for l in &self.layers {
            h = l.forward_act(h, self.act);
        }
        h
    }
}

/// `Sam2Attention`: q/k/v projected to `hidden / downsample_rate`, multi-head
/// attention (scale `head_dim^-0.5`), projected back.
#[derive(Debug)]
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl Attention {
    fn load(w: &Weights, hidden: usize, internal: usize, heads: usize) -> Result<Self> {
        Ok(Attention {
            q: Linear::load(&w.pp("q_proj"), hidden, internal, true)?,
            k: Linear::load(&w.pp("k_proj"), hidden, internal, true)?,
            v: Linear::load(&w.pp("v_proj"), hidden, internal, true)?,
            o: Linear::load(&w.pp("o_proj"), internal, hidden, true)?,
            heads,
        })
    }

    fn shapes(s: &ShapeList, hidden: usize, internal: usize) {
        for n in ["q_proj", "k_proj", "v_proj"] {
            s.linear(n, hidden, internal);
        }
        s.linear("o_proj", internal, hidden);
    }

    /// `query` `[B, Tq, C]`, `key`/`value` `[B, Tk, C]` -> `[B, Tq, C]`.
    fn forward(&self, query: Tensor<3>, key: Tensor<3>, value: Tensor<3>) -> Tensor<3> {
        self.o.forward(self.heads_out(query, key, value))
    }

    /// `residual + forward(query, key, value)`, the add fused into the output projection.
    fn forward_add(&self, query: Tensor<3>, key: Tensor<3>, value: Tensor<3>, residual: Tensor<3>) -> Tensor<3> {
        self.o.forward_add(self.heads_out(query, key, value), residual)
    }

    /// The attention output before `o_proj`, `[B, Tq, internal]`.
    fn heads_out(&self, query: Tensor<3>, key: Tensor<3>, value: Tensor<3>) -> Tensor<3> {
        let hd = self.q.d_out() / self.heads;
        let (q, k, v) = (self.q.forward(query), self.k.forward(key), self.v.forward(value));
        multi_head(Operand::whole(q), Operand::whole(k), Operand::whole(v), self.heads, hd, None)
    }
}

/// `Sam2TwoWayAttentionBlock`.
#[derive(Debug)]
struct TwoWayBlock {
    self_attn: Attention,
    layer_norm1: LayerNorm,
    cross_attn_token_to_image: Attention,
    layer_norm2: LayerNorm,
    mlp: FeedForward,
    layer_norm3: LayerNorm,
    layer_norm4: LayerNorm,
    cross_attn_image_to_token: Attention,
    skip_first_layer_pe: bool,
}

/// `nn.LayerNorm`'s default epsilon, which the two-way transformer's norms keep.
const TORCH_LN_EPS: f64 = 1e-5;

impl TwoWayBlock {
    fn load(w: &Weights, cfg: &MaskDecoderConfig, skip_first_layer_pe: bool) -> Result<Self> {
        let c = cfg.hidden_size;
        let internal = c / cfg.attention_downsample_rate;
        let heads = cfg.num_attention_heads;
        let ln = |w: &Weights, n: &str| LayerNorm::load(&w.pp(n), c, TORCH_LN_EPS);
        Ok(TwoWayBlock {
            self_attn: Attention::load(&w.pp("self_attn"), c, c, heads)?,
            layer_norm1: ln(w, "layer_norm1")?,
            cross_attn_token_to_image: Attention::load(&w.pp("cross_attn_token_to_image"), c, internal, heads)?,
            layer_norm2: ln(w, "layer_norm2")?,
            // As transformers builds it: the MLP depth is the number of two-way blocks.
            mlp: FeedForward::load(&w.pp("mlp"), c, cfg.mlp_dim, c, cfg.num_hidden_layers, Activation::Relu, false)?,
            layer_norm3: ln(w, "layer_norm3")?,
            layer_norm4: ln(w, "layer_norm4")?,
            cross_attn_image_to_token: Attention::load(&w.pp("cross_attn_image_to_token"), c, internal, heads)?,
            skip_first_layer_pe,
        })
    }

    fn shapes(s: &ShapeList, cfg: &MaskDecoderConfig) {
        let c = cfg.hidden_size;
        let internal = c / cfg.attention_downsample_rate;
        Attention::shapes(&s.pp("self_attn"), c, c);
        Attention::shapes(&s.pp("cross_attn_token_to_image"), c, internal);
        Attention::shapes(&s.pp("cross_attn_image_to_token"), c, internal);
        FeedForward::shapes(&s.pp("mlp"), c, cfg.mlp_dim, c, cfg.num_hidden_layers);
        for n in ["layer_norm1", "layer_norm2", "layer_norm3", "layer_norm4"] {
            s.norm(n, c);
        }
    }

    fn forward(&self, queries: Tensor<3>, keys: Tensor<3>, query_pe: &Tensor<3>, key_pe: &Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let queries = if self.skip_first_layer_pe {
            // No residual here: the first block replaces the tokens by their self-attention.
            self.self_attn.forward(queries.clone(), queries.clone(), queries)
        } else {
            let q = queries.clone() + query_pe.clone();
            self.self_attn.forward_add(q.clone(), q, queries.clone(), queries)
        };
        let queries = self.layer_norm1.forward(queries);

        let q = queries.clone() + query_pe.clone();
        let k = keys.clone() + key_pe.clone();
        let queries = self.layer_norm2.forward(self.cross_attn_token_to_image.forward_add(q, k, keys.clone(), queries));

        let queries = self.layer_norm3.forward(self.mlp.forward_add(queries.clone(), queries));

        let q = queries.clone() + query_pe.clone();
        let k = keys.clone() + key_pe.clone();
        let keys = self.layer_norm4.forward(self.cross_attn_image_to_token.forward_add(k, q, queries.clone(), keys));
        (queries, keys)
    }
}

/// `Sam2TwoWayTransformer`: tokens and image features attend to each other.
#[derive(Debug)]
pub struct TwoWayTransformer {
    layers: Vec<TwoWayBlock>,
    final_attn_token_to_image: Attention,
    layer_norm_final_attn: LayerNorm,
}

impl TwoWayTransformer {
    /// Loads `layers.{i}`, `final_attn_token_to_image` and `layer_norm_final_attn` of the scope `w` is in.
    pub fn load(w: &Weights, cfg: &MaskDecoderConfig) -> Result<Self> {
        let c = cfg.hidden_size;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| TwoWayBlock::load(&w.pp("layers").pp(i), cfg, i == 0))
            .collect::<Result<Vec<_>>>()?;
        Ok(TwoWayTransformer {
            layers,
            final_attn_token_to_image: Attention::load(
                &w.pp("final_attn_token_to_image"),
                c,
                c / cfg.attention_downsample_rate,
                cfg.num_attention_heads,
            )?,
            layer_norm_final_attn: LayerNorm::load(&w.pp("layer_norm_final_attn"), c, TORCH_LN_EPS)?,
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &MaskDecoderConfig) {
        let c = cfg.hidden_size;
        for i in 0..cfg.num_hidden_layers {
            TwoWayBlock::shapes(&s.pp("layers").pp(i), cfg);
        }
        Attention::shapes(&s.pp("final_attn_token_to_image"), c, c / cfg.attention_downsample_rate);
        s.norm("layer_norm_final_attn", c);
    }

    /// `tokens` `[B, T, C]` (also their positional embedding), `image` and
    /// `image_pe` `[B, HW, C]` -> updated `(tokens, image)`.
    pub fn forward(&self, tokens: Tensor<3>, image: Tensor<3>, image_pe: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let mut queries = tokens.clone();
        let mut keys = image;
        for layer in &self.layers {
            (queries, keys) = layer.forward(queries, keys, &tokens, &image_pe);
        }
        let q = queries.clone() + tokens;
        let k = keys.clone() + image_pe;
        let queries = self.final_attn_token_to_image.forward_add(q, k, keys.clone(), queries);
        (self.layer_norm_final_attn.forward(queries), keys)
    }
}
