//! The models, one file (or folder) each.

pub mod dinov2;
pub mod sam2;
