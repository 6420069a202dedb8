//! Learning from demonstrations (docs/DESIGN.md (Training)): `lastmeter extract` turns a
//! dataset of recorded trajectories into embeddings, `lastmeter train` trains
//! the score decoder on them by behavioural cloning, exactly as the
//! reference's `training/` scripts do, on burn's autodiff.
//!
//! - [`extract`]: the dataset layout in, an embeddings directory out, through [`crate::pipeline::Policy`];
//! - [`emb`]: embeddings directories (lastmeter's safetensors and the reference's `.pt` files, [`torch_pt`]), the sample list;
//! - [`data`], [`model`], [`scheduler`], [`trainer`]: tokens and batches, the differentiable decoder, Adam, `ReduceLROnPlateau`, the loop;
//! - [`cpu`]: the same training step hand-differentiated on host slices with lastmeter's GEMM (the flex device's fast path);
//! - [`plot`]: the curves PNG; [`cli`]: the subcommands.

pub mod cli;
pub mod cpu;
pub mod data;
pub mod emb;
pub mod exact;
pub mod extract;
pub mod model;
pub mod plot;
pub mod scheduler;
pub mod torch_pt;
pub mod trainer;

use std::path::Path;

use crate::error::{Error, Result};

/// Writes `bytes` to `path` whole or not at all: to a temporary name next to it, then renamed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}
