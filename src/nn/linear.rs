//! `nn.Linear` with PyTorch's `[out, in]` weight layout, and the fused forms a
//! transformer block needs (activation; layer scale + residual add).
//!
//! On a device the CPU kernels serve ([`cpu::serves`]) the weight is packed
//! once at load for [`cpu::gemm`] and the burn tensors are not kept (no weight
//! is held twice); everywhere else it is a burn tensor and the forward is
//! burn's ops, as before.

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::tensor::{Tensor, TensorCreationOptions};

use crate::checkpoint::{Weights, to_device};
use crate::error::Result;
use crate::nn::activation::Activation;
use crate::nn::cpu;

/// A linear layer `y = scale * act(x W^T + b)` (`act` and `scale` only where the
/// caller fuses them).
#[derive(Module, Debug)]
pub struct Linear {
    /// `[in, out]` on the burn path (`None` when the CPU kernels hold it packed).
    pub weight: Option<Param<Tensor<2>>>,
    /// `[out]` on the burn path.
    pub bias: Option<Param<Tensor<1>>>,
    /// `[out]`, applied to the output (DINOv2's layer scale), on the burn path.
    pub scale: Option<Param<Tensor<1>>>,
    /// The packed form the CPU kernels use.
    #[module(skip)]
    packed: Option<Arc<cpu::Dense>>,
    #[module(skip)]
    d_in: usize,
    #[module(skip)]
    d_out: usize,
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
    /// Loads `weight` `[d_out, d_in]` and, if `bias`, `bias` `[d_out]` of the scope `w` is in
    /// (`Linear::load(&w.pp("fc1"), ..)`).
    pub fn load(w: &Weights, d_in: usize, d_out: usize, bias: bool) -> Result<Self> {
        let weight = w.host("weight", &[d_out, d_in])?;
        let bias = if bias { Some(w.host("bias", &[d_out])?) } else { None };
        Ok(Self::from_pytorch(weight, bias, d_in, d_out, w.options()))
    }

    /// Several PyTorch linears on the same input fused into one (their outputs
    /// concatenated), e.g. separate q/k/v projections into one matmul.
    /// The `names` are scopes inside the one `w` is in.
    pub fn load_fused(w: &Weights, names: &[&str], d_in: usize, d_out: usize, bias: bool) -> Result<Self> {
        let mut weight = Vec::with_capacity(names.len() * d_in * d_out);
        let mut biases = Vec::with_capacity(names.len() * d_out);
        for &name in names {
            let p = w.pp(name);
            weight.extend(p.host("weight", &[d_out, d_in])?);
            if bias {
                biases.extend(p.host("bias", &[d_out])?);
            }
        }
        let bias = bias.then_some(biases);
        Ok(Self::from_pytorch(weight, bias, d_in, names.len() * d_out, w.options()))
    }

    /// From host data in PyTorch layout (`weight` `[d_out, d_in]`), onto `&device` (its default
    /// float dtype) or `(&device, dtype)`.
    pub fn from_pytorch(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize, options: impl Into<TensorCreationOptions>) -> Self {
        assert_eq!(weight.len(), d_in * d_out, "Linear::from_pytorch: {} values for [{d_out}, {d_in}]", weight.len());
        let options = options.into();
        if cpu::serves(&options.device) {
            let packed = cpu::Dense { weight: cpu::gemm::PackedB::from_nk(&weight, d_out, d_in), bias, scale: None };
            return Linear { weight: None, bias: None, scale: None, packed: Some(Arc::new(packed)), d_in, d_out };
        }
        Self::from_in_out(transpose(&weight, d_out, d_in), bias, d_in, d_out, options)
    }

    /// From host data already in `[d_in, d_out]` layout (e.g. a 2x2 transposed convolution's weight).
    pub fn from_in_out(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize, options: impl Into<TensorCreationOptions>) -> Self {
        assert_eq!(weight.len(), d_in * d_out, "Linear::from_in_out: {} values for [{d_in}, {d_out}]", weight.len());
        let options = options.into();
        if cpu::serves(&options.device) {
            let packed = cpu::Dense { weight: cpu::gemm::PackedB::from_kn(&weight, d_in, d_out, d_out), bias, scale: None };
            return Linear { weight: None, bias: None, scale: None, packed: Some(Arc::new(packed)), d_in, d_out };
        }
        let weight = to_device(weight, [d_in, d_out], options.clone());
        let bias = bias.map(|b| Param::from_tensor(to_device(b, [d_out], options)));
        Linear { weight: Some(Param::from_tensor(weight)), bias, scale: None, packed: None, d_in, d_out }
    }

    /// The same layer with its output multiplied per channel by `scale` `[out]`
    /// (fused into the matmul's epilogue on the CPU path).
    pub fn with_scale(mut self, scale: Vec<f32>, device: &burn::tensor::Device) -> Self {
        assert_eq!(scale.len(), self.d_out, "Linear::with_scale: {} values for {} outputs", scale.len(), self.d_out);
        match &mut self.packed {
            Some(p) => Arc::make_mut(p).scale = Some(scale),
            None => self.scale = Some(Param::from_tensor(to_device(scale, [self.d_out], device))),
        }
        self
    }

    /// `[..., in] -> [..., out]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.run(x, None, None)
    }

    /// `act(x W^T + b)`, the activation fused on the CPU path.
    pub fn forward_act<const D: usize>(&self, x: Tensor<D>, act: Activation) -> Tensor<D> {
        self.run(x, Some(act), None)
    }

    /// `residual + x W^T + b` (times the scale, if any, before the add), fused on the CPU path.
    pub fn forward_add<const D: usize>(&self, x: Tensor<D>, residual: Tensor<D>) -> Tensor<D> {
        self.run(x, None, Some(residual))
    }

    fn run<const D: usize>(&self, x: Tensor<D>, act: Option<Activation>, residual: Option<Tensor<D>>) -> Tensor<D> {
        let mut dims = x.dims();
        assert_eq!(dims[D - 1], self.d_in, "Linear: input width {} for a layer of {} inputs", dims[D - 1], self.d_in);
        match &self.packed {
            Some(p) if cpu::serves(&x.device()) => {
                let x = cpu::View::of(x);
                let r = residual.map(cpu::View::of);
                let out = p.apply(x.data(), act.map(Activation::kernel), r.as_ref().map(cpu::View::data));
                dims[D - 1] = self.d_out;
                cpu::tensor(out, dims)
            }
            Some(_) => panic!("Linear: weights packed for the CPU kernels, input on {:?}", x.device()),
            None => {
                let weight = self.weight.as_ref().expect("burn-path weight").val();
                let mut y = burn::tensor::module::linear(x, weight, self.bias.as_ref().map(|b| b.val()));
                if let Some(a) = act {
                    y = a.forward(y);
                }
                if let Some(s) = &self.scale {
                    y = y * s.val().unsqueeze::<D>();
                }
                match residual {
                    Some(r) => r + y,
                    None => y,
                }
            }
        }
    }

    /// Input width.
    pub fn d_in(&self) -> usize {
        self.d_in
    }

    /// Output width.
    pub fn d_out(&self) -> usize {
        self.d_out
    }
}
