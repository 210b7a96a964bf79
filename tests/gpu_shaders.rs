//! Every WGSL file in `shaders/` parses and validates with naga (the version
//! wgpu itself uses), so a shader error fails here with its file and line
//! instead of as a panic inside pipeline creation. Needs no GPU.

use std::path::Path;

#[test]
fn gpu_shaders_validate_with_naga() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("shaders/ exists")
        .map(|e| e.expect("readable entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "wgsl"))
        .collect();
    files.sort();
    // One file per kernel family; a missing file would silently shrink the check.
    let names: Vec<_> = files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for expected in forcing::gpu::SHADER_FILES {
        assert!(
            names.iter().any(|n| n == expected),
            "shaders/{expected} is missing"
        );
    }
    let mut failures = Vec::new();
    for path in &files {
        let src = std::fs::read_to_string(path).unwrap();
        let shown = path.display().to_string();
        let module = match naga::front::wgsl::parse_str(&src) {
            Ok(m) => m,
            Err(e) => {
                failures.push(e.emit_to_string_with_path(&src, &shown));
                continue;
            }
        };
        let mut v = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        );
        if let Err(e) = v.validate(&module) {
            failures.push(e.emit_to_string_with_path(&src, &shown));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
