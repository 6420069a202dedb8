//! The models, one file (or folder) each.

pub mod decoder;
pub mod dinov2;
pub mod owlv2;
pub mod sam2;
