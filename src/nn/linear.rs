//! `nn.Linear` with PyTorch's `[out, in]` weight layout.

use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::checkpoint::{Weights, to_device};
use crate::error::Result;

/// A linear layer `y = x W^T + b`; the weight is kept as `[in, out]` so the
/// forward pass is a plain matmul on a contiguous operand.
#[derive(Module, Debug)]
pub struct Linear {
    /// `[in, out]`.
    pub weight: Param<Tensor<2>>,
    /// `[out]`.
    pub bias: Option<Param<Tensor<1>>>,
}

/// `[out, in]` row-major -> `[in, out]` row-major.
pub(crate) fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; w.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

impl Linear {
    /// Loads `{prefix}.weight` `[d_out, d_in]` and, if `bias`, `{prefix}.bias` `[d_out]`.
    pub fn load(w: &mut Weights, prefix: &str, d_in: usize, d_out: usize, bias: bool) -> Result<Self> {
        let weight = w.host(&format!("{prefix}.weight"), &[d_out, d_in])?;
        let bias = if bias { Some(w.host(&format!("{prefix}.bias"), &[d_out])?) } else { None };
        Ok(Self::from_pytorch(weight, bias, d_in, d_out, w.device()))
    }

    /// Several PyTorch linears on the same input fused into one (their outputs
    /// concatenated), e.g. separate q/k/v projections into one matmul.
    pub fn load_fused(w: &mut Weights, prefixes: &[&str], d_in: usize, d_out: usize, bias: bool) -> Result<Self> {
        let mut weight = Vec::with_capacity(prefixes.len() * d_in * d_out);
        let mut biases = Vec::with_capacity(prefixes.len() * d_out);
        for p in prefixes {
            weight.extend(w.host(&format!("{p}.weight"), &[d_out, d_in])?);
            if bias {
                biases.extend(w.host(&format!("{p}.bias"), &[d_out])?);
            }
        }
        let bias = bias.then_some(biases);
        Ok(Self::from_pytorch(weight, bias, d_in, prefixes.len() * d_out, w.device()))
    }

    /// From host data in PyTorch layout (`weight` `[d_out, d_in]`).
    pub fn from_pytorch(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize, device: &burn::tensor::Device) -> Self {
        let weight = to_device(transpose(&weight, d_out, d_in), [d_in, d_out], device);
        let bias = bias.map(|b| Param::from_tensor(to_device(b, [d_out], device)));
        Linear { weight: Param::from_tensor(weight), bias }
    }

    /// `[..., in] -> [..., out]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        burn::tensor::module::linear(x, self.weight.val(), self.bias.as_ref().map(|b| b.val()))
    }

    /// Output width.
    pub fn d_out(&self) -> usize {
        self.weight.dims()[1]
    }
}
