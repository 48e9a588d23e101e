//! `--device` resolution: `gpu` without hardware is a clear error; `software` gives lavapipe
//! on Vulkan; `cpu` needs no adapter; bad names list the valid ones.

mod common;

use rocp_gpu::backend::device::{self, DeviceChoice, DeviceKind};
use rocp_gpu::backend::Backend;

#[test]
fn gpu_without_hardware_is_a_clear_error() {
    let adapters = device::adapters();
    let has_hw = adapters.iter().any(|a| device::is_hardware(&a.get_info()));
    match device::resolve(DeviceChoice::Gpu) {
        Ok(DeviceKind::Wgpu(a)) => assert!(has_hw && device::is_hardware(&a.get_info())),
        Ok(DeviceKind::Cpu) => panic!("gpu must never resolve to the CPU backend"),
        Err(e) => {
            assert!(!has_hw, "a hardware adapter exists but gpu failed: {e}");
            let msg = e.to_string();
            assert!(msg.contains("no hardware GPU"), "{msg}");
            assert!(msg.contains("--device"), "the message should say what to use instead: {msg}");
        }
    }
    // The same holds with no adapters at all, whatever this machine has.
    let e = device::resolve_from(DeviceChoice::Gpu, Vec::new()).unwrap_err().to_string();
    assert!(e.contains("no hardware GPU") && e.contains("none"), "{e}");
    let e = device::resolve_from(DeviceChoice::Software, Vec::new()).unwrap_err().to_string();
    assert!(e.contains("mesa-vulkan-drivers"), "{e}");
    assert!(matches!(device::resolve_from(DeviceChoice::Auto, Vec::new()), Ok(DeviceKind::Cpu)));
}

#[test]
fn software_is_vulkan_lavapipe_and_works() {
    let be = common::software();
    let info = be.adapter_info();
    assert_eq!(info.device_type, wgpu::DeviceType::Cpu);
    assert_eq!(info.backend, wgpu::Backend::Vulkan);
    let t = be.from_host(&[1.0, 2.0], &[2]);
    assert_eq!(be.read(&t), vec![1.0, 2.0]);
}

#[test]
fn auto_prefers_hardware_else_cpu() {
    let has_hw = device::adapters().iter().any(|a| device::is_hardware(&a.get_info()));
    match device::resolve(DeviceChoice::Auto).unwrap() {
        DeviceKind::Cpu => assert!(!has_hw),
        DeviceKind::Wgpu(a) => assert!(device::is_hardware(&a.get_info())),
    }
    assert!(matches!(device::resolve(DeviceChoice::Cpu).unwrap(), DeviceKind::Cpu));
}

#[test]
fn device_names_parse_or_list_choices() {
    for (s, c) in [
        ("auto", DeviceChoice::Auto),
        ("gpu", DeviceChoice::Gpu),
        ("cpu", DeviceChoice::Cpu),
        ("software", DeviceChoice::Software),
    ] {
        assert_eq!(s.parse::<DeviceChoice>().unwrap(), c);
        assert_eq!(c.to_string(), s);
    }
    let e = "cuda".parse::<DeviceChoice>().unwrap_err().to_string();
    assert!(e.contains("cuda") && e.contains("auto, gpu, cpu, software"), "{e}");
}
