//! The detector's heads: class (`Owlv2ClassPredictionHead`), box
//! (`Owlv2BoxPredictionHead` + the box bias grid + sigmoid) and objectness.

use burn::tensor::activation::{gelu, sigmoid};
use burn::tensor::{Bool, Device, Tensor, TensorData};

use crate::checkpoint::{Weights, to_device};
use crate::error::Result;
use crate::nn::Linear;

/// Head tensor names (hub = in-memory names): `{head}.{layer}.weight|bias`.
pub const HEAD_KEYS: &[(&str, &[&str])] = &[
    ("class_head", &["dense0", "logit_shift", "logit_scale"]),
    ("box_head", &["dense0", "dense1", "dense2"]),
    ("objectness_head", &["dense0", "dense1", "dense2"]),
];

/// `Owlv2BoxPredictionHead`: `dense2(gelu(dense1(gelu(dense0(x)))))`, exact (erf) GELU.
#[derive(Debug)]
pub struct MlpHead {
    dense0: Linear,
    dense1: Linear,
    dense2: Linear,
}

impl MlpHead {
    /// Loads `dense{0,1,2}` of the scope `w` is in, for width `d` and `out` outputs.
    pub fn load(w: &Weights, d: usize, out: usize) -> Result<Self> {
        Ok(MlpHead {
            dense0: Linear::load(&w.pp("dense0"), d, d, true)?,
            dense1: Linear::load(&w.pp("dense1"), d, d, true)?,
            dense2: Linear::load(&w.pp("dense2"), d, out, true)?,
        })
    }

    /// `[B, P, d] -> [B, P, out]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.dense2.forward(gelu(self.dense1.forward(gelu(self.dense0.forward(x)))))
    }
}

/// `Owlv2ClassPredictionHead`.
#[derive(Debug)]
pub struct ClassHead {
    dense0: Linear,
    logit_shift: Linear,
    logit_scale: Linear,
}

impl ClassHead {
    /// Loads the scope `w` is in (`class_head`): image width `d_vision`, query width `d_text`.
    pub fn load(w: &Weights, d_vision: usize, d_text: usize) -> Result<Self> {
        Ok(ClassHead {
            dense0: Linear::load(&w.pp("dense0"), d_vision, d_text, true)?,
            logit_shift: Linear::load(&w.pp("logit_shift"), d_vision, 1, true)?,
            logit_scale: Linear::load(&w.pp("logit_scale"), d_vision, 1, true)?,
        })
    }

    /// Logits `[B, P, Q]` of image features `[B, P, Dv]` against queries `[B, Q, Dt]`;
    /// `invalid` `[B, Q]` (true = padded query) gets the most negative f32.
    pub fn forward(&self, feats: Tensor<3>, queries: Tensor<3>, invalid: Tensor<2, Bool>) -> Tensor<3> {
        let [b, p, _] = feats.dims();
        let q = queries.dims()[1];
        let img = self.dense0.forward(feats.clone());
        let img = unit(img);
        let queries = unit(queries);
        let logits = img.matmul(queries.swap_dims(1, 2));
        let shift = self.logit_shift.forward(feats.clone());
        let scale = elu(self.logit_scale.forward(feats)) + 1.0;
        let logits = (logits + shift) * scale;
        logits.mask_fill(invalid.unsqueeze_dim::<3>(1).expand([b, p, q]), f32::MIN)
    }
}

/// `x / (‖x‖₂ + 1e-6)` over the last dimension, in f32 (nn::half).
fn unit(x: Tensor<3>) -> Tensor<3> {
    crate::nn::half::in_f32(x, |x| x.clone() / ((x.clone() * x).sum_dim(2).sqrt() + 1e-6))
}

/// `nn.ELU()` (alpha 1): `x` for `x > 0`, `exp(x) - 1` otherwise.
fn elu(x: Tensor<3>) -> Tensor<3> {
    x.clone().clamp_min(0.0) + (x.clamp_max(0.0).exp() - 1.0)
}

/// `compute_box_bias(h, w)` `[h*w, 4]` on the host, in f32 as transformers computes it: the
/// inverse sigmoid of each patch's normalised corner coordinates `((x+1)/w, (y+1)/h)` and of the
/// patch size `(1/w, 1/h)`, each as `log(c + 1e-4) - log1p(-c + 1e-4)`.
pub fn box_bias(h: usize, w: usize) -> Vec<f32> {
    let logit = |c: f32| (c + 1e-4).ln() - (-c + 1e-4f32).ln_1p();
    let size_x = logit(1.0f32 / w as f32);
    let size_y = logit(1.0f32 / h as f32);
    let mut v = Vec::with_capacity(h * w * 4);
    for y in 0..h {
        for x in 0..w {
            // torch.clip(.., 0, 1) is a no-op on these values.
            let cx = (x + 1) as f32 / w as f32;
            let cy = (y + 1) as f32 / h as f32;
            v.extend([logit(cx), logit(cy), size_x, size_y]);
        }
    }
    v
}

/// The box bias as a `[1, h*w, 4]` device tensor.
pub fn box_bias_tensor(h: usize, w: usize, device: &Device) -> Tensor<3> {
    to_device(box_bias(h, w), [1, h * w, 4], device)
}

/// `[B, Q]` mask of padded queries (true = padding) for the class head.
pub fn invalid_mask(valid: &[bool], b: usize, q: usize, device: &Device) -> Tensor<2, Bool> {
    Tensor::from_data(TensorData::new(valid.iter().map(|v| !v).collect::<Vec<bool>>(), [b, q]), device)
}

/// Boxes `[B, P, 4]` (cx, cy, w, h in [0, 1]): `sigmoid(box_head(x) + bias)`.
pub fn boxes(head: &MlpHead, feats: Tensor<3>, bias: &Tensor<3>) -> Tensor<3> {
    sigmoid(head.forward(feats) + bias.clone())
}
