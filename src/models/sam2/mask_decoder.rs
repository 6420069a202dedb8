//! Mask decoder (`Sam2MaskDecoder`): output tokens + prompt tokens through the
//! two-way transformer, upscaling with the high-resolution features, hypernetwork
//! mask heads, IoU and object-score heads, and single-mask selection with the
//! dynamic stability fallback. Feature maps are channels-last `[B, H, W, C]`.
//!
//! Weight names under `mask_decoder` (hub = in-memory names):
//!
//! | tensor | shape |
//! |---|---|
//! | `obj_score_token.weight`, `iou_token.weight` | `[1, C]` |
//! | `mask_tokens.weight` | `[M, C]`, `M = num_multimask_outputs + 1` |
//! | `transformer.*` | see [`super::two_way`] |
//! | `upscale_conv1.{weight,bias}` | `[C, C/4, 2, 2]`, `[C/4]` (ConvTranspose2d) |
//! | `upscale_layer_norm.{weight,bias}` | `[C/4]` (eps 1e-6) |
//! | `upscale_conv2.{weight,bias}` | `[C/4, C/8, 2, 2]`, `[C/8]` |
//! | `output_hypernetworks_mlps.{m}.*` | 3-layer MLP `C -> C -> C/8` |
//! | `iou_prediction_head.*` | `iou_head_depth`-layer MLP `C -> iou_hidden -> M`, sigmoid |
//! | `pred_obj_score_head.*` | 3-layer MLP `C -> C -> 1` |
//! | `conv_s0.{weight,bias}`, `conv_s1.{weight,bias}` | `[C/8, C, 1, 1]`, `[C/4, C, 1, 1]` (applied by the image encoder) |

use burn::tensor::{Device, Tensor};

use crate::checkpoint::{ShapeList, Weights, to_device};
use crate::error::Result;
use crate::nn::{Activation, LayerNorm, Linear, half};

use super::config::MaskDecoderConfig;
use super::two_way::{FeedForward, TwoWayTransformer};

/// `ConvTranspose2d(kernel_size=2, stride=2)` on channels-last maps: every input
/// pixel becomes a 2x2 output block, so it is one matmul `[C_in] -> [C_out, 2, 2]`.
#[derive(Debug)]
struct UpConv2x2 {
    linear: Linear,
    c_out: usize,
}

impl UpConv2x2 {
    fn load(w: &Weights, c_in: usize, c_out: usize) -> Result<Self> {
        // PyTorch's transposed-conv weight is [C_in, C_out, 2, 2]: already `[in, out * 4]`.
        let weight = w.host("weight", &[c_in, c_out, 2, 2])?;
        let bias = w.host("bias", &[c_out])?;
        let bias: Vec<f32> = bias.iter().flat_map(|&b| [b; 4]).collect();
        let linear = Linear::from_in_out(weight, Some(bias), c_in, c_out * 4, w.device());
        Ok(UpConv2x2 { linear, c_out })
    }

    /// `[B, H, W, C_in]` -> `[B, 2H, 2W, C_out]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, h, w, _] = x.dims();
        let o = self.c_out;
        self.linear
            .forward(x)
            .reshape([b, h, w, o, 2, 2])
            .permute([0, 1, 4, 2, 5, 3])
            .reshape([b, 2 * h, 2 * w, o])
    }
}

/// Outputs of the mask decoder, per box.
#[derive(Debug, Clone)]
pub struct DecoderOutput {
    /// `[B*N, 1, 4h, 4w]` low-resolution mask logits after single-mask selection.
    pub masks: Tensor<4>,
    /// `[B*N, 1]` predicted IoU of the selected mask.
    pub iou_scores: Tensor<2>,
    /// `[B*N, 1]` object-score logit.
    pub object_score_logits: Tensor<2>,
    /// `[B*N, M, 4h, 4w]` every mask token's logits, before selection.
    pub all_masks: Tensor<4>,
    /// `[B*N, M]` every mask token's IoU prediction.
    pub all_iou_scores: Tensor<2>,
    /// `[B*N, M, C]` the mask tokens out of the two-way transformer (the video
    /// model's object pointers come from the selected one).
    pub mask_tokens: Tensor<3>,
}

/// `Sam2MaskDecoder` in eval mode with `multimask_output=False`.
#[derive(Debug)]
pub struct MaskDecoder {
    config: MaskDecoderConfig,
    /// `[2 + M, C]`: object-score token, IoU token, mask tokens.
    output_tokens: Tensor<2>,
    transformer: TwoWayTransformer,
    upscale_conv1: UpConv2x2,
    upscale_layer_norm: LayerNorm,
    upscale_conv2: UpConv2x2,
    hypernetworks: Vec<FeedForward>,
    iou_head: FeedForward,
    obj_score_head: FeedForward,
    /// `conv_s0`: highest-resolution FPN level -> `C/8` channels.
    pub conv_s0: Linear,
    /// `conv_s1`: second FPN level -> `C/4` channels.
    pub conv_s1: Linear,
}

impl MaskDecoder {
    /// Number of mask tokens `M`.
    pub fn num_mask_tokens(&self) -> usize {
        self.config.num_multimask_outputs + 1
    }

    /// Loads the scope `w` is in (`mask_decoder`).
    pub fn load(w: &Weights, cfg: &MaskDecoderConfig) -> Result<Self> {
        let c = cfg.hidden_size;
        let m = cfg.num_multimask_outputs + 1;
        let device: Device = w.device().clone();
        let mut tokens = w.host("obj_score_token.weight", &[1, c])?;
        tokens.extend(w.host("iou_token.weight", &[1, c])?);
        tokens.extend(w.host("mask_tokens.weight", &[m, c])?);
        let conv1x1 = |w: &Weights, name: &str, out: usize| -> Result<Linear> {
            let w = w.pp(name);
            let weight = w.host("weight", &[out, c, 1, 1])?;
            let bias = w.host("bias", &[out])?;
            Ok(Linear::from_pytorch(weight, Some(bias), c, out, w.device()))
        };
        Ok(MaskDecoder {
            config: cfg.clone(),
            output_tokens: to_device(tokens, [2 + m, c], &device),
            transformer: TwoWayTransformer::load(&w.pp("transformer"), cfg)?,
            upscale_conv1: UpConv2x2::load(&w.pp("upscale_conv1"), c, c / 4)?,
            upscale_layer_norm: LayerNorm::load(&w.pp("upscale_layer_norm"), c / 4, 1e-6)?,
            upscale_conv2: UpConv2x2::load(&w.pp("upscale_conv2"), c / 4, c / 8)?,
            hypernetworks: (0..m)
                .map(|i| FeedForward::load(&w.pp("output_hypernetworks_mlps").pp(i), c, c, c / 8, 3, Activation::Relu, false))
                .collect::<Result<Vec<_>>>()?,
            iou_head: FeedForward::load(
                &w.pp("iou_prediction_head"),
                c,
                cfg.iou_head_hidden_dim,
                m,
                cfg.iou_head_depth,
                Activation::Relu,
                true,
            )?,
            obj_score_head: FeedForward::load(&w.pp("pred_obj_score_head"), c, c, 1, 3, Activation::Relu, false)?,
            conv_s0: conv1x1(w, "conv_s0", c / 8)?,
            conv_s1: conv1x1(w, "conv_s1", c / 4)?,
        })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &MaskDecoderConfig) {
        let c = cfg.hidden_size;
        let m = cfg.num_multimask_outputs + 1;
        s.add("obj_score_token.weight", [1, c]);
        s.add("iou_token.weight", [1, c]);
        s.add("mask_tokens.weight", [m, c]);
        s.add("upscale_conv1.weight", [c, c / 4, 2, 2]);
        s.add("upscale_conv1.bias", [c / 4]);
        s.add("upscale_conv2.weight", [c / 4, c / 8, 2, 2]);
        s.add("upscale_conv2.bias", [c / 8]);
        s.add("conv_s0.weight", [c / 8, c, 1, 1]);
        s.add("conv_s0.bias", [c / 8]);
        s.add("conv_s1.weight", [c / 4, c, 1, 1]);
        s.add("conv_s1.bias", [c / 4]);
        s.norm("upscale_layer_norm", c / 4);
        TwoWayTransformer::shapes(&s.pp("transformer"), cfg);
        for i in 0..m {
            FeedForward::shapes(&s.pp("output_hypernetworks_mlps").pp(i), c, c, c / 8, 3);
        }
        FeedForward::shapes(&s.pp("iou_prediction_head"), c, cfg.iou_head_hidden_dim, m, cfg.iou_head_depth);
        FeedForward::shapes(&s.pp("pred_obj_score_head"), c, c, 1, 3);
    }

    /// One image's `[B, H, W, C]` map repeated for each of its `n` prompts
    /// (`repeat_interleave(n, dim=0)`): `[B*n, H, W, C]`.
    fn per_prompt(x: Tensor<4>, n: usize) -> Tensor<4> {
        if n == 1 {
            return x;
        }
        let [b, h, w, c] = x.dims();
        x.reshape([b, 1, h, w, c]).expand([b, n, h, w, c]).reshape([b * n, h, w, c])
    }

    /// Decodes `n` prompts per image.
    ///
    /// `image` `[B, h, w, C]` (with `no_memory_embedding`), `image_pe` `[1, h*w, C]`,
    /// `sparse` `[B*n, S, C]`, `dense` `[C]` (the no-mask embedding), `feat_s0`
    /// `[B, 4h, 4w, C/8]`, `feat_s1` `[B, 2h, 2w, C/4]`.
    // The arguments of transformers' `Sam2MaskDecoder.forward`, one for one.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        image: &Tensor<4>,
        image_pe: &Tensor<3>,
        sparse: Tensor<3>,
        dense: &Tensor<1>,
        feat_s0: &Tensor<4>,
        feat_s1: &Tensor<4>,
        n: usize,
    ) -> DecoderOutput {
        let [b, h, w, c] = image.dims();
        let bn = b * n;
        let m = self.num_mask_tokens();
        let t_out = self.output_tokens.dims()[0];
        let tokens = Tensor::cat(vec![self.output_tokens.clone().unsqueeze::<3>().expand([bn, t_out, c]), sparse], 1);

        let src = image.clone() + dense.clone().reshape([1, 1, 1, c]);
        let src = Self::per_prompt(src, n).reshape([bn, h * w, c]);
        let pos = image_pe.clone().expand([bn, h * w, c]);
        let (tokens, src) = self.transformer.forward(tokens, src, pos);

        let obj_token = tokens.clone().narrow(1, 0, 1).reshape([bn, c]);
        let iou_token = tokens.clone().narrow(1, 1, 1).reshape([bn, c]);

        let src = src.reshape([bn, h, w, c]);
        let up = self.upscale_conv1.forward(src) + Self::per_prompt(feat_s1.clone(), n);
        // transformers' Sam2MaskDecoder hard-codes exact GELU here (one vectorised pass on the CPU path).
        let up = Activation::Gelu.forward(self.upscale_layer_norm.forward(up));
        let up = Activation::Gelu.forward(self.upscale_conv2.forward(up) + Self::per_prompt(feat_s0.clone(), n));
        let [_, uh, uw, c8] = up.dims();

        let hyper: Vec<Tensor<3>> = self
            .hypernetworks
            .iter()
            .enumerate()
            .map(|(i, mlp)| mlp.forward(tokens.clone().narrow(1, 2 + i, 1)))
            .collect();
        let hyper = Tensor::cat(hyper, 1); // [BN, M, C/8]
        let all_masks = hyper.matmul(up.reshape([bn, uh * uw, c8]).swap_dims(1, 2)).reshape([bn, m, uh, uw]);
        let all_iou = self.iou_head.forward(iou_token);
        let object_score_logits = self.obj_score_head.forward(obj_token);

        let single = all_masks.clone().narrow(1, 0, 1);
        let single_iou = all_iou.clone().narrow(1, 0, 1);
        let (masks, iou_scores) = if self.config.dynamic_multimask_via_stability && m > 1 {
            // `_dynamic_multimask_via_stability`.
            let multi = all_masks.clone().narrow(1, 1, m - 1);
            let multi_iou = all_iou.clone().narrow(1, 1, m - 1);
            let best = multi_iou.clone().argmax(1); // [BN, 1]
            let best_masks = multi.gather(1, best.clone().reshape([bn, 1, 1, 1]).expand([bn, 1, uh, uw]));
            let best_iou = multi_iou.gather(1, best);
            let delta = self.config.dynamic_multimask_stability_delta as f32;
            let flat = single.clone().reshape([bn, uh * uw]);
            // Counts of up to 256 * 256 pixels: f32 (nn::half), whatever the precision.
            let area_i = half::to_f32(flat.clone().greater_elem(delta).float()).sum_dim(1);
            let area_u = half::to_f32(flat.greater_elem(-delta).float()).sum_dim(1);
            let stability = (area_i / area_u.clone().clamp_min(1.0)).mask_fill(area_u.equal_elem(0.0), 1.0);
            let stable = stability.greater_equal_elem(self.config.dynamic_multimask_stability_thresh as f32); // [BN, 1]
            let masks = best_masks.mask_where(stable.clone().reshape([bn, 1, 1, 1]).expand([bn, 1, uh, uw]), single);
            let iou = best_iou.mask_where(stable, single_iou);
            (masks, iou)
        } else {
            (single, single_iou)
        };
        let mask_tokens = tokens.narrow(1, 2, m);
        DecoderOutput { masks, iou_scores, object_score_logits, all_masks, all_iou_scores: all_iou, mask_tokens }
    }
}
