//! Process-wide compute settings every compute command takes (INTERFACES.md:
//! `--device`, `--threads`, `--precision`).

use crate::error::{Error, Result};

/// Arithmetic of the matmul-heavy layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Precision {
    /// f32 everywhere: the exact path, matched against PyTorch.
    #[default]
    F32,
    /// bf16 operands with f32 accumulation (not available yet).
    Bf16,
}

impl Precision {
    /// Errors when this build cannot honour the precision (an option is never silently ignored).
    pub fn check(self) -> Result<()> {
        match self {
            Precision::F32 => Ok(()),
            Precision::Bf16 => Err(Error::Input("--precision bf16 is not implemented yet; use f32".into())),
        }
    }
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
