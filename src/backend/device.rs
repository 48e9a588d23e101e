//! Choosing where the math runs: `--device auto|gpu|cpu|software`.
//!
//! - `auto`: a discrete GPU, else an integrated one, else the native CPU backend (a software
//!   adapter such as lavapipe is slower than native code, see BENCHMARKS.md);
//! - `gpu`: a hardware adapter or a clear error;
//! - `software`: the software Vulkan adapter (Mesa lavapipe), which CI uses to test the kernels;
//! - `cpu`: the native CPU backend, no wgpu at all.

use std::fmt;
use std::str::FromStr;

use anyhow::{anyhow, bail, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Auto,
    Gpu,
    Cpu,
    Software,
}

pub const DEVICE_CHOICES: &str = "auto, gpu, cpu, software";

impl FromStr for DeviceChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(DeviceChoice::Auto),
            "gpu" => Ok(DeviceChoice::Gpu),
            "cpu" => Ok(DeviceChoice::Cpu),
            "software" => Ok(DeviceChoice::Software),
            other => bail!("unknown device '{other}'; valid devices: {DEVICE_CHOICES}"),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DeviceChoice::Auto => "auto",
            DeviceChoice::Gpu => "gpu",
            DeviceChoice::Cpu => "cpu",
            DeviceChoice::Software => "software",
        })
    }
}

/// What a choice resolved to.
#[derive(Debug)]
pub enum DeviceKind {
    Cpu,
    Wgpu(wgpu::Adapter),
}

/// The wgpu instance we use everywhere: Vulkan, Metal and DX12 only. GL is excluded on purpose
/// because wgpu silently falls back to it when the Vulkan driver is missing. `WGPU_BACKEND`
/// from the environment is honoured.
pub fn instance() -> wgpu::Instance {
    quiet_xdg_runtime_dir();
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if std::env::var_os("WGPU_BACKEND").is_none() {
        desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    }
    wgpu::Instance::new(desc)
}

/// Mesa's Vulkan loader prints "XDG_RUNTIME_DIR is invalid" six times per instance when the
/// variable is unset (CI, containers). Point it at a private temporary folder instead.
fn quiet_xdg_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("rocp-gpu-xdg-{}", unsafe_uid()));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        // SAFETY: called before any thread of ours reads the environment (instance creation
        // happens at start-up, before worker threads exist).
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}

fn unsafe_uid() -> String {
    std::env::var("USER").unwrap_or_else(|_| "user".into())
}

/// Every adapter wgpu can see on the enabled backends.
pub fn adapters() -> Vec<wgpu::Adapter> {
    pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()))
}

fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

pub fn is_hardware(info: &wgpu::AdapterInfo) -> bool {
    info.device_type != wgpu::DeviceType::Cpu
}

const NO_VULKAN_HINT: &str = "no Vulkan software adapter found. On Debian/Ubuntu install Mesa's lavapipe driver: \
     `apt-get install -y mesa-vulkan-drivers libvulkan1` (or use --device cpu)";

/// Resolve a device choice against the adapters present.
pub fn resolve(choice: DeviceChoice) -> Result<DeviceKind> {
    resolve_from(choice, adapters())
}

pub fn resolve_from(choice: DeviceChoice, mut list: Vec<wgpu::Adapter>) -> Result<DeviceKind> {
    list.sort_by_key(|a| rank(a.get_info().device_type));
    let hardware = list.iter().find(|a| is_hardware(&a.get_info())).cloned();
    match choice {
        DeviceChoice::Cpu => Ok(DeviceKind::Cpu),
        DeviceChoice::Auto => Ok(hardware.map(DeviceKind::Wgpu).unwrap_or(DeviceKind::Cpu)),
        DeviceChoice::Gpu => hardware.map(DeviceKind::Wgpu).ok_or_else(|| {
            let seen: Vec<String> = list.iter().map(|a| describe_adapter(&a.get_info())).collect();
            anyhow!(
                "--device gpu: no hardware GPU adapter found (adapters seen: {}). \
                 Use --device auto or cpu to run on the CPU, or software for the lavapipe adapter",
                if seen.is_empty() { "none".to_string() } else { seen.join("; ") }
            )
        }),
        DeviceChoice::Software => list
            .into_iter()
            .find(|a| {
                let i = a.get_info();
                i.device_type == wgpu::DeviceType::Cpu && i.backend == wgpu::Backend::Vulkan
            })
            .map(DeviceKind::Wgpu)
            .ok_or_else(|| anyhow!(NO_VULKAN_HINT)),
    }
}

pub fn describe_adapter(i: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?}, driver {} {})", i.name, i.backend, i.device_type, i.driver, i.driver_info)
}
