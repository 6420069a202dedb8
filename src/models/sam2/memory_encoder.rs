//! The video model's memory encoder (`Sam2VideoMemoryEncoder`): a frame's
//! predicted mask, downsampled to the lowest FPN level, fused with that level's
//! features into one memory of `mem_dim` channels, plus its sine position
//! encoding. Feature maps are channels-last `[B, H, W, C]`; the convolutions run
//! channels-first (burn's `conv2d`), permuted around them.
//!
//! Weight names under `memory_encoder` (hub = in-memory names; `C` the encoder
//! width, `I` the fuser's MLP width):
//!
//! | tensor | shape |
//! |---|---|
//! | `mask_downsampler.layers.{i}.conv.{weight,bias}` | `[4^(i+1), 4^i, k, k]` (stride 2 each), `[4^(i+1)]` |
//! | `mask_downsampler.layers.{i}.layer_norm.{weight,bias}` | `[4^(i+1)]` (channels-first, eps 1e-6) |
//! | `mask_downsampler.final_conv.{weight,bias}` | `[C, 4^L, 1, 1]`, `[C]` |
//! | `feature_projection.{weight,bias}` | `[C, C, 1, 1]`, `[C]` |
//! | `memory_fuser.layers.{j}.depthwise_conv.{weight,bias}` | `[C, 1, 7, 7]`, `[C]` |
//! | `memory_fuser.layers.{j}.layer_norm.{weight,bias}` | `[C]` (eps 1e-6) |
//! | `memory_fuser.layers.{j}.pointwise_conv1` / `pointwise_conv2` | Linear `C -> I` / `I -> C` |
//! | `memory_fuser.layers.{j}.scale` | `[C]` (layer scale) |
//! | `projection.{weight,bias}` | `[mem_dim, C, 1, 1]`, `[mem_dim]` |

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

use crate::checkpoint::{ShapeList, Weights, to_device};
use crate::error::{Error, Result};
use crate::nn::{Activation, LayerNorm, Linear};

use super::config::VideoConfig;
use super::neck::sine_position_encoding;

/// A `Conv2d` with bias, channels-first in and out.
#[derive(Debug)]
struct Conv2d {
    weight: Tensor<4>,
    bias: Tensor<1>,
    options: ConvOptions<2>,
}

impl Conv2d {
    fn load(w: &Weights, c_in: usize, c_out: usize, k: usize, stride: usize, padding: usize, groups: usize) -> Result<Self> {
        Ok(Conv2d {
            weight: w.tensor_f32("weight", [c_out, c_in / groups, k, k])?,
            bias: w.tensor_f32("bias", [c_out])?,
            options: ConvOptions::new([stride; 2], [padding; 2], [1, 1], groups),
        })
    }

    fn shapes(s: &ShapeList, c_in: usize, c_out: usize, k: usize, groups: usize) {
        s.add("weight", [c_out, c_in / groups, k, k]);
        s.add("bias", [c_out]);
    }

    /// `[B, C_in, H, W]` -> `[B, C_out, H', W']`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv2d(x, self.weight.clone(), Some(self.bias.clone()), self.options.clone())
    }
}

/// A 1x1 convolution as a matmul on channels-last maps.
fn conv1x1(w: &Weights, c_in: usize, c_out: usize) -> Result<Linear> {
    let weight = w.host("weight", &[c_out, c_in, 1, 1])?;
    let bias = w.host("bias", &[c_out])?;
    Ok(Linear::from_pytorch(weight, Some(bias), c_in, c_out, w.device()))
}

fn conv1x1_shapes(s: &ShapeList, c_in: usize, c_out: usize) {
    s.add("weight", [c_out, c_in, 1, 1]);
    s.add("bias", [c_out]);
}

/// `Sam2VideoLayerNorm(data_format="channels_first")` then the activation, on `[B, C, H, W]`.
fn norm_act_channels_first(norm: &LayerNorm, act: Activation, x: Tensor<4>) -> Tensor<4> {
    act.forward(norm.forward(x.permute([0, 2, 3, 1]))).permute([0, 3, 1, 2])
}

/// `Sam2VideoMaskDownSampler`: `L` strided convolutions, each multiplying the
/// channels by `stride^2`, with layer norm and activation, then a 1x1 projection.
#[derive(Debug)]
struct MaskDownSampler {
    layers: Vec<(Conv2d, LayerNorm)>,
    final_conv: Linear,
    act: Activation,
}

impl MaskDownSampler {
    fn channels(cfg: &VideoConfig) -> Vec<usize> {
        let step = cfg.mask_downsampler_stride * cfg.mask_downsampler_stride;
        (0..=cfg.mask_downsampler_layers()).map(|i| step.pow(i as u32)).collect()
    }

    fn load(w: &Weights, cfg: &VideoConfig, act: Activation) -> Result<Self> {
        let ch = Self::channels(cfg);
        let (k, s, p) = (cfg.mask_downsampler_kernel_size, cfg.mask_downsampler_stride, cfg.mask_downsampler_padding);
        let layers = ch
            .windows(2)
            .enumerate()
            .map(|(i, io)| {
                let l = w.pp("layers").pp(i);
                Ok((Conv2d::load(&l.pp("conv"), io[0], io[1], k, s, p, 1)?, LayerNorm::load(&l.pp("layer_norm"), io[1], 1e-6)?))
            })
            .collect::<Result<Vec<_>>>()?;
        let last = *ch.last().expect("at least one channel count");
        let final_conv = conv1x1(&w.pp("final_conv"), last, cfg.mask_downsampler_embed_dim)?;
        Ok(MaskDownSampler { layers, final_conv, act })
    }

    fn shapes(s: &ShapeList, cfg: &VideoConfig) {
        let ch = Self::channels(cfg);
        for (i, io) in ch.windows(2).enumerate() {
            let l = s.pp("layers").pp(i);
            Conv2d::shapes(&l.pp("conv"), io[0], io[1], cfg.mask_downsampler_kernel_size, 1);
            l.norm("layer_norm", io[1]);
        }
        conv1x1_shapes(&s.pp("final_conv"), *ch.last().expect("channels"), cfg.mask_downsampler_embed_dim);
    }

    /// `[B, 1, S, S]` -> `[B, S/16, S/16, C]` (channels-last).
    fn forward(&self, mut x: Tensor<4>) -> Tensor<4> {
        for (conv, norm) in &self.layers {
            x = norm_act_channels_first(norm, self.act, conv.forward(x));
        }
        self.final_conv.forward(x.permute([0, 2, 3, 1]))
    }
}

/// `Sam2VideoMemoryFuserCXBlock`: a ConvNeXt block (depthwise conv, layer norm,
/// pointwise MLP, layer scale, residual).
#[derive(Debug)]
struct CxBlock {
    depthwise: Conv2d,
    norm: LayerNorm,
    pointwise1: Linear,
    pointwise2: Linear,
    act: Activation,
}

impl CxBlock {
    fn load(w: &Weights, cfg: &VideoConfig, act: Activation) -> Result<Self> {
        let (c, i) = (cfg.memory_fuser_embed_dim, cfg.memory_fuser_intermediate_dim);
        let (k, p) = (cfg.memory_fuser_kernel_size, cfg.memory_fuser_padding);
        let scale = w.host("scale", &[c])?;
        Ok(CxBlock {
            depthwise: Conv2d::load(&w.pp("depthwise_conv"), c, c, k, 1, p, c)?,
            norm: LayerNorm::load(&w.pp("layer_norm"), c, 1e-6)?,
            pointwise1: Linear::load(&w.pp("pointwise_conv1"), c, i, true)?,
            pointwise2: Linear::load(&w.pp("pointwise_conv2"), i, c, true)?.with_scale(scale, w.device()),
            act,
        })
    }

    fn shapes(s: &ShapeList, cfg: &VideoConfig) {
        let (c, i) = (cfg.memory_fuser_embed_dim, cfg.memory_fuser_intermediate_dim);
        Conv2d::shapes(&s.pp("depthwise_conv"), c, c, cfg.memory_fuser_kernel_size, c);
        s.norm("layer_norm", c);
        s.linear("pointwise_conv1", c, i);
        s.linear("pointwise_conv2", i, c);
        s.add("scale", [c]);
    }

    /// `[B, H, W, C]` -> the same shape.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.depthwise.forward(x.clone().permute([0, 3, 1, 2])).permute([0, 2, 3, 1]);
        let h = self.pointwise1.forward_act(self.norm.forward(h), self.act);
        self.pointwise2.forward_add(h, x)
    }
}

/// One frame's memory: `[h*w, mem_dim]` features (bf16-rounded, as transformers
/// stores them) and their sine position encoding.
#[derive(Debug, Clone)]
pub struct EncodedMemory {
    /// `[h*w, mem_dim]`.
    pub features: Tensor<2>,
    /// `[h*w, mem_dim]`.
    pub pos_enc: Tensor<2>,
}

/// `Sam2VideoMemoryEncoder` plus what `_encode_new_memory` does around it.
#[derive(Debug)]
pub struct MemoryEncoder {
    mask_downsampler: MaskDownSampler,
    feature_projection: Linear,
    fuser: Vec<CxBlock>,
    projection: Linear,
    mem_dim: usize,
}

impl MemoryEncoder {
    /// Loads the scope `w` is in (`memory_encoder`).
    pub fn load(w: &Weights, cfg: &VideoConfig) -> Result<Self> {
        let act = |name: &str, field: &str| {
            Activation::from_name(name).ok_or_else(|| Error::Input(format!("sam2 video: unsupported {field} {name:?}")))
        };
        let c = cfg.memory_encoder_hidden_size;
        let fuser_act = act(&cfg.memory_fuser_hidden_act, "memory_fuser_hidden_act")?;
        Ok(MemoryEncoder {
            mask_downsampler: MaskDownSampler::load(
                &w.pp("mask_downsampler"),
                cfg,
                act(&cfg.mask_downsampler_hidden_act, "mask_downsampler_hidden_act")?,
            )?,
            feature_projection: conv1x1(&w.pp("feature_projection"), c, c)?,
            fuser: (0..cfg.memory_fuser_num_layers)
                .map(|j| CxBlock::load(&w.pp("memory_fuser.layers").pp(j), cfg, fuser_act))
                .collect::<Result<Vec<_>>>()?,
            projection: conv1x1(&w.pp("projection"), c, cfg.memory_encoder_output_channels)?,
            mem_dim: cfg.memory_encoder_output_channels,
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &VideoConfig) {
        let c = cfg.memory_encoder_hidden_size;
        MaskDownSampler::shapes(&s.pp("mask_downsampler"), cfg);
        conv1x1_shapes(&s.pp("feature_projection"), c, c);
        for j in 0..cfg.memory_fuser_num_layers {
            CxBlock::shapes(&s.pp("memory_fuser.layers").pp(j), cfg);
        }
        conv1x1_shapes(&s.pp("projection"), c, cfg.memory_encoder_output_channels);
    }

    /// The mask downsampler alone: `[B, 1, S, S]` mask input -> `[B, S/16, S/16, C]`.
    pub fn downsample_mask(&self, mask: Tensor<4>) -> Tensor<4> {
        self.mask_downsampler.forward(mask)
    }

    /// `pix_feat` `[1, h, w, C]` (the raw lowest FPN level) and `mask_for_mem`
    /// `[1, 1, S, S]` (already scaled and biased) -> the fuser's output `[1, h, w, C]`
    /// and the projected memory `[1, h, w, mem_dim]`.
    pub fn fuse(&self, pix_feat: Tensor<4>, mask_for_mem: Tensor<4>) -> Result<(Tensor<4>, Tensor<4>)> {
        let masks = self.downsample_mask(mask_for_mem);
        let (fd, md) = (pix_feat.dims(), masks.dims());
        if fd != md {
            return Err(Error::Input(format!(
                "sam2 video: the downsampled mask is {md:?} but the features are {fd:?} (mask_downsampler_total_stride must bring the input size to the lowest FPN level)"
            )));
        }
        let mut x = self.feature_projection.forward_add(pix_feat, masks);
        for block in &self.fuser {
            x = block.forward(x);
        }
        let memory = self.projection.forward(x.clone());
        Ok((x, memory))
    }

    /// `_encode_new_memory` for one object: memory features (with the occlusion
    /// embedding added where the object is absent, rounded to bf16 as
    /// transformers stores them) and the sine position encoding.
    ///
    /// `mask_for_mem` is `[1, 1, S, S]`; `occlusion` is `Some(embedding [mem_dim])`
    /// when the object is absent and the config has the embedding.
    pub fn encode(&self, pix_feat: Tensor<4>, mask_for_mem: Tensor<4>, occlusion: Option<&Tensor<1>>) -> Result<EncodedMemory> {
        let (_, memory) = self.fuse(pix_feat, mask_for_mem)?;
        let [_, h, w, m] = memory.dims();
        let device = memory.device();
        let mut features = memory.reshape([h * w, m]);
        if let Some(e) = occlusion {
            features = features + e.clone().reshape([1, m]);
        }
        let features = round_bf16(features, &device)?;
        let pe = super::chw_to_hwc(&sine_position_encoding(self.mem_dim / 2, h, w), m);
        Ok(EncodedMemory { features, pos_enc: to_device(pe, [h * w, m], &device) })
    }
}

/// Rounds to the nearest bfloat16 (ties to even) and back to f32: transformers
/// keeps memory features in bf16 whatever the model's dtype.
fn round_bf16(x: Tensor<2>, device: &Device) -> Result<Tensor<2>> {
    let dims = x.dims();
    let host = crate::checkpoint::to_host(x)?.to_f32().expect("f32 host tensor");
    let rounded = host.into_iter().map(|v| half::bf16::from_f32(v).to_f32()).collect();
    Ok(to_device(rounded, dims, device))
}
