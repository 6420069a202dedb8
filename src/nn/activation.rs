//! The activations named by `hidden_act` in Hugging Face configs.

use burn::tensor::Tensor;
use burn::tensor::activation;

use crate::nn::cpu;
use crate::nn::cpu::math::Act;

/// An activation function, by its transformers `ACT2FN` name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `gelu`: exact, erf-based.
    Gelu,
    /// `gelu_new` / `gelu_pytorch_tanh`: the tanh approximation.
    GeluTanh,
    /// `quick_gelu`: `x * sigmoid(1.702 x)` (CLIP).
    QuickGelu,
    /// `relu`.
    Relu,
    /// `silu` / `swish`.
    Silu,
}

impl Activation {
    /// Parses a `hidden_act` value; `None` for names this crate does not implement.
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "gelu" => Activation::Gelu,
            "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast" => Activation::GeluTanh,
            "quick_gelu" => Activation::QuickGelu,
            "relu" => Activation::Relu,
            "silu" | "swish" => Activation::Silu,
            _ => return None,
        })
    }

    /// The CPU kernels' form of it.
    pub fn kernel(self) -> Act {
        match self {
            Activation::Gelu => Act::Gelu,
            Activation::GeluTanh => Act::GeluTanh,
            Activation::QuickGelu => Act::QuickGelu,
            Activation::Relu => Act::Relu,
            Activation::Silu => Act::Silu,
        }
    }

    /// Applies it element-wise (in one vectorised, threaded pass on the CPU path).
    pub fn forward<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        if cpu::serves(&x.device()) {
            let dims = x.dims();
            let mut v = cpu::View::of(x).data().to_vec();
            cpu::math::act_slice_par(self.kernel(), &mut v);
            return cpu::tensor(v, dims);
        }
        match self {
            Activation::Gelu => activation::gelu(x),
            Activation::GeluTanh => activation::gelu_approximate(x),
            Activation::QuickGelu => x.clone() * activation::sigmoid(x * 1.702),
            Activation::Relu => activation::relu(x),
            Activation::Silu => activation::silu(x),
        }
    }
}
