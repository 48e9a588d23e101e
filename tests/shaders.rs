//! naga parses and validates every WGSL file (no device needed).

use rocp_gpu::backend::gpu::SHADERS;

#[test]
fn every_shader_file_is_listed() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut on_disk: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".wgsl"))
        .collect();
    on_disk.sort();
    // common.wgsl is the prelude of every listed file
    let mut listed: Vec<String> = SHADERS.iter().map(|(n, _)| n.to_string()).chain(["common.wgsl".into()]).collect();
    listed.sort();
    assert_eq!(on_disk, listed, "shaders/ and backend::gpu::SHADERS must list the same files");
}

#[test]
fn naga_validates_every_shader() {
    for (name, src) in SHADERS {
        let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::IMMEDIATES)
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        assert!(!module.entry_points.is_empty(), "{name} has no entry point");
    }
}
