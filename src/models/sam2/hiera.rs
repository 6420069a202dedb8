//! The Hiera trunk (`Sam2HieraDetModel`): patch embedding, windowed position
//! embedding, multi-scale blocks with windowed or global attention and query
//! pooling at stage changes. Feature maps are kept channels-last, `[B, H, W, C]`,
//! as transformers keeps them.
//!
//! Weight names under `vision_encoder.backbone` (hub = in-memory names):
//!
//! | tensor | shape |
//! |---|---|
//! | `patch_embed.projection.{weight,bias}` | `[C0, 3, kh, kw]`, `[C0]` |
//! | `pos_embed` | `[1, C0, bh, bw]` (background, resized bicubic) |
//! | `pos_embed_window` | `[1, C0, w0, w0]` (tiled) |
//! | `blocks.{i}.layer_norm1`, `.layer_norm2` | `[dim]`, `[dim_out]` |
//! | `blocks.{i}.attn.qkv`, `.attn.proj` | `[3 dim_out, dim]`, `[dim_out, dim_out]` |
//! | `blocks.{i}.mlp.proj_in`, `.mlp.proj_out` | `[r dim_out, dim_out]`, `[dim_out, r dim_out]` |
//! | `blocks.{i}.proj` (width changes only) | `[dim_out, dim]` |

use std::collections::HashMap;
use std::sync::Mutex;

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};
use rayon::prelude::*;

use crate::checkpoint::{ShapeList, Weights, to_device};
use crate::error::{Error, Result};
use crate::nn::attention::{Operand, multi_head};
use crate::nn::{Activation, LayerNorm, Linear, cpu};

use super::config::HieraConfig;
use super::two_way::FeedForward;

/// `torch.nn.functional.interpolate(mode="bicubic", align_corners=False)` without
/// antialias, on `[channels, in_h, in_w]` host data, as ATen's CPU kernel computes
/// it: source index `scale * (i + 0.5) - 0.5` (not clamped), Keys cubic with
/// `A = -0.75`, the four taps clamped to the border, width interpolated inside
/// height. (The crate's shared resizes are the antialiased variants; this one is
/// only needed for Hiera's background position embedding.)
pub fn bicubic_resize(data: &[f32], channels: usize, in_hw: (usize, usize), out_hw: (usize, usize)) -> Vec<f32> {
    fn taps(input: usize, output: usize) -> Vec<([usize; 4], [f32; 4])> {
        const A: f32 = -0.75;
        let conv1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
        let conv2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
        let scale = input as f32 / output as f32;
        (0..output)
            .map(|i| {
                let real = scale * (i as f32 + 0.5) - 0.5;
                let index = (real.floor() as i64).min(input as i64 - 1);
                let t = (real - index as f32).clamp(0.0, 1.0);
                let w = [conv2(t + 1.0), conv1(t), conv1(1.0 - t), conv2(1.0 - t + 1.0)];
                let idx = [0i64, 1, 2, 3].map(|j| (index - 1 + j).clamp(0, input as i64 - 1) as usize);
                (idx, w)
            })
            .collect()
    }
    let (ih, iw) = in_hw;
    let (oh, ow) = out_hw;
    assert_eq!(data.len(), channels * ih * iw, "bicubic_resize: data does not match its shape");
    let tx = taps(iw, ow);
    let ty = taps(ih, oh);
    let mut tmp = vec![0.0f32; channels * ih * ow];
    for c in 0..channels {
        for y in 0..ih {
            let row = &data[(c * ih + y) * iw..][..iw];
            for (x, (idx, w)) in tx.iter().enumerate() {
                let mut acc = 0.0f32;
                for j in 0..4 {
                    acc += row[idx[j]] * w[j];
                }
                tmp[(c * ih + y) * ow + x] = acc;
            }
        }
    }
    let mut out = vec![0.0f32; channels * oh * ow];
    for c in 0..channels {
        for (y, (idx, w)) in ty.iter().enumerate() {
            for x in 0..ow {
                let mut acc = 0.0f32;
                for j in 0..4 {
                    acc += tmp[(c * ih + idx[j]) * ow + x] * w[j];
                }
                out[(c * oh + y) * ow + x] = acc;
            }
        }
    }
    out
}

/// Max pooling with kernel = stride = `(qh, qw)`, floor mode, of channels `c0..c0 + d` of
/// `x` `[B, H, W, C]` (so q is pooled straight out of the fused qkv); NaN propagates, as in
/// PyTorch's `max_pool2d`.
fn pool(x: Tensor<4>, (c0, d): (usize, usize), (qh, qw): (usize, usize)) -> Tensor<4> {
    let [b, h, w, c] = x.dims();
    let (oh, ow) = (h / qh, w / qw);
    if cpu::serves(&x.device()) {
        // One pass over the rows in place: burn-flex's max along a middle axis is a scalar
        // loop with strided reads (2.5 % of SAM2's image encoder).
        let x = cpu::View::of(x);
        let src = x.data();
        let mut out = vec![0.0f32; b * oh * ow * d];
        out.par_chunks_mut(ow * d).enumerate().for_each(|(row, out)| {
            let (bi, oy) = (row / oh, row % oh);
            for (ox, dst) in out.chunks_exact_mut(d).enumerate() {
                for qy in 0..qh {
                    for qx in 0..qw {
                        let pixel = (bi * h + oy * qh + qy) * w + ox * qw + qx;
                        let v = &src[pixel * c + c0..][..d];
                        if qy == 0 && qx == 0 {
                            dst.copy_from_slice(v);
                        } else {
                            // A select, not a branch with a store: it vectorises.
                            for (m, &v) in dst.iter_mut().zip(v) {
                                *m = if v > *m || v.is_nan() { v } else { *m };
                            }
                        }
                    }
                }
            }
        });
        return cpu::tensor(out, [b, oh, ow, d]);
    }
    x.narrow(3, c0, d)
        .narrow(1, 0, oh * qh)
        .narrow(2, 0, ow * qw)
        .reshape([b, oh, qh, ow, qw, d])
        .max_dim(4)
        .max_dim(2)
        .reshape([b, oh, ow, d])
}

/// Zero padding at the bottom and right of `[B, H, W, C]`.
fn pad_hw(x: Tensor<4>, ph: usize, pw: usize) -> Tensor<4> {
    let [b, h, w, c] = x.dims();
    let device = x.device();
    let x = if pw > 0 { Tensor::cat(vec![x, Tensor::zeros([b, h, pw, c], &device)], 2) } else { x };
    if ph > 0 { Tensor::cat(vec![x, Tensor::zeros([b, ph, w + pw, c], &device)], 1) } else { x }
}

/// `window_partition`: `[B, H, W, C]` -> `[B * nh * nw, ws, ws, C]` (zero-padded to multiples of `ws`).
fn window_partition(x: Tensor<4>, ws: usize) -> (Tensor<4>, (usize, usize)) {
    let [b, h, w, c] = x.dims();
    let (ph, pw) = ((ws - h % ws) % ws, (ws - w % ws) % ws);
    let (hp, wp) = (h + ph, w + pw);
    let x = pad_hw(x, ph, pw)
        .reshape([b, hp / ws, ws, wp / ws, ws, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b * (hp / ws) * (wp / ws), ws, ws, c]);
    (x, (hp, wp))
}

/// `window_unpartition`: the inverse, cropping the padding off.
fn window_unpartition(windows: Tensor<4>, ws: usize, (hp, wp): (usize, usize), (h, w): (usize, usize)) -> Tensor<4> {
    let [n, _, _, c] = windows.dims();
    let (nh, nw) = (hp / ws, wp / ws);
    let b = n / (nh * nw);
    windows
        .reshape([b, nh, nw, ws, ws, c])
        .permute([0, 1, 3, 2, 4, 5])
        .reshape([b, hp, wp, c])
        .narrow(1, 0, h)
        .narrow(2, 0, w)
}

/// `Sam2MultiScaleAttention`: fused qkv, optional query pooling, attention, projection.
#[derive(Debug)]
struct MultiScaleAttention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
    dim_out: usize,
    query_stride: Option<(usize, usize)>,
}

impl MultiScaleAttention {
    /// `[B', h, w, dim]` -> `[B', h', w', dim_out]` (`h' = h / qh` when pooling).
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, h, w, _] = x.dims();
        let d = self.dim_out;
        // Columns are (3, heads, head_dim), as transformers reshapes them.
        let qkv = self.qkv.forward(x);
        let (q, h2, w2) = match self.query_stride {
            Some(qs) => {
                let q = pool(qkv.clone(), (0, d), qs);
                let [_, h2, w2, _] = q.dims();
                (Operand::whole(q.reshape([b, h2 * w2, d])), h2, w2)
            }
            None => (Operand::at(&qkv.clone().reshape([b, h * w, 3 * d]), 0), h, w),
        };
        let qkv = qkv.reshape([b, h * w, 3 * d]);
        let a = multi_head(q, Operand::at(&qkv, d), Operand::at(&qkv, 2 * d), self.heads, d / self.heads, None);
        self.proj.forward(a.reshape([b, h2, w2, d]))
    }
}

/// `Sam2MultiScaleBlock`.
#[derive(Debug)]
struct Block {
    layer_norm1: LayerNorm,
    attn: MultiScaleAttention,
    layer_norm2: LayerNorm,
    mlp: FeedForward,
    /// Residual projection when the width changes.
    proj: Option<Linear>,
    window_size: usize,
    query_stride: Option<(usize, usize)>,
    index: usize,
}

impl Block {
    fn load(w: &Weights, cfg: &HieraConfig, stage: usize, block: usize, index: usize) -> Result<Self> {
        let (dim, dim_out, heads, window_size, query_stride) = cfg.block_layout(stage, block, index);
        let eps = cfg.layer_norm_eps;
        let act = Activation::from_name(&cfg.hidden_act).expect("validated");
        Ok(Block {
            layer_norm1: LayerNorm::load(&w.pp("layer_norm1"), dim, eps)?,
            attn: MultiScaleAttention {
                qkv: Linear::load(&w.pp("attn.qkv"), dim, 3 * dim_out, true)?,
                proj: Linear::load(&w.pp("attn.proj"), dim_out, dim_out, true)?,
                heads,
                dim_out,
                query_stride,
            },
            layer_norm2: LayerNorm::load(&w.pp("layer_norm2"), dim_out, eps)?,
            mlp: FeedForward::load(&w.pp("mlp"), dim_out, cfg.mlp_hidden(dim_out), dim_out, 2, act, false)?,
            proj: if dim != dim_out { Some(Linear::load(&w.pp("proj"), dim, dim_out, true)?) } else { None },
            window_size,
            query_stride,
            index,
        })
    }

    fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        let h = self.layer_norm1.forward(x.clone());
        let residual = match &self.proj {
            Some(p) => {
                let r = p.forward(h.clone());
                match self.query_stride {
                    Some(qs) => pool(r, (0, self.attn.dim_out), qs),
                    None => r,
                }
            }
            None => x,
        };
        let [_, hh, ww, _] = h.dims();
        let ws = self.window_size;
        let out = if ws > 0 {
            let (windows, padded) = window_partition(h, ws);
            let n_windows = windows.dims()[0];
            let a = self.attn.forward(windows);
            let (ws2, padded, size) = match self.query_stride {
                Some((qh, _)) => {
                    // After pooling, transformers re-derives the window grid from the pooled residual.
                    let ws2 = ws / qh;
                    let [_, rh, rw, _] = residual.dims();
                    (ws2, (rh.div_ceil(ws2) * ws2, rw.div_ceil(ws2) * ws2), (rh, rw))
                }
                None => (ws, padded, (hh, ww)),
            };
            let grid = (padded.0 / ws2) * (padded.1 / ws2);
            let [_, ah, aw, _] = a.dims();
            if ah != ws2 || aw != ws2 || n_windows % grid != 0 || n_windows / grid != residual.dims()[0] {
                return Err(Error::Input(format!(
                    "sam2: Hiera block {}: a {ws}x{ws} window grid on a {hh}x{ww} map does not survive query pooling \
                     (transformers cannot run this input size with this config)",
                    self.index
                )));
            }
            window_unpartition(a, ws2, padded, size)
        } else {
            self.attn.forward(h)
        };
        let x = residual + out;
        Ok(self.mlp.forward_add(self.layer_norm2.forward(x.clone()), x))
    }
}

/// The Hiera trunk.
#[derive(Debug)]
pub struct Hiera {
    config: HieraConfig,
    patch_weight: Tensor<4>,
    patch_bias: Tensor<1>,
    /// `[C0, bh, bw]` on the host, resized per feature size.
    pos_embed: Vec<f32>,
    /// `[C0, w0, w0]` on the host, tiled per feature size.
    pos_embed_window: Vec<f32>,
    pos_cache: Mutex<HashMap<(usize, usize), Tensor<4>>>,
    blocks: Vec<Block>,
    stage_ends: Vec<usize>,
    device: Device,
}

impl Hiera {
    /// Loads `patch_embed`, `pos_embed*` and `blocks.{i}` of the scope `w` is in.
    pub fn load(w: &Weights, cfg: &HieraConfig) -> Result<Self> {
        let c0 = cfg.hidden_size;
        let (kh, kw) = cfg.patch_kernel_size.hw();
        let [bh, bw] = cfg.window_positional_embedding_background_size;
        let w0 = cfg.window_size_per_stage[0];
        let patch_weight = w.tensor("patch_embed.projection.weight", [c0, cfg.num_channels, kh, kw])?;
        let patch_bias = w.tensor("patch_embed.projection.bias", [c0])?;
        let pos_embed = w.host("pos_embed", &[1, c0, bh, bw])?;
        let pos_embed_window = w.host("pos_embed_window", &[1, c0, w0, w0])?;
        let blocks = cfg
            .block_positions()
            .into_iter()
            .enumerate()
            .map(|(i, (s, b))| Block::load(&w.pp("blocks").pp(i), cfg, s, b, i))
            .collect::<Result<Vec<_>>>()?;
        let stage_ends = cfg.blocks_per_stage.iter().scan(0usize, |acc, &n| {
            *acc += n;
            Some(*acc - 1)
        });
        Ok(Hiera {
            config: cfg.clone(),
            patch_weight,
            patch_bias,
            pos_embed,
            pos_embed_window,
            pos_cache: Mutex::new(HashMap::new()),
            blocks,
            stage_ends: stage_ends.collect(),
            device: w.device().clone(),
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &HieraConfig) {
        let c0 = cfg.hidden_size;
        let (kh, kw) = cfg.patch_kernel_size.hw();
        let [bh, bw] = cfg.window_positional_embedding_background_size;
        let w0 = cfg.window_size_per_stage[0];
        s.add("patch_embed.projection.weight", [c0, cfg.num_channels, kh, kw]);
        s.add("patch_embed.projection.bias", [c0]);
        s.add("pos_embed", [1, c0, bh, bw]);
        s.add("pos_embed_window", [1, c0, w0, w0]);
        for (i, (stage, b)) in cfg.block_positions().into_iter().enumerate() {
            let p = s.pp("blocks").pp(i);
            let (dim, dim_out, _, _, _) = cfg.block_layout(stage, b, i);
            p.norm("layer_norm1", dim);
            p.norm("layer_norm2", dim_out);
            p.linear("attn.qkv", dim, 3 * dim_out);
            p.linear("attn.proj", dim_out, dim_out);
            FeedForward::shapes(&p.pp("mlp"), dim_out, cfg.mlp_hidden(dim_out), dim_out, 2);
            if dim != dim_out {
                p.linear("proj", dim, dim_out);
            }
        }
    }

    /// `_get_pos_embed`: the background grid resized (bicubic) to `h x w` plus the
    /// window embedding tiled over it, as `[1, h, w, C0]`; kept per size.
    fn position_embedding(&self, h: usize, w: usize) -> Result<Tensor<4>> {
        if let Some(t) = self.pos_cache.lock().expect("pos cache poisoned").get(&(h, w)) {
            return Ok(t.clone());
        }
        let c = self.config.hidden_size;
        let w0 = self.config.window_size_per_stage[0];
        if !h.is_multiple_of(w0) || !w.is_multiple_of(w0) {
            return Err(Error::Input(format!(
                "sam2: the {h}x{w} patch grid is not a multiple of the {w0}x{w0} window position embedding \
                 (transformers cannot tile it); choose an input size whose patch grid is"
            )));
        }
        let [bh, bw] = self.config.window_positional_embedding_background_size;
        let bg = bicubic_resize(&self.pos_embed, c, (bh, bw), (h, w));
        let mut hwc = vec![0.0f32; h * w * c];
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let win = self.pos_embed_window[(ch * w0 + y % w0) * w0 + x % w0];
                    hwc[(y * w + x) * c + ch] = bg[(ch * h + y) * w + x] + win;
                }
            }
        }
        let t = to_device(hwc, [1, h, w, c], &self.device);
        self.pos_cache.lock().expect("pos cache poisoned").insert((h, w), t.clone());
        Ok(t)
    }

    /// `pixel_values` `[B, 3, S, S]` -> the output of each stage, `[B, H_i, W_i, C_i]`.
    pub fn forward(&self, pixel_values: Tensor<4>) -> Result<Vec<Tensor<4>>> {
        let (sh, sw) = self.config.patch_stride.hw();
        let (ph, pw) = self.config.patch_padding.hw();
        let x = conv2d(
            pixel_values,
            self.patch_weight.clone(),
            Some(self.patch_bias.clone()),
            ConvOptions::new([sh, sw], [ph, pw], [1, 1], 1),
        )
        .permute([0, 2, 3, 1]);
        let [_, h, w, _] = x.dims();
        let mut x = x + self.position_embedding(h, w)?;
        let mut stages = Vec::with_capacity(self.stage_ends.len());
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(x)?;
            if self.stage_ends.contains(&i) {
                stages.push(x.clone());
            }
        }
        Ok(stages)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::to_host;

    /// `pool` against its definition on every device compiled in: floor mode (odd sizes),
    /// a channel range inside a wider row (q out of the fused qkv), NaN propagating.
    #[test]
    fn pool_is_max_pooling_of_the_channel_range() {
        let (b, h, w, c, c0, d, qs) = (2, 5, 7, 9, 3, 4, (2, 2));
        let mut x: Vec<f32> = (0..b * h * w * c).map(|i| ((i * 37) % 101) as f32 - 50.0).collect();
        x[((h + 2) * w + 3) * c + c0 + 1] = f32::NAN; // batch 1, row 2, column 3: window (1, 1)
        let (oh, ow) = (h / qs.0, w / qs.1);
        let mut want = vec![f32::NEG_INFINITY; b * oh * ow * d];
        for bi in 0..b {
            for y in 0..oh * qs.0 {
                for xx in 0..ow * qs.1 {
                    for ch in 0..d {
                        let v = x[((bi * h + y) * w + xx) * c + c0 + ch];
                        let m = &mut want[((bi * oh + y / qs.0) * ow + xx / qs.1) * d + ch];
                        *m = if m.is_nan() || v.is_nan() { f32::NAN } else { m.max(v) };
                    }
                }
            }
        }
        #[allow(unused_mut)]
        let mut devices = vec![Device::flex()];
        #[cfg(feature = "ndarray")]
        devices.push(crate::device::ndarray());
        for device in devices {
            let got = pool(to_device(x.clone(), [b, h, w, c], &device), (c0, d), qs);
            assert_eq!(got.dims(), [b, oh, ow, d]);
            let got = to_host(got).unwrap().to_f32().unwrap();
            for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                assert!(g == e || (g.is_nan() && e.is_nan()), "{device:?} [{i}]: {g} vs {e}");
            }
            assert!(got.iter().any(|v| v.is_nan()), "{device:?}: the NaN was dropped");
        }
    }
}
