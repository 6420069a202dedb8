//! Layers shared by the models: each loads itself from PyTorch-named weights.

pub mod activation;
pub mod attention;
pub mod cpu;
pub mod half;
pub mod interpolate;
pub mod layer_norm;
pub mod linear;
pub mod resample_u8;

pub use activation::Activation;
pub use layer_norm::LayerNorm;
pub use linear::Linear;
