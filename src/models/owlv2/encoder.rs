//! The CLIP transformer encoder both towers share (`Owlv2Encoder` / `Owlv2EncoderLayer`).
//!
//! Pre-norm layers: `x + attn(ln1(x))`, then `x + mlp(ln2(x))`, multi-head
//! attention with q/k/v/out biases and scale `head_dim^-0.5`, a two-layer MLP.

use burn::tensor::Tensor;

use crate::checkpoint::{ShapeList, Weights};
use crate::error::Result;
use crate::nn::attention::{AttnMask, Operand, multi_head};
use crate::nn::{Activation, LayerNorm, Linear};

/// Tensor names inside one layer, under `{prefix}.layers.{i}` (identical on the hub and in memory).
pub const LAYER_KEYS: [&str; 8] = [
    "self_attn.q_proj",
    "self_attn.k_proj",
    "self_attn.v_proj",
    "self_attn.out_proj",
    "layer_norm1",
    "mlp.fc1",
    "mlp.fc2",
    "layer_norm2",
];

/// Widths of one encoder.
#[derive(Debug, Clone, Copy)]
pub struct EncoderDims {
    /// Token width.
    pub hidden: usize,
    /// MLP hidden width.
    pub intermediate: usize,
    /// Attention heads.
    pub heads: usize,
    /// Layers.
    pub layers: usize,
    /// LayerNorm epsilon.
    pub eps: f64,
    /// MLP activation.
    pub act: Activation,
}

/// One pre-norm encoder layer.
#[derive(Debug)]
struct Layer {
    layer_norm1: LayerNorm,
    /// q, k and v fused into one `[D, 3D]` matmul.
    qkv: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// A stack of encoder layers.
#[derive(Debug)]
pub struct Encoder {
    layers: Vec<Layer>,
    dims: EncoderDims,
}

impl Encoder {
    /// Loads `layers.{i}.*` of the scope `w` is in, for every layer.
    pub fn load(w: &Weights, dims: EncoderDims) -> Result<Self> {
        let d = dims.hidden;
        let layers = (0..dims.layers)
            .map(|i| {
                let p = w.pp("layers").pp(i);
                let [q, k, v, o, ln1, fc1, fc2, ln2] = LAYER_KEYS;
                Ok(Layer {
                    layer_norm1: LayerNorm::load(&p.pp(ln1), d, dims.eps)?,
                    qkv: Linear::load_fused(&p, &[q, k, v], d, d, true)?,
                    out_proj: Linear::load(&p.pp(o), d, d, true)?,
                    layer_norm2: LayerNorm::load(&p.pp(ln2), d, dims.eps)?,
                    fc1: Linear::load(&p.pp(fc1), d, dims.intermediate, true)?,
                    fc2: Linear::load(&p.pp(fc2), dims.intermediate, d, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Encoder { layers, dims })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, dims: EncoderDims) {
        let (d, m) = (dims.hidden, dims.intermediate);
        for i in 0..dims.layers {
            let p = s.pp("layers").pp(i);
            for key in LAYER_KEYS {
                let (weight, bias) = match key {
                    "layer_norm1" | "layer_norm2" => (vec![d], vec![d]),
                    "mlp.fc1" => (vec![m, d], vec![m]),
                    "mlp.fc2" => (vec![d, m], vec![d]),
                    _ => (vec![d, d], vec![d]),
                };
                let p = p.pp(key);
                p.add("weight", weight);
                p.add("bias", bias);
            }
        }
    }

    /// Runs all layers on `x` `[B, N, D]`; `mask` `[B, 1, N, N]` is true where a query may
    /// not see a key. As in transformers' default (sdpa) attention, a query that sees no key
    /// gets a zero attention output.
    pub fn forward(&self, x: Tensor<3>, mask: Option<&AttnMask>) -> Tensor<3> {
        self.layers.iter().fold(x, |x, layer| layer.forward(x, mask, self.dims))
    }
}

impl Layer {
    fn forward(&self, x: Tensor<3>, mask: Option<&AttnMask>, dims: EncoderDims) -> Tensor<3> {
        let d = x.dims()[2];
        let qkv = self.qkv.forward(self.layer_norm1.forward(x.clone()));
        let a = multi_head(Operand::at(&qkv, 0), Operand::at(&qkv, d), Operand::at(&qkv, 2 * d), dims.heads, d / dims.heads, mask);
        let x = self.out_proj.forward_add(a, x);
        let h = self.fc1.forward_act(self.layer_norm2.forward(x.clone()), dims.act);
        self.fc2.forward_add(h, x)
    }
}
