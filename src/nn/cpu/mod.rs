//! lastmeter's own CPU kernels: a packed-weight GEMM with fused epilogues,
//! multi-head attention that reads q/k/v in place, LayerNorm, and the
//! element-wise math they share ([`gemm`], [`attention`], [`norm`], [`math`]:
//! plain Rust on host slices, no burn). This file is the one bridge to burn:
//! [`serves`] decides per device whether the kernels run, and [`View`] /
//! [`tensor`] move flex tensors in and out of them without copies. The layers
//! of `crate::nn` call through here and keep burn's ops for every other
//! device (ndarray, wgpu, autodiff), so those run today's code unchanged.

pub mod adam;
pub mod attention;
pub mod buf;
pub mod gemm;
pub mod isa;
pub mod math;
pub mod norm;
pub mod strided;
pub mod thin;

pub use isa::{avx2, avx512};

use std::mem::MaybeUninit;
use std::sync::OnceLock;

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::{DispatchDevice, Flex};
use burn::tensor::{Bytes, DType, Device, Shape, Tensor};

/// Whether the kernels are switched on for this process: where the CPU has
/// AVX-512F or AVX2 + FMA (elsewhere burn's own kernels are faster than the
/// portable micro-kernel), unless `LASTMETER_CPU_KERNELS=0` (to compare against burn).
pub fn enabled() -> bool {
    (avx512() || avx2()) && allowed()
}

/// Whether lastmeter's own CPU code may run at all: not when `LASTMETER_CPU_KERNELS=0`
/// (read once), which puts burn's ops everywhere, the models' layers and training alike.
pub fn allowed() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var("LASTMETER_CPU_KERNELS").map_or(true, |v| v != "0"))
}

/// Whether the kernels serve tensors on `device`: the flex backend without
/// autodiff (an autodiff device is a different dispatch variant), when [`enabled`].
pub fn serves(device: &Device) -> bool {
    enabled() && matches!(device.as_dispatch(), DispatchDevice::Flex(_))
}

/// Read access to an f32 flex tensor's elements in row-major order; shares the
/// tensor's storage unless it had to be made contiguous.
pub struct View {
    t: FlexTensor,
}

impl View {
    /// The elements.
    pub fn data(&self) -> &[f32] {
        self.t.as_slice::<f32>().expect("made contiguous f32 in View::of")
    }

    /// The shape.
    pub fn dims(&self) -> Vec<usize> {
        self.t.layout().shape().to_vec()
    }

    /// A view of `t`, which must live on the flex device.
    pub fn of<const D: usize>(t: Tensor<D>) -> Self {
        let t = t.try_into_primitive::<Flex>().expect("cpu kernels: tensor is not on the flex device (checked by serves)");
        let t = if t.dtype() != DType::F32 {
            Tensor::<D>::from_primitive::<Flex>(t).cast(DType::F32).try_into_primitive::<Flex>().expect("flex")
        } else {
            t
        };
        let t = if t.as_slice::<f32>().is_some() { t } else { t.to_contiguous() };
        View { t }
    }
}

/// A flex tensor owning `data` (no copy).
pub fn tensor<const D: usize>(data: Vec<f32>, shape: [usize; D]) -> Tensor<D> {
    debug_assert_eq!(data.len(), shape.iter().product::<usize>());
    let t = FlexTensor::new(Bytes::from_elems(data), Layout::contiguous(Shape::from(shape.to_vec())), DType::F32);
    Tensor::from_primitive::<Flex>(t)
}

/// Room for `n` outputs that a kernel is about to write in full (no zeroing pass).
pub fn output(n: usize) -> Vec<MaybeUninit<f32>> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: MaybeUninit needs no initialisation.
    unsafe { v.set_len(n) };
    v
}

/// The buffer of [`output`] once a kernel has written every element.
///
/// # Safety
/// Every element must have been written.
pub unsafe fn written(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: MaybeUninit<f32> has f32's layout; the caller guarantees initialisation.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity()) }
}

/// A linear layer for the kernels: the weight packed once for [`gemm`], the
/// bias, and an optional per-output scale applied after the activation.
#[derive(Debug, Clone)]
pub struct Dense {
    /// `[in, out]` packed.
    pub weight: gemm::PackedB,
    /// `[out]`.
    pub bias: Option<Vec<f32>>,
    /// `[out]` (DINOv2's layer scale).
    pub scale: Option<Vec<f32>>,
}

impl Dense {
    /// `residual + scale * act(x W + b)` over the rows of `x` (`[rows, in]`), into `[rows, out]`.
    pub fn apply(&self, x: &[f32], act: Option<math::Act>, residual: Option<&[f32]>) -> Vec<f32> {
        let (k, n) = (self.weight.k(), self.weight.n());
        let m = x.len() / k.max(1);
        let mut out = output(m * n);
        let e = gemm::Epilogue {
            bias: self.bias.as_deref(),
            act,
            scale: self.scale.as_deref(),
            residual: residual.map(|r| (r, n)),
        };
        gemm::gemm_into(x, k, m, &self.weight, &mut out, n, &e);
        // SAFETY: gemm writes all m * n outputs.
        unsafe { written(out) }
    }
}
