//! `nn.LayerNorm` over the last dimension.

use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::checkpoint::Weights;
use crate::nn::{cpu, half};
use crate::error::Result;

/// Layer normalisation with learned scale and shift (biased variance, eps inside the root, as PyTorch).
#[derive(Module, Debug)]
pub struct LayerNorm {
    /// Scale, `[d]`.
    pub weight: Param<Tensor<1>>,
    /// Shift, `[d]`.
    pub bias: Param<Tensor<1>>,
    /// Added to the variance.
    pub eps: f64,
}

impl LayerNorm {
    /// Loads `weight` and `bias`, both `[d]`, of the scope `w` is in.
    pub fn load(w: &Weights, d: usize, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            weight: Param::from_tensor(w.tensor_f32("weight", [d])?),
            bias: Param::from_tensor(w.tensor_f32("bias", [d])?),
            eps,
        })
    }

    /// Normalises the last dimension.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        if cpu::serves(&x.device()) {
            let dims = x.dims();
            let d = dims[D - 1];
            let (x, w, b) = (cpu::View::of(x), cpu::View::of(self.weight.val()), cpu::View::of(self.bias.val()));
            let mut out = cpu::output(x.data().len());
            cpu::norm::layer_norm(x.data(), d, w.data(), b.data(), self.eps as f32, &mut out);
            // SAFETY: layer_norm writes every element.
            return cpu::tensor(unsafe { cpu::written(out) }, dims);
        }
        // In f32 under --precision f16 (nn::half); the weights are f32 there too (load).
        half::in_f32(x, |x| burn::tensor::module::layer_norm(x, self.weight.val(), Some(self.bias.val()), self.eps))
    }
}
