//! Process-wide compute settings every compute command takes (docs/DESIGN.md:
//! `--device`, `--threads`, `--precision`).

use burn::tensor::{Device, FloatDType};

use crate::error::{Error, Result};

/// Arithmetic of the models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Precision {
    /// f32 everywhere: the exact path, matched against PyTorch.
    #[default]
    F32,
    /// bf16 operands with f32 accumulation on the CPU (not available yet).
    Bf16,
    /// f16 weights and activations on a GPU device (wgpu, vulkan, cuda) whose adapter has
    /// f16 shaders; LayerNorm, L2 norms and mask areas stay f32 (`nn::half`), as under
    /// PyTorch's `autocast`. Halves weight memory and bandwidth; decisions are checked
    /// against f32 on the end-to-end cases (tests/half.rs).
    F16,
}

impl Precision {
    /// Errors when this build cannot honour the precision on any device (an option is never
    /// silently ignored), before anything is loaded; [`Precision::apply`] then checks it
    /// against the device.
    pub fn check(self) -> Result<()> {
        match self {
            Precision::F32 | Precision::F16 => Ok(()),
            Precision::Bf16 => Err(Error::Input("--precision bf16 is not implemented yet; use f32 (or f16 on a GPU device)".into())),
        }
    }

    /// Makes `device` create its float tensors in this precision. Call before anything is
    /// loaded onto it: burn fixes a device's dtypes at its first tensor, once per process.
    pub fn apply(self, device: &Device, name: &str) -> Result<()> {
        if self != Precision::F16 {
            return Ok(());
        }
        if !crate::device::is_gpu(device) {
            return Err(Error::Input(format!(
                "--precision f16 runs on GPU devices (this build: {}); --device {name} is a CPU device, use f32 there",
                crate::device::gpu_names().join(", ")
            )));
        }
        if !device.supports_dtype(FloatDType::F16) {
            return Err(Error::Backend(format!(
                "--precision f16: the adapter of --device {name} ({}) has no f16 shaders (wgpu's SHADER_F16); use --precision f32",
                crate::device::describe(device)
            )));
        }
        device.clone().configure(FloatDType::F16).map_err(|e| {
            Error::Backend(format!("--precision f16 on --device {name}: {e:?} (its dtypes were fixed by an earlier tensor in this process)"))
        })
    }
}

/// The compute options of every compute command, applied in the order they need: the thread
/// pool, the device, then its precision (before any tensor is made on it). Returns the device.
pub fn init(device: &str, threads: Option<usize>, precision: Precision) -> Result<Device> {
    precision.check()?;
    set_threads(threads)?;
    let d = crate::device::parse(device)?;
    precision.apply(&d, device)?;
    Ok(d)
}

/// Sizes the CPU thread pool that every CPU op (burn's backends and lastmeter's
/// own kernels) runs on: `Some(n)` threads, or all cores. Call once, before any
/// compute; a second call with a different size is an error.
pub fn set_threads(threads: Option<usize>) -> Result<usize> {
    let n = match threads {
        Some(0) => return Err(Error::Input("--threads 0: expected at least 1".into())),
        Some(n) => n,
        None => std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
    };
    match rayon::ThreadPoolBuilder::new().num_threads(n).build_global() {
        Ok(()) => Ok(n),
        // Already built (a library user or a test called it first): fine if it has the size asked for.
        Err(_) if rayon::current_num_threads() == n => Ok(n),
        Err(e) => Err(Error::Input(format!("--threads {n}: the thread pool already runs {} threads ({e})", rayon::current_num_threads()))),
    }
}
