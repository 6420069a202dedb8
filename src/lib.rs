//! lastmeter: category-level last-meter navigation in pure Rust on burn.
//!
//! Perception models (DINOv2 with registers, OWLv2, SAM2.1) and the score
//! decoder load Hugging Face checkpoints and reproduce transformers' outputs
//! ([`models`]); [`pipeline::Policy`] runs the control step end to end and
//! [`serve`] keeps it running behind JSON lines. See `docs/DESIGN.md` for the
//! system they serve.

pub mod bench;
pub mod checked;
pub mod checkpoint;
pub mod device;
pub mod error;
pub mod fetch;
pub mod infer;
pub mod models;
pub mod nn;
pub mod output;
pub mod pipeline;
pub mod progress;
pub mod rng;
pub mod serve;
pub mod signal;
pub mod sim;
pub mod train;
pub mod vec3;

pub use error::{Error, Result};
/// `lastmeter validate`'s evaluation, by its older path.
pub use train::validate as eval;
