//! The score decoder (docs/DESIGN.md (One control step) step 6): current and goal object boxes and
//! object-centric embeddings -> 3 x 3 action logits and the score matrix.
//!
//! As the released code computes it (`ScoreMlp5`):
//! - box features: `box_fc_layer` = Linear(8, box_hidden), SiLU,
//!   Linear(box_hidden, T²), SiLU on `cat(current box, goal box)` (panorama
//!   pixels, not normalised), with T = pool_size² tokens;
//! - embeddings: `F.normalize(dim=1)` (x / max(‖x‖₂, 1e-12) over channels, so
//!   an all-zero vector stays zero), `AdaptiveAvgPool2d(pool_size)`, flattened
//!   to T tokens in row-major (y, x) order; score matrix S = cur · goalᵀ, [T, T];
//! - `cat(box features, S flattened row-major)` (box features first) ->
//!   `fc_layer1..4` (Linear, SiLU) -> heads `fc_layer_x/y/r` Linear(hidden, 3),
//!   stacked as rows x, y, theta of the [3, 3] logits.
//!
//! The channel count `embed_dim` only fixes the input width: no weight depends
//! on it. The box features are exactly as wide as the flattened score matrix
//! (T² = pool_size⁴; 4096 for the released pool size 8).

use burn::tensor::activation::silu;
use burn::tensor::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{Checkpoint, ShapeList, TensorFile, Weights, random_file, to_device};
use crate::error::{Error, Result};
use crate::nn::{Linear, half};

/// The decoder checkpoint's `config.json` (docs/DESIGN.md); absent fields take the released values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(default)]
pub struct DecoderConfig {
    /// Channels of the object-centric embeddings (DINOv2's width, 1024).
    pub embed_dim: usize,
    /// Side of the pooled embedding grid (8): T = pool_size² tokens.
    pub pool_size: usize,
    /// Hidden width of the box MLP (512).
    pub box_hidden: usize,
    /// Width of `fc_layer1..4` (1024).
    pub hidden: usize,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        DecoderConfig::released()
    }
}

impl DecoderConfig {
    /// The released model: embed_dim 1024, pool 8, box_hidden 512, hidden 1024.
    pub fn released() -> Self {
        DecoderConfig { embed_dim: 1024, pool_size: 8, box_hidden: 512, hidden: 1024 }
    }

    /// Tokens per embedding after pooling (pool_size²).
    pub fn tokens(&self) -> usize {
        self.pool_size * self.pool_size
    }

    /// Width of the box features and of the flattened score matrix (tokens²).
    pub fn box_features(&self) -> usize {
        self.tokens() * self.tokens()
    }

    /// Checks the values this implementation depends on; `path` names the config in errors.
    pub fn validate(&self, path: &std::path::Path) -> Result<()> {
        for (field, v) in [("embed_dim", self.embed_dim), ("pool_size", self.pool_size), ("box_hidden", self.box_hidden), ("hidden", self.hidden)] {
            if v == 0 {
                return Err(Error::config(path, field, "must be positive, found 0"));
            }
        }
        // pool_size⁴ floats per box feature row: 64 gives 16.7 M, already far past any use.
        if self.pool_size > 64 {
            return Err(Error::config(path, "pool_size", format!("at most 64 supported, found {}", self.pool_size)));
        }
        Ok(())
    }

    /// Every linear layer: (state-dict prefix, d_in, d_out), in file order.
    /// This is the weight-name table: each prefix has `.weight` `[d_out, d_in]` and `.bias` `[d_out]`.
    pub fn layers(&self) -> [(&'static str, usize, usize); 9] {
        let (t2, h, bh) = (self.box_features(), self.hidden, self.box_hidden);
        [
            ("box_fc_layer.0", 8, bh),
            ("box_fc_layer.2", bh, t2),
            ("fc_layer1.0", 2 * t2, h),
            ("fc_layer2.0", h, h),
            ("fc_layer3.0", h, h),
            ("fc_layer4.0", h, h),
            ("fc_layer_x", h, 3),
            ("fc_layer_y", h, 3),
            ("fc_layer_r", h, 3),
        ]
    }
}

/// Outputs of [`ScoreDecoder::forward`].
#[derive(Debug, Clone)]
pub struct DecoderOutput {
    /// `[B, 3, 3]`: rows x, y, theta; columns classes 0 (negative), 1 (zero), 2 (positive).
    pub logits: Tensor<3>,
    /// `[B, T, T]`: pooled current tokens · pooled goal tokens (T = pool_size²).
    pub score_matrix: Tensor<3>,
}

/// The score decoder in eval mode.
#[derive(Debug)]
pub struct ScoreDecoder {
    /// The config it was built from.
    pub config: DecoderConfig,
    box_fc0: Linear,
    box_fc2: Linear,
    /// `fc_layer1..4`.
    trunk: [Linear; 4],
    /// `fc_layer_x`, `fc_layer_y`, `fc_layer_r` fused into one `[hidden, 9]` matmul,
    /// whose outputs side by side are the rows of the logits.
    heads: Linear,
}

impl ScoreDecoder {
    /// Loads a checkpoint directory (`config.json` + `model.safetensors`).
    pub fn from_checkpoint(dir: impl AsRef<std::path::Path>, device: &Device) -> Result<Self> {
        let ckpt = Checkpoint::open(dir)?;
        let config = ckpt.validated_config(DecoderConfig::validate)?;
        ckpt.weights(device)?.build(|w| Self::load(w, config))
    }

    /// Loads from weights with the PyTorch state-dict names; the caller checks that every tensor was used ([`Weights::build`] does).
    /// Always f32, whatever the device's default (`--precision f16`): it makes the decision, costs
    /// ~36 MFLOP per sample at the released size, and its box inputs are unnormalised panorama pixels, which f16 rounds to 1-2 px.
    pub fn load(w: &Weights, config: DecoderConfig) -> Result<Self> {
        let w = &w.with_dtype(Some(DType::F32));
        let [b0, b2, f1, f2, f3, f4, hx, hy, hr] = config.layers();
        let lin = |w: &Weights, (p, i, o): (&str, usize, usize)| Linear::load(&w.pp(p), i, o, true);
        Ok(ScoreDecoder {
            config,
            box_fc0: lin(w, b0)?,
            box_fc2: lin(w, b2)?,
            trunk: [lin(w, f1)?, lin(w, f2)?, lin(w, f3)?, lin(w, f4)?],
            heads: Linear::load_fused(w, &[hx.0, hy.0, hr.0], config.hidden, 3, true)?,
        })
    }

    /// A decoder with seeded random weights ([`random_checkpoint`]; shape tests and benchmarks).
    pub fn random(config: DecoderConfig, seed: u64, device: &Device) -> Result<Self> {
        Weights::new(random_checkpoint(&config, seed), device).build(|w| Self::load(w, config))
    }

    /// Checks the four input shapes: boxes `[B, 4]`, embeddings `[B, embed_dim, H, W]`
    /// (H, W >= 1; the pipeline makes 16 x 16), current and goal alike.
    pub fn check_inputs(&self, current_boxes: &[usize], current: &[usize], goal_boxes: &[usize], goal: &[usize]) -> std::result::Result<(), String> {
        let c = self.config.embed_dim;
        let [b, ch, h, w] = *current else { return Err(format!("current_embeddings {current:?}, expected [B, {c}, H, W]")) };
        if b == 0 || ch != c || h == 0 || w == 0 {
            return Err(format!("current_embeddings {current:?}, expected [B>=1, {c}, H>=1, W>=1]"));
        }
        if goal != current {
            return Err(format!("goal_embeddings {goal:?}, expected the shape of current_embeddings {current:?}"));
        }
        for (name, s) in [("current_boxes", current_boxes), ("goal_boxes", goal_boxes)] {
            if s != [b, 4] {
                return Err(format!("{name} {s:?}, expected [{b}, 4]"));
            }
        }
        Ok(())
    }

    /// `F.normalize(x, dim=1)`, adaptive average pool to pool_size², tokens `[B, T, C]`.
    fn tokens(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, c, _, _] = x.dims();
        let p = self.config.pool_size;
        // PyTorch: x / norm.clamp_min(eps); an all-zero vector gives 0 / 1e-12 = 0, never NaN.
        // In f32 (nn::half): 1024 squares can pass f16's range, and 1e-12 is 0 there.
        let x = crate::nn::half::in_f32(x, |x| {
            let norm = (x.clone() * x.clone()).sum_dim(1).sqrt().clamp_min(1e-12);
            x / norm
        });
        let x = adaptive_avg_pool2d(x, (p, p));
        x.reshape([b, c, p * p]).swap_dims(1, 2)
    }

    /// The forward pass: boxes `[B, 4]` (x1, y1, x2, y2 in panorama pixels; zeros
    /// for "nothing detected"), embeddings `[B, embed_dim, H, W]`.
    pub fn forward(&self, current_boxes: Tensor<2>, current_embeddings: Tensor<4>, goal_boxes: Tensor<2>, goal_embeddings: Tensor<4>) -> Result<DecoderOutput> {
        self.check_inputs(&current_boxes.dims(), &current_embeddings.dims(), &goal_boxes.dims(), &goal_embeddings.dims())
            .map_err(|e| Error::Input(format!("decoder: {e}")))?;
        let b = current_boxes.dims()[0];
        let t = self.config.tokens();
        // f32 throughout (see `load`); give it f32 boxes ([`boxes_to_device`]) to keep every pixel.
        let boxes = half::to_f32(Tensor::cat(vec![current_boxes, goal_boxes], 1));
        let (current_embeddings, goal_embeddings) = (half::to_f32(current_embeddings), half::to_f32(goal_embeddings));
        let box_features = silu(self.box_fc2.forward(silu(self.box_fc0.forward(boxes))));
        let cur = self.tokens(current_embeddings);
        let goal = self.tokens(goal_embeddings);
        let score_matrix = cur.matmul(goal.swap_dims(1, 2));
        let features = Tensor::cat(vec![box_features, score_matrix.clone().reshape([b, t * t])], 1);
        let h = self.trunk.iter().fold(features, |h, l| silu(l.forward(h)));
        let logits = self.heads.forward(h).reshape([b, 3, 3]);
        Ok(DecoderOutput { logits, score_matrix })
    }
}

/// Row weights of PyTorch's adaptive average pooling from `input` to `output`
/// cells, as a `[input, output]` row-major matrix: output `i` averages inputs
/// `floor(i*in/out) .. ceil((i+1)*in/out)` (ATen `start_index`/`end_index`),
/// windows that overlap when the sizes do not divide and repeat cells when
/// `output > input`.
pub fn adaptive_pool_matrix(input: usize, output: usize) -> Vec<f32> {
    let mut m = vec![0.0f32; input * output];
    for i in 0..output {
        let start = i * input / output;
        let end = ((i + 1) * input).div_ceil(output);
        let w = 1.0 / (end - start) as f32;
        for j in start..end {
            m[j * output + i] = w;
        }
    }
    m
}

/// `nn.AdaptiveAvgPool2d(out_hw)` on `[N, C, H, W]`, as two matmuls with
/// [`adaptive_pool_matrix`] (width, then height): the same windows on every
/// backend, with no backend pooling kernel's own index rules involved.
pub fn adaptive_avg_pool2d(x: Tensor<4>, out_hw: (usize, usize)) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let (oh, ow) = out_hw;
    if (h, w) == (oh, ow) {
        return x;
    }
    let options = (&x.device(), x.dtype());
    let pw = to_device(adaptive_pool_matrix(w, ow), [w, ow], options);
    let ph = to_device(adaptive_pool_matrix(h, oh), [h, oh], options);
    let x = x.reshape([n * c * h, w]).matmul(pw).reshape([n, c, h, ow]);
    let x = x.swap_dims(2, 3).reshape([n * c * ow, h]).matmul(ph).reshape([n, c, ow, oh]);
    x.swap_dims(2, 3)
}

/// Boxes `[n, 4]` (panorama pixels) onto `device` in f32 for [`ScoreDecoder::forward`]: f16, the
/// device's default under `--precision f16`, would round them to 1-2 px.
pub fn boxes_to_device(boxes: Vec<f32>, n: usize, device: &Device) -> Tensor<2> {
    to_device(boxes, [n, 4], (device, DType::F32))
}

/// Std of seeded layer `prefix` with fan-in `d_in` in [`random_checkpoint`]:
/// 2/sqrt(fan_in) (a gain of 2 keeps activations O(1) through the SiLU stack),
/// divided by 1000 for the first box layer, whose inputs are panorama pixels.
/// Computed in f32, in this order, so that `tools/fixtures/decoder.py` can mirror it exactly.
pub fn random_layer_scale(prefix: &str, d_in: usize) -> f32 {
    let s = 2.0f32 / (d_in as f32).sqrt();
    if prefix == "box_fc_layer.0" { s / 1000.0 } else { s }
}

/// A checkpoint of seeded random weights with the state-dict names and shapes:
/// layer `i` of [`DecoderConfig::layers`] (weight, then bias) from
/// `random_file(.., seed + i, random_layer_scale(..))`. The real-size parity
/// fixture regenerates its weights with this (mirrored in `tools/fixtures/decoder.py`).
pub fn random_checkpoint(config: &DecoderConfig, seed: u64) -> TensorFile {
    let mut tensors = std::collections::BTreeMap::new();
    for (i, (prefix, d_in, d_out)) in config.layers().into_iter().enumerate() {
        let list = ShapeList::default();
        list.linear(prefix, d_in, d_out);
        let shapes = list.into_vec();
        let mut f = random_file(&shapes, seed.wrapping_add(i as u64), random_layer_scale(prefix, d_in));
        for (name, _) in &shapes {
            tensors.insert(name.clone(), f.take(name, &[]).expect("just generated"));
        }
    }
    TensorFile::from_tensors(format!("<random decoder weights, seed {seed}>"), tensors)
}
