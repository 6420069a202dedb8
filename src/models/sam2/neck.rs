//! The FPN neck (`Sam2VisionNeck`): a lateral convolution per trunk stage and
//! top-down additions of the 2x nearest-upsampled lower level.
//!
//! Weight names under `vision_encoder.neck`: `convs.{j}.{weight,bias}`
//! `[fpn_hidden, C, k, k]`, where conv `j` serves stage `n - j` (lowest
//! resolution first, as `backbone_channel_list` runs).
//!
//! The neck's sine position encodings are not used for single images (the mask
//! decoder takes the prompt encoder's random-Fourier grid instead); they are
//! available from [`Neck::position_encoding`].

use burn::tensor::Tensor;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;

use crate::checkpoint::{ShapeList, Weights};
use crate::error::{Error, Result};
use crate::nn::Linear;

use super::config::VisionConfig;

/// A lateral convolution: a channel matmul when it is 1x1 (the configs in use), else a conv.
// Four per model, built once: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
enum Lateral {
    Pointwise(Linear),
    Conv { weight: Tensor<4>, bias: Tensor<1>, stride: usize, padding: usize },
}

impl Lateral {
    /// `[B, H, W, C]` -> `[B, H', W', fpn]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Lateral::Pointwise(l) => l.forward(x),
            Lateral::Conv { weight, bias, stride, padding } => conv2d(
                x.permute([0, 3, 1, 2]),
                weight.clone(),
                Some(bias.clone()),
                ConvOptions::new([*stride; 2], [*padding; 2], [1, 1], 1),
            )
            .permute([0, 2, 3, 1]),
        }
    }
}

/// The FPN neck.
#[derive(Debug)]
pub struct Neck {
    /// `convs[j]` applies to stage `n - j`.
    convs: Vec<Lateral>,
    top_down: Vec<usize>,
    hidden: usize,
}

impl Neck {
    /// Loads `convs.{j}` of the scope `w` is in.
    pub fn load(w: &Weights, cfg: &VisionConfig) -> Result<Self> {
        let k = cfg.fpn_kernel_size;
        let f = cfg.fpn_hidden_size;
        let convs = cfg
            .backbone_channel_list
            .iter()
            .enumerate()
            .map(|(j, &c)| {
                let w = w.pp("convs").pp(j);
                if k == 1 && cfg.fpn_stride == 1 && cfg.fpn_padding == 0 {
                    let weight = w.host("weight", &[f, c, 1, 1])?;
                    let bias = w.host("bias", &[f])?;
                    Ok(Lateral::Pointwise(Linear::from_pytorch(weight, Some(bias), c, f, w.device())))
                } else {
                    Ok(Lateral::Conv {
                        weight: w.tensor("weight", [f, c, k, k])?,
                        bias: w.tensor("bias", [f])?,
                        stride: cfg.fpn_stride,
                        padding: cfg.fpn_padding,
                    })
                }
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Neck { convs, top_down: cfg.fpn_top_down_levels.clone(), hidden: f })
    }

    /// Lists its tensors in `s` (for random checkpoints).
    pub fn shapes(s: &ShapeList, cfg: &VisionConfig) {
        let k = cfg.fpn_kernel_size;
        let f = cfg.fpn_hidden_size;
        for (j, &c) in cfg.backbone_channel_list.iter().enumerate() {
            let p = s.pp("convs").pp(j);
            p.add("weight", [f, c, k, k]);
            p.add("bias", [f]);
        }
    }

    /// Trunk stages (`[B, H, W, C]`, highest resolution first) -> FPN levels
    /// `[B, H, W, fpn]` (channels-last), highest resolution first (level `i` from stage `i`).
    pub fn forward(&self, stages: &[Tensor<4>]) -> Result<Vec<Tensor<4>>> {
        let n = self.convs.len() - 1;
        let mut levels: Vec<Option<Tensor<4>>> = vec![None; n + 1];
        let mut prev: Option<Tensor<4>> = None;
        for i in (0..=n).rev() {
            let lateral = self.convs[n - i].forward(stages[i].clone());
            let features = match prev {
                Some(p) if i != n && self.top_down.contains(&i) => {
                    let [b, h, w, c] = p.dims();
                    let [_, lh, lw, _] = lateral.dims();
                    if (lh, lw) != (2 * h, 2 * w) {
                        return Err(Error::Input(format!(
                            "sam2: FPN level {i} is {lh}x{lw}, but the 2x-upsampled level below it is {}x{} \
                             (transformers cannot add them at this input size)",
                            2 * h,
                            2 * w
                        )));
                    }
                    // `F.interpolate(scale_factor=2.0, mode="nearest")`: every pixel to a 2x2 block.
                    let up = p.reshape([b, h, 1, w, 1, c]).expand([b, h, 2, w, 2, c]).reshape([b, 2 * h, 2 * w, c]);
                    lateral + up
                }
                _ => lateral,
            };
            levels[i] = Some(features.clone());
            prev = Some(features);
        }
        Ok(levels.into_iter().map(|l| l.expect("every level computed")).collect())
    }

    /// `Sam2SinePositionEmbedding(num_position_features = fpn / 2, normalize=True)`
    /// for an `h x w` level: `[fpn, h, w]`, row-major (y channels, then x channels).
    pub fn position_encoding(&self, h: usize, w: usize) -> Vec<f32> {
        sine_position_encoding(self.hidden / 2, h, w)
    }
}

/// `Sam2SinePositionEmbedding(num_position_features = npf, normalize=True)` for an
/// `h x w` map: `[2 npf, h, w]`, row-major (y channels, then x channels).
pub fn sine_position_encoding(npf: usize, h: usize, w: usize) -> Vec<f32> {
    let scale = std::f32::consts::TAU;
    let eps = 1e-6f32;
    let dim_t: Vec<f32> = (0..npf).map(|i| 10000f32.powf(2.0 * (i / 2) as f32 / npf as f32)).collect();
    let mut out = vec![0.0f32; 2 * npf * h * w];
    for y in 0..h {
        for x in 0..w {
            let ye = (y + 1) as f32 / (h as f32 + eps) * scale;
            let xe = (x + 1) as f32 / (w as f32 + eps) * scale;
            for (i, &d) in dim_t.iter().enumerate() {
                // Even features take the sine, odd ones the cosine.
                let (py, px) = (ye / d, xe / d);
                let (vy, vx) = if i % 2 == 0 { (py.sin(), px.sin()) } else { (py.cos(), px.cos()) };
                out[(i * h + y) * w + x] = vy;
                out[((npf + i) * h + y) * w + x] = vx;
            }
        }
    }
    out
}
