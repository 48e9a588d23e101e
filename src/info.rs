//! `rocp-gpu info`: every adapter wgpu sees, and what `--device auto` picks.

use crate::backend::device::{self, DeviceChoice, DeviceKind};

pub fn report() -> String {
    let mut s = String::new();
    let adapters = device::adapters();
    if adapters.is_empty() {
        s += "No wgpu adapters (Vulkan/Metal/DX12). For the software Vulkan adapter on Debian: apt-get install -y mesa-vulkan-drivers libvulkan1\n";
    }
    for (i, a) in adapters.iter().enumerate() {
        let info = a.get_info();
        let l = a.limits();
        let f = a.features();
        s += &format!("adapter {i}: {}\n", info.name);
        s += &format!(
            "  backend {:?}, type {:?}, vendor {:#06x}, device {:#06x}\n",
            info.backend, info.device_type, info.vendor, info.device
        );
        s += &format!("  driver {} ({})\n", info.driver, info.driver_info);
        s += &format!(
            "  limits: workgroup {}x{}x{}, {} invocations, {} B shared, storage binding {} MiB, buffer {} MiB, {} storage buffers/stage, push constants {} B\n",
            l.max_compute_workgroup_size_x,
            l.max_compute_workgroup_size_y,
            l.max_compute_workgroup_size_z,
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroup_storage_size,
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20,
            l.max_storage_buffers_per_shader_stage,
            l.max_immediate_size
        );
        let interesting = [
            ("IMMEDIATES", wgpu::Features::IMMEDIATES),
            ("SUBGROUP", wgpu::Features::SUBGROUP),
            ("SHADER_F16", wgpu::Features::SHADER_F16),
            ("SHADER_F64", wgpu::Features::SHADER_F64),
            ("SHADER_FLOAT32_ATOMIC", wgpu::Features::SHADER_FLOAT32_ATOMIC),
            ("TIMESTAMP_QUERY", wgpu::Features::TIMESTAMP_QUERY),
            ("PIPELINE_CACHE", wgpu::Features::PIPELINE_CACHE),
        ];
        let have: Vec<&str> = interesting.iter().filter(|(_, x)| f.contains(*x)).map(|(n, _)| *n).collect();
        s += &format!("  features: {}\n", have.join(" "));
    }
    s += &match device::resolve_from(DeviceChoice::Auto, adapters) {
        Ok(DeviceKind::Cpu) => format!(
            "--device auto picks: the native CPU backend ({})\n",
            crate::backend::cpu::CpuBackend::<f32>::new().describe_static()
        ),
        Ok(DeviceKind::Wgpu(a)) => format!("--device auto picks: {}\n", device::describe_adapter(&a.get_info())),
        Err(e) => format!("--device auto: {e}\n"),
    };
    s
}
