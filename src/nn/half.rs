//! `--precision f16` on a GPU: weights and activations are f16, except the few ops whose range
//! or sums f16 cannot hold. Those run in f32 through [`in_f32`], the same ones PyTorch's
//! `autocast` keeps in f32: LayerNorm (a ViT-L token's sum of squares passes f16's 65504),
//! L2 norms over 512-1024 channels, and counts over a 256x256 mask (f16 holds integers exactly
//! only to 2048). At f32 (every CPU path) it is the identity.

use burn::tensor::{DType, FloatDType, Tensor};

/// `f(x)` computed in f32, its result back in `x`'s dtype.
pub fn in_f32<const D: usize, const E: usize>(x: Tensor<D>, f: impl FnOnce(Tensor<D>) -> Tensor<E>) -> Tensor<E> {
    match x.dtype() {
        DType::F32 => f(x),
        dtype => f(x.cast(FloatDType::F32)).cast(dtype),
    }
}

/// `x` in f32 (a no-op when it is).
pub fn to_f32<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    match x.dtype() {
        DType::F32 => x,
        _ => x.cast(FloatDType::F32),
    }
}
