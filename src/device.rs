//! Run-time choice of compute device (`--device cpu|wgpu`).

use burn::tensor::Device;

use crate::error::{Error, Result};

/// Names accepted by `--device`, in this build.
pub fn available() -> Vec<&'static str> {
    let mut v = Vec::new();
    if cfg!(any(feature = "flex", feature = "ndarray")) {
        v.push("cpu");
    }
    if cfg!(feature = "flex") {
        v.push("flex");
    }
    if cfg!(feature = "ndarray") {
        v.push("ndarray");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}

/// Parses a device name: `cpu` (flex, or ndarray in a build without flex),
/// `flex`, `ndarray` or `wgpu` (the default wgpu adapter).
pub fn parse(name: &str) -> Result<Device> {
    let unknown = || Error::Input(format!("unknown --device {name:?}; this build offers: {}", available().join(", ")));
    match name {
        #[cfg(feature = "flex")]
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(all(feature = "ndarray", not(feature = "flex")))]
        "cpu" => Ok(ndarray()),
        #[cfg(feature = "ndarray")]
        "ndarray" => Ok(ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        _ => Err(unknown()),
    }
}

/// The ndarray device. burn marks it deprecated in favour of flex; it stays as a
/// second, independent CPU implementation to check results against.
#[cfg(feature = "ndarray")]
#[allow(deprecated)]
pub fn ndarray() -> Device {
    Device::ndarray()
}
