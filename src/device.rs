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
        "wgpu" => match wgpu_adapters() {
            adapters if adapters.is_empty() => Err(Error::Backend(format!(
                "--device wgpu: no wgpu adapter on this machine (no Vulkan or OpenGL driver answered; \
                 install one, e.g. Mesa's lavapipe `mesa-vulkan-drivers`, or use --device cpu)"
            ))),
            _ => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        },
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

/// The wgpu adapters this machine has ("name (backend, device type)"), probed once per process
/// on the graphics APIs burn's default wgpu device settles on (cubecl's `AutoGraphicsApi`
/// chain: Vulkan, Dx12, OpenGL). burn itself panics inside its runtime when there is none, so
/// `--device wgpu` asks first and turns an empty list into one error line.
#[cfg(feature = "wgpu")]
pub fn wgpu_adapters() -> Vec<String> {
    static ADAPTERS: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    ADAPTERS.get_or_init(probe_wgpu).clone()
}

#[cfg(feature = "wgpu")]
fn probe_wgpu() -> Vec<String> {
    use burn::backend::wgpu::wgpu;
    let mut found = Vec::new();
    for backend in [wgpu::Backend::Vulkan, wgpu::Backend::Dx12, wgpu::Backend::Gl] {
        if !wgpu::Instance::enabled_backend_features().contains(backend.into()) {
            continue;
        }
        // A driver that panics while probed counts as none.
        let adapters = std::panic::catch_unwind(|| {
            let instance =
                wgpu::Instance::new(wgpu::InstanceDescriptor { backends: backend.into(), ..wgpu::InstanceDescriptor::new_without_display_handle() });
            block_on(instance.enumerate_adapters(backend.into())).iter().map(wgpu::Adapter::get_info).collect::<Vec<_>>()
        })
        .unwrap_or_default();
        found.extend(adapters.into_iter().map(|a| format!("{} ({:?}, {:?})", a.name, a.backend, a.device_type)));
        if !found.is_empty() {
            break;
        }
    }
    found
}

/// Polls a future to completion on this thread (wgpu's native futures are ready at once).
#[cfg(feature = "wgpu")]
fn block_on<F: std::future::Future>(fut: F) -> F::Output {
    let mut fut = std::pin::pin!(fut);
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    loop {
        if let std::task::Poll::Ready(v) = fut.as_mut().poll(&mut cx) {
            return v;
        }
        std::thread::yield_now();
    }
}
