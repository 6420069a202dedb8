//! Run-time choice of compute device (`--device cpu|wgpu|vulkan|cuda`), and what this
//! build can say about the GPU behind one (`lastmeter devices`).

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
    v.extend(gpu_names());
    v
}

/// The GPU device names of this build: `wgpu` (WGSL, every graphics API), `vulkan` (SPIR-V,
/// features `vulkan`), `cuda` (feature `cuda`).
pub fn gpu_names() -> Vec<&'static str> {
    let mut v = Vec::new();
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    if cfg!(feature = "vulkan") {
        v.push("vulkan");
    }
    if cfg!(feature = "cuda") {
        v.push("cuda");
    }
    v
}

/// Whether `device` is a GPU device (a cubecl runtime: wgpu, vulkan, cuda), not a CPU backend.
pub fn is_gpu(device: &Device) -> bool {
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    if matches!(device.as_dispatch(), burn::backend::DispatchDevice::Cube(_)) {
        return true;
    }
    let _ = device;
    false
}

/// The device as its runtime names it (`NVIDIA H100 80GB HBM3`, `llvmpipe (LLVM 19.1.7, 256 bits)`),
/// or its debug form where the runtime names none. Opens the device.
pub fn describe(device: &Device) -> String {
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    if let Some(id) = device.identity() {
        return format!("{} [{}]", id.name, id.fingerprint);
    }
    format!("{:?}", device.as_dispatch())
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
            adapters if adapters.is_empty() => Err(Error::Backend(
                "--device wgpu: no wgpu adapter on this machine (no Vulkan or OpenGL driver answered; \
                 install one, e.g. Mesa's lavapipe `mesa-vulkan-drivers`, or use --device cpu)"
                    .into(),
            )),
            _ => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        },
        #[cfg(feature = "vulkan")]
        "vulkan" => match wgpu_adapters() {
            adapters if !adapters.iter().any(|a| a.contains("Vulkan")) => Err(Error::Backend(format!(
                "--device vulkan: no Vulkan adapter on this machine (found: {}); install the GPU's Vulkan driver \
                 (its ICD in /usr/share/vulkan/icd.d), or use --device wgpu or cuda",
                if adapters.is_empty() { "none".to_string() } else { adapters.join(", ") }
            ))),
            _ => Ok(Device::vulkan(burn::tensor::DeviceKind::DefaultDevice)),
        },
        #[cfg(feature = "cuda")]
        "cuda" => match cuda_devices() {
            Ok(0) => Err(Error::Backend("--device cuda: the CUDA driver lists no device".into())),
            Ok(_) => Ok(Device::cuda(0)),
            Err(why) => Err(Error::Backend(format!("--device cuda: {why}"))),
        },
        _ => Err(unknown()),
    }
}

/// One JSON object per device name of this build: what it is and, for a GPU device, the
/// adapters found, the one selected, and whether it runs `--precision f16`
/// (`lastmeter devices`; `tools/gpu_check.sh` starts with it). Opens each GPU device.
pub fn report() -> Vec<serde_json::Value> {
    available()
        .into_iter()
        .map(|name| {
            let mut v = serde_json::json!({ "device": name, "gpu": gpu_names().contains(&name) });
            #[cfg(feature = "wgpu")]
            if name == "wgpu" || name == "vulkan" {
                v["adapters"] = wgpu_adapters().into();
            }
            #[cfg(feature = "cuda")]
            if name == "cuda" {
                v["cuda_devices"] = match cuda_devices() {
                    Ok(n) => n.into(),
                    Err(e) => e.into(),
                };
            }
            if !gpu_names().contains(&name) {
                v["threads"] = rayon::current_num_threads().into();
                return v;
            }
            match parse(name) {
                Ok(device) => {
                    v["selected"] = describe(&device).into();
                    v["f16"] = device.supports_dtype(burn::tensor::FloatDType::F16).into();
                }
                Err(e) => v["error"] = e.to_string().into(),
            }
            v
        })
        .collect()
}

/// How many CUDA devices the driver lists; an error line where the driver library
/// (`libcuda.so`) cannot be loaded (cubecl panics there, so it is asked inside `catch_unwind`).
#[cfg(feature = "cuda")]
pub fn cuda_devices() -> std::result::Result<usize, String> {
    let quiet = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let found = std::panic::catch_unwind(|| Device::enumerate(burn::tensor::DeviceType::Cuda).into_vec().len());
    std::panic::set_hook(quiet);
    found.map_err(|panic| {
        let msg = panic.downcast_ref::<String>().cloned().or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
        format!("no usable CUDA driver ({})", msg.unwrap_or_else(|| "cubecl-cuda panicked".into()).lines().next().unwrap_or(""))
    })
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
        found.extend(adapters.into_iter().map(|a| {
            let driver = format!("{} {}", a.driver, a.driver_info);
            let driver = driver.trim();
            if driver.is_empty() {
                format!("{} ({:?}, {:?})", a.name, a.backend, a.device_type)
            } else {
                format!("{} ({:?}, {:?}, driver {driver})", a.name, a.backend, a.device_type)
            }
        }));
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
