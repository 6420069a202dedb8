//! lastmeter: category-level last-meter navigation in pure Rust on burn.
//!
//! Perception models (DINOv2 with registers, ...) load Hugging Face
//! checkpoints and reproduce transformers' outputs; see `SPEC.md` and
//! `INTERFACES.md` in the project's shared folder for the system they serve.

pub mod checkpoint;
pub mod device;
pub mod error;
pub mod infer;
pub mod models;
pub mod nn;
pub mod pipeline;

pub use error::{Error, Result};
