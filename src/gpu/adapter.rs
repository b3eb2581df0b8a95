//! Which GPU adapter runs the model.
//!
//! - By default the best hardware adapter: discrete, then integrated, then virtual/other;
//!   among equals Vulkan, Metal, DX12 before OpenGL. Then, when `allow_software`, a software
//!   rasteriser (llvmpipe/lavapipe, SwiftShader, WARP: anything of device type `Cpu`).
//! - `adapter: Some(substring)` picks the best adapter whose name contains it
//!   (case-insensitive), software ones included only when `allow_software`.
//! - Adapters without compute shaders (old GL) are never picked; OpenGL is only probed when
//!   no Vulkan/Metal/DX12 adapter exists (or `WGPU_BACKEND` asks for it).

use wgpu::{Adapter, AdapterInfo, Backend, Backends, DeviceType, DownlevelFlags, Instance};

use crate::backend::BackendError;

/// Adapter names of software implementations that some drivers report as another type.
const SOFTWARE_NAMES: [&str; 5] = ["llvmpipe", "lavapipe", "swiftshader", "softpipe", "microsoft basic render"];

/// A software (CPU) implementation rather than a hardware GPU.
pub fn is_software(info: &AdapterInfo) -> bool {
    let name = info.name.to_lowercase();
    info.device_type == DeviceType::Cpu || SOFTWARE_NAMES.iter().any(|s| name.contains(s))
}

/// Lower is better.
fn rank(info: &AdapterInfo) -> (u8, u8) {
    let kind = if is_software(info) {
        4
    } else {
        match info.device_type {
            DeviceType::DiscreteGpu => 0,
            DeviceType::IntegratedGpu => 1,
            DeviceType::VirtualGpu => 2,
            DeviceType::Other => 3,
            DeviceType::Cpu => 4,
        }
    };
    let api = match info.backend {
        Backend::Vulkan | Backend::Metal | Backend::Dx12 => 0,
        Backend::Gl => 1,
        _ => 2,
    };
    (kind, api)
}

/// `name (backend, driver driver_info)`, how adapters are shown in logs and `device_name()`.
pub fn describe(info: &AdapterInfo) -> String {
    let driver = match (info.driver.trim(), info.driver_info.trim()) {
        ("", "") => "unknown driver".to_string(),
        (d, "") | ("", d) => d.to_string(),
        (d, i) => format!("{d} {i}"),
    };
    format!("{} ({:?}, {})", info.name, info.backend, driver)
}

/// A wgpu instance over these APIs.
fn instance_for(backends: Backends) -> Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends;
    desc.flags = wgpu::InstanceFlags::from_build_config().with_env();
    Instance::new(desc)
}

/// Every adapter with compute shaders of this instance, best first.
fn enumerate(instance: &Instance) -> Vec<Adapter> {
    let mut adapters: Vec<Adapter> = pollster::block_on(instance.enumerate_adapters(Backends::all()))
        .into_iter()
        .filter(|a| a.get_downlevel_capabilities().flags.contains(DownlevelFlags::COMPUTE_SHADERS))
        .collect();
    adapters.sort_by_key(|a| rank(&a.get_info()));
    adapters
}

/// The usable adapters, best first (an adapter keeps what it needs of its instance): Vulkan, Metal and DX12 first, and
/// OpenGL only when those have none (probing GL/EGL is slow and noisy on headless machines).
/// `WGPU_BACKEND` (e.g. `vulkan`, `gl`) overrides the choice of APIs.
pub fn candidates() -> Vec<Adapter> {
    if let Some(backends) = Backends::from_env() {
        return enumerate(&instance_for(backends));
    }
    let adapters = enumerate(&instance_for(Backends::PRIMARY));
    if !adapters.is_empty() {
        return adapters;
    }
    enumerate(&instance_for(Backends::SECONDARY))
}

/// Infos of every usable adapter, best first (for messages and tests).
pub fn available() -> Vec<AdapterInfo> {
    candidates().iter().map(Adapter::get_info).collect()
}

/// Pick an adapter as described in the module docs.
pub fn select(name: Option<&str>, allow_software: bool) -> Result<Adapter, BackendError> {
    let all = candidates();
    if all.is_empty() {
        return Err(BackendError::NoAdapter(": no Vulkan, Metal, DX12 or GL adapter with compute shaders was found".into()));
    }
    let listing = || all.iter().map(|a| describe(&a.get_info())).collect::<Vec<_>>().join("; ");
    let wanted = name.map(str::to_lowercase);
    let pick = all.iter().find(|a| {
        let info = a.get_info();
        (allow_software || !is_software(&info)) && wanted.as_ref().is_none_or(|w| info.name.to_lowercase().contains(w))
    });
    match pick {
        Some(a) => Ok(a.clone()),
        None => Err(BackendError::NoAdapter(match (name, allow_software) {
            (Some(n), true) => format!(" matching {n:?} (adapters: {})", listing()),
            (Some(n), false) => format!(" matching {n:?} among hardware GPUs (adapters: {})", listing()),
            (None, _) => format!(": only software adapters, which were not allowed ({})", listing()),
        })),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(name: &str, device_type: DeviceType, backend: Backend) -> AdapterInfo {
        let mut i = AdapterInfo::new(device_type, backend);
        i.name = name.into();
        i.driver = "drv".into();
        i.driver_info = "1.0".into();
        i
    }

    #[test]
    fn ranks_discrete_then_integrated_then_software() {
        let mut v = [
            info("llvmpipe (LLVM 15.0.6, 256 bits)", DeviceType::Cpu, Backend::Vulkan),
            info("Intel UHD", DeviceType::IntegratedGpu, Backend::Vulkan),
            info("NVIDIA H100", DeviceType::DiscreteGpu, Backend::Gl),
            info("NVIDIA H100", DeviceType::DiscreteGpu, Backend::Vulkan),
            info("llvmpipe", DeviceType::Other, Backend::Gl),
        ];
        v.sort_by_key(rank);
        let order: Vec<(String, Backend)> = v.iter().map(|i| (i.name.clone(), i.backend)).collect();
        assert_eq!(order[0], ("NVIDIA H100".into(), Backend::Vulkan));
        assert_eq!(order[1], ("NVIDIA H100".into(), Backend::Gl));
        assert_eq!(order[2].0, "Intel UHD");
        assert!(is_software(&v[3]) && is_software(&v[4]));
        assert_eq!(v[3].backend, Backend::Vulkan);
    }

    #[test]
    fn describes_name_backend_and_driver() {
        let i = info("llvmpipe", DeviceType::Cpu, Backend::Vulkan);
        assert_eq!(describe(&i), "llvmpipe (Vulkan, drv 1.0)");
    }
}
