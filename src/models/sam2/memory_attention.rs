//! The video model's memory attention (`Sam2VideoMemoryAttention`): the current
//! frame's lowest-level features attend to themselves and then to the memory
//! bank (past frames' memories and object pointers), with 2-D axial rotary
//! position encoding on queries and on the spatial memory keys.
//!
//! Weight names under `memory_attention` (hub = in-memory names; `C` the
//! attention width, `I = C / downsample_rate`, `K = 64` the memory width, which
//! transformers hard-codes for the cross-attention's keys and values):
//!
//! | tensor | shape |
//! |---|---|
//! | `layers.{i}.self_attn.{q,k,v}_proj` | Linear `C -> I` |
//! | `layers.{i}.self_attn.o_proj` | Linear `I -> C` |
//! | `layers.{i}.cross_attn_image.q_proj` | Linear `C -> I` |
//! | `layers.{i}.cross_attn_image.{k,v}_proj` | Linear `K -> I` |
//! | `layers.{i}.cross_attn_image.o_proj` | Linear `I -> C` |
//! | `layers.{i}.linear1` / `linear2` | Linear `C -> F` / `F -> C` |
//! | `layers.{i}.layer_norm{1,2,3}` | `[C]` (eps 1e-5) |
//! | `layer_norm` | `[C]` (eps 1e-5) |

use burn::tensor::{Device, Tensor};

use crate::checkpoint::{ShapeList, Weights, to_device};
use crate::error::{Error, Result};
use crate::nn::attention::{Operand, multi_head, multi_head_shared_values};
use crate::nn::{Activation, LayerNorm, Linear};

use super::config::VideoConfig;

/// transformers builds the cross-attention's key/value projections with `kv_in_dim=64`.
pub const MEMORY_KV_DIM: usize = 64;

/// Rotary tables for `n` tokens, `[1, n, I]` each (the same for every head):
/// `x rot = x * cos + swap_pairs(x) * sin_signed`, with `sin_signed` negative on
/// the even element of each pair (transformers' `rotate_pairwise`).
#[derive(Debug, Clone)]
pub struct Rope {
    cos: Tensor<3>,
    sin_signed: Tensor<3>,
}

impl Rope {
    /// Host tables `[n, head_dim]`: token `t` of the `w x h` grid (row-major; `x = t % w`,
    /// `y = t / w`), the first `head_dim / 4` frequency pairs on `x`, the rest on `y`.
    fn grid_tables(w: usize, h: usize, head_dim: usize, theta: f64) -> (Vec<f32>, Vec<f32>) {
        let quarter = head_dim / 4;
        let spatial = (head_dim / 2) as f32;
        let inv_freq: Vec<f32> = (0..quarter).map(|f| 1.0 / (theta as f32).powf((2 * f) as f32 / spatial)).collect();
        let n = w * h;
        let (mut cos, mut sin) = (vec![0.0f32; n * head_dim], vec![0.0f32; n * head_dim]);
        for t in 0..n {
            let pos = [(t % w) as f32, (t / w) as f32];
            for j in 0..head_dim {
                let a = j / 2;
                let angle = pos[a / quarter] * inv_freq[a % quarter];
                cos[t * head_dim + j] = angle.cos();
                let s = angle.sin();
                sin[t * head_dim + j] = if j % 2 == 0 { -s } else { s };
            }
        }
        (cos, sin)
    }

    /// Tables for `repeat` copies of the grid followed by `identity` tokens that
    /// are not rotated (the object pointers), tiled over `heads`.
    fn new(grid: &(Vec<f32>, Vec<f32>), head_dim: usize, heads: usize, repeat: usize, identity: usize, device: &Device) -> Self {
        let n_grid = grid.0.len() / head_dim;
        let n = repeat * n_grid + identity;
        let width = heads * head_dim;
        let (mut cos, mut sin) = (Vec::with_capacity(n * width), Vec::with_capacity(n * width));
        for _ in 0..repeat {
            for t in 0..n_grid {
                for _ in 0..heads {
                    cos.extend_from_slice(&grid.0[t * head_dim..][..head_dim]);
                    sin.extend_from_slice(&grid.1[t * head_dim..][..head_dim]);
                }
            }
        }
        cos.resize(n * width, 1.0);
        sin.resize(n * width, 0.0);
        Rope { cos: to_device(cos, [1, n, width], device), sin_signed: to_device(sin, [1, n, width], device) }
    }

    /// `apply_rotary_pos_emb_2d` on `[1, n, I]`.
    fn apply(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, n, width] = x.dims();
        let swapped = x.clone().reshape([b, n, width / 2, 2]).flip([3]).reshape([b, n, width]);
        x * self.cos.clone() + swapped * self.sin_signed.clone()
    }
}

/// `Sam2VideoRoPEAttention`.
#[derive(Debug)]
struct RopeAttention {
    q_proj: Linear,
    k_proj: Linear,
    values: Values,
    heads: usize,
    head_dim: usize,
}

/// How the values reach the output.
#[derive(Debug)]
// One per attention layer: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Values {
    /// `o_proj(attention(q, k, v_proj(value)))`, as transformers computes it.
    Projected { v_proj: Linear, o_proj: Linear },
    /// `vo_proj(attention(q, k, value))`: the value projection moved past the softmax (its
    /// rows sum to 1) and folded into `o_proj`, where the values' input is narrower than the
    /// heads (`heads * kv_in < I`). For the cross-attention to the 64-wide memory under one
    /// 256-wide head, the product of the weights with the values then runs 64 wide instead of
    /// 256, and no `[N, I]` value tensor is made for the bank's tens of thousands of tokens.
    Folded(Linear),
}

impl RopeAttention {
    fn load(w: &Weights, cfg: &VideoConfig, kv_in: usize) -> Result<Self> {
        let c = cfg.memory_attention_hidden_size;
        let inner = c / cfg.memory_attention_downsample_rate;
        let heads = cfg.memory_attention_num_attention_heads;
        let head_dim = cfg.memory_head_dim();
        let values = if heads * kv_in < inner {
            let (v, o) = (w.pp("v_proj"), w.pp("o_proj"));
            let (v_w, v_b) = (v.host("weight", &[inner, kv_in])?, v.host("bias", &[inner])?);
            let (o_w, o_b) = (o.host("weight", &[c, inner])?, o.host("bias", &[c])?);
            let (weight, bias) = fold_value_projection(&v_w, &v_b, &o_w, &o_b, heads, kv_in);
            Values::Folded(Linear::from_pytorch(weight, Some(bias), heads * kv_in, c, w.options()))
        } else {
            Values::Projected { v_proj: Linear::load(&w.pp("v_proj"), kv_in, inner, true)?, o_proj: Linear::load(&w.pp("o_proj"), inner, c, true)? }
        };
        Ok(RopeAttention { q_proj: Linear::load(&w.pp("q_proj"), c, inner, true)?, k_proj: Linear::load(&w.pp("k_proj"), kv_in, inner, true)?, values, heads, head_dim })
    }

    fn shapes(s: &ShapeList, cfg: &VideoConfig, kv_in: usize) {
        let c = cfg.memory_attention_hidden_size;
        let inner = c / cfg.memory_attention_downsample_rate;
        s.linear("q_proj", c, inner);
        s.linear("k_proj", kv_in, inner);
        s.linear("v_proj", kv_in, inner);
        s.linear("o_proj", inner, c);
    }

    /// `residual + o_proj(attention(rope(q), rope(k), v_proj(value)))`.
    fn forward_add(&self, query: Tensor<3>, key: Tensor<3>, value: Tensor<3>, rope_q: &Rope, rope_k: &Rope, residual: Tensor<3>) -> Tensor<3> {
        let q = Operand::whole(rope_q.apply(self.q_proj.forward(query)));
        let k = Operand::whole(rope_k.apply(self.k_proj.forward(key)));
        match &self.values {
            Values::Projected { v_proj, o_proj } => {
                let v = Operand::whole(v_proj.forward(value));
                o_proj.forward_add(multi_head(q, k, v, self.heads, self.head_dim, None), residual)
            }
            Values::Folded(vo_proj) => vo_proj.forward_add(multi_head_shared_values(q, k, &value, self.heads, self.head_dim), residual),
        }
    }
}

/// The one linear map `a -> o_proj(v_proj_h(a_h) per head h)` on `[.., heads * kv_in]`
/// (head `h`'s attention-weighted inputs `a_h` side by side), PyTorch layout, summed in f64:
/// weight `W_o[:, head h] W_v[head h]`, bias `W_o b_v + b_o`.
fn fold_value_projection(v_w: &[f32], v_b: &[f32], o_w: &[f32], o_b: &[f32], heads: usize, kv_in: usize) -> (Vec<f32>, Vec<f32>) {
    let inner = v_b.len();
    let hd = inner / heads;
    let mut weight = vec![0.0f32; o_b.len() * heads * kv_in];
    let mut bias = vec![0.0f32; o_b.len()];
    for (c, (row, o_row)) in weight.chunks_exact_mut(heads * kv_in).zip(o_w.chunks_exact(inner)).enumerate() {
        for h in 0..heads {
            for j in 0..kv_in {
                row[h * kv_in + j] = (0..hd).map(|d| o_row[h * hd + d] as f64 * v_w[(h * hd + d) * kv_in + j] as f64).sum::<f64>() as f32;
            }
        }
        bias[c] = (o_b[c] as f64 + o_row.iter().zip(v_b).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>()) as f32;
    }
    (weight, bias)
}

/// `Sam2VideoMemoryAttentionLayer` (pre-norm self-attention, cross-attention to
/// the memory, MLP).
#[derive(Debug)]
struct MemoryAttentionLayer {
    self_attn: RopeAttention,
    cross_attn: RopeAttention,
    linear1: Linear,
    linear2: Linear,
    norms: [LayerNorm; 3],
    act: Activation,
}

/// `Sam2VideoMemoryAttention`.
#[derive(Debug)]
pub struct MemoryAttention {
    layers: Vec<MemoryAttentionLayer>,
    layer_norm: LayerNorm,
    /// Host rotary tables of one grid, `[h*w, head_dim]`.
    grid: (Vec<f32>, Vec<f32>),
    /// The queries' rotary tables.
    rope_q: Rope,
    head_dim: usize,
    heads: usize,
    tokens: usize,
}

/// The memory bank as the memory attention takes it: `spatial` frames of
/// `h*w` tokens, then `pointers` object-pointer tokens.
#[derive(Debug, Clone)]
pub struct MemoryBank {
    /// `[1, N, 64]`.
    pub memory: Tensor<3>,
    /// `[1, N, 64]`.
    pub pos: Tensor<3>,
    /// Spatial frames (each `h*w` tokens, rotated).
    pub spatial: usize,
    /// Object-pointer tokens at the end (not rotated).
    pub pointers: usize,
}

impl MemoryAttention {
    /// Loads the scope `w` is in (`memory_attention`).
    pub fn load(w: &Weights, cfg: &VideoConfig) -> Result<Self> {
        let c = cfg.memory_attention_hidden_size;
        let act_name = &cfg.memory_attention_feed_forward_hidden_act;
        let act = Activation::from_name(act_name)
            .ok_or_else(|| Error::Input(format!("sam2 video: unsupported memory_attention_feed_forward_hidden_act {act_name:?}")))?;
        let f = cfg.memory_attention_feed_forward_hidden_size;
        let layers = (0..cfg.memory_attention_num_layers)
            .map(|i| {
                let l = w.pp("layers").pp(i);
                Ok(MemoryAttentionLayer {
                    self_attn: RopeAttention::load(&l.pp("self_attn"), cfg, c)?,
                    cross_attn: RopeAttention::load(&l.pp("cross_attn_image"), cfg, MEMORY_KV_DIM)?,
                    linear1: Linear::load(&l.pp("linear1"), c, f, true)?,
                    linear2: Linear::load(&l.pp("linear2"), f, c, true)?,
                    norms: [
                        LayerNorm::load(&l.pp("layer_norm1"), c, 1e-5)?,
                        LayerNorm::load(&l.pp("layer_norm2"), c, 1e-5)?,
                        LayerNorm::load(&l.pp("layer_norm3"), c, 1e-5)?,
                    ],
                    act,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let (fw, fh) = (cfg.memory_attention_rope_feat_sizes[0], cfg.memory_attention_rope_feat_sizes[1]);
        let head_dim = cfg.memory_head_dim();
        let heads = cfg.memory_attention_num_attention_heads;
        let grid = Rope::grid_tables(fw, fh, head_dim, cfg.rope_theta());
        let rope_q = Rope::new(&grid, head_dim, heads, 1, 0, w.device());
        Ok(MemoryAttention { layers, layer_norm: LayerNorm::load(&w.pp("layer_norm"), c, 1e-5)?, grid, rope_q, head_dim, heads, tokens: fw * fh })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &VideoConfig) {
        let c = cfg.memory_attention_hidden_size;
        let f = cfg.memory_attention_feed_forward_hidden_size;
        for i in 0..cfg.memory_attention_num_layers {
            let l = s.pp("layers").pp(i);
            RopeAttention::shapes(&l.pp("self_attn"), cfg, c);
            RopeAttention::shapes(&l.pp("cross_attn_image"), cfg, MEMORY_KV_DIM);
            l.linear("linear1", c, f);
            l.linear("linear2", f, c);
            for n in ["layer_norm1", "layer_norm2", "layer_norm3"] {
                l.norm(n, c);
            }
        }
        s.norm("layer_norm", c);
    }

    /// `current` `[1, h*w, C]` (the raw lowest FPN level) with its sine position
    /// encoding `current_pos` `[1, h*w, C]`, attending to `bank` -> `[1, h*w, C]`.
    pub fn forward(&self, current: Tensor<3>, current_pos: Tensor<3>, bank: &MemoryBank) -> Result<Tensor<3>> {
        let [_, n, _] = current.dims();
        if n != self.tokens {
            return Err(Error::Input(format!(
                "sam2 video: {n} feature tokens, but memory_attention_rope_feat_sizes make {} (it must be the lowest FPN level)",
                self.tokens
            )));
        }
        let [_, nk, _] = bank.memory.dims();
        if nk != bank.spatial * n + bank.pointers {
            return Err(Error::Input(format!("sam2 video: a memory of {nk} tokens for {} frames of {n} and {} pointers", bank.spatial, bank.pointers)));
        }
        let device = current.device();
        let rope_k = Rope::new(&self.grid, self.head_dim, self.heads, bank.spatial, bank.pointers, &device);
        let keys = bank.memory.clone() + bank.pos.clone();
        let mut x = current + current_pos.mul_scalar(0.1);
        for layer in &self.layers {
            let q = layer.norms[0].forward(x.clone());
            x = layer.self_attn.forward_add(q.clone(), q.clone(), q, &self.rope_q, &self.rope_q, x);
            let q = layer.norms[1].forward(x.clone());
            x = layer.cross_attn.forward_add(q, keys.clone(), bank.memory.clone(), &self.rope_q, &rope_k, x);
            let q = layer.norms[2].forward(x.clone());
            x = layer.linear2.forward_add(layer.linear1.forward_act(q, layer.act), x);
        }
        Ok(self.layer_norm.forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::fold_value_projection;

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// With attention weights that sum to 1 per head, `o_proj(P_h v_proj_h(M))` over the
    /// heads equals the folded map of `P_h M` (f64 on both sides).
    #[test]
    fn the_folded_projection_is_the_projection_after_the_softmax() {
        let (heads, kv_in, hd, c, nk) = (2, 3, 5, 4, 6);
        let inner = heads * hd;
        let (v_w, v_b, o_w, o_b) = (rand(inner * kv_in, 1), rand(inner, 2), rand(c * inner, 3), rand(c, 4));
        let memory = rand(nk * kv_in, 5);
        // One query's softmax weights per head.
        let p: Vec<Vec<f64>> = (0..heads)
            .map(|h| {
                let e: Vec<f64> = rand(nk, 10 + h as u64).iter().map(|&x| (x as f64 * 2.0).exp()).collect();
                let sum: f64 = e.iter().sum();
                e.iter().map(|x| x / sum).collect()
            })
            .collect();
        // transformers' order: values projected, weighted, concatenated, projected out.
        let mut attended = vec![0.0f64; inner];
        for (h, ph) in p.iter().enumerate() {
            for d in 0..hd {
                let row = h * hd + d;
                attended[row] = (0..nk)
                    .map(|j| ph[j] * (v_b[row] as f64 + (0..kv_in).map(|i| v_w[row * kv_in + i] as f64 * memory[j * kv_in + i] as f64).sum::<f64>()))
                    .sum();
            }
        }
        let want: Vec<f64> = (0..c).map(|o| o_b[o] as f64 + (0..inner).map(|i| o_w[o * inner + i] as f64 * attended[i]).sum::<f64>()).collect();
        // Folded: the weighted memory per head, then the one map.
        let (w, b) = fold_value_projection(&v_w, &v_b, &o_w, &o_b, heads, kv_in);
        let weighted: Vec<f64> = (0..heads * kv_in).map(|x| (0..nk).map(|j| p[x / kv_in][j] * memory[j * kv_in + x % kv_in] as f64).sum()).collect();
        for o in 0..c {
            let got = b[o] as f64 + (0..heads * kv_in).map(|i| w[o * heads * kv_in + i] as f64 * weighted[i]).sum::<f64>();
            assert!((got - want[o]).abs() < 1e-5 * want[o].abs().max(1.0), "output {o}: {got} vs {}", want[o]);
        }
    }
}
