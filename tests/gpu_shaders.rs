//! The shaders against naga (the version wgpu itself uses), no GPU needed:
//! every shader module (`shaders/prelude.wgsl`, then the kernel's file, as
//! `forcing::gpu::kernels` builds it) parses and validates, so a shader
//! error fails here with its file and line instead of as a panic inside
//! pipeline creation; every row of the kernel table names an entry point of
//! its module with the row's workgroup width and bindings that cover what
//! the entry point uses (a module's entry points may bind different sets,
//! two variables sharing a number when no entry point uses both); and
//! every Rust mirror of a WGSL struct (`forcing::gpu::params`) has the size,
//! alignment, field names, offsets and scalar types that naga's `Layouter`
//! computes for the WGSL struct of the same name.

use forcing::gpu::kernels::{KernelDef, Shader, Slot, KERNELS, PRELUDE_FILE};
use forcing::gpu::params::{Layout, Scalar, PRELUDE_STRUCTS};
use naga::proc::Layouter;
use naga::valid::ModuleInfo;
use naga::{AddressSpace, Handle, Module, StorageAccess, Type, TypeInner};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn shader_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

/// The table's shader files, each once, in table order.
fn shaders() -> Vec<Shader> {
    let mut out: Vec<Shader> = Vec::new();
    for k in KERNELS {
        if !out.iter().any(|s| s.file == k.shader.file) {
            out.push(k.shader);
        }
    }
    out
}

/// A module parsed and validated (with what each function uses), or
/// naga's report.
fn parse(shader: &Shader) -> Result<(Module, ModuleInfo), String> {
    let prelude = std::fs::read_to_string(shader_dir().join(PRELUDE_FILE)).unwrap();
    let shown = format!(
        "shaders/{} (after the {} lines of {PRELUDE_FILE})",
        shader.file,
        prelude.lines().count()
    );
    let module = naga::front::wgsl::parse_str(shader.source)
        .map_err(|e| e.emit_to_string_with_path(shader.source, &shown))?;
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    );
    let info = v
        .validate(&module)
        .map_err(|e| e.emit_to_string_with_path(shader.source, &shown))?;
    Ok((module, info))
}

fn parsed() -> Vec<(Shader, Module, ModuleInfo)> {
    shaders()
        .into_iter()
        .map(|s| {
            let (m, info) = parse(&s).unwrap_or_else(|e| panic!("{e}"));
            (s, m, info)
        })
        .collect()
}

fn layouter(module: &Module) -> Layouter {
    let mut l = Layouter::default();
    l.update(module.to_ctx()).expect("naga lays out every type");
    l
}

#[test]
fn gpu_shaders_validate_with_naga() {
    // Every WGSL file on disk is the prelude or a file of the table, so a
    // shader left out of the table cannot silently skip this check.
    let mut on_disk: BTreeSet<String> = std::fs::read_dir(shader_dir())
        .expect("shaders/ exists")
        .map(|e| e.expect("readable entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "wgsl"))
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert!(
        on_disk.remove(PRELUDE_FILE),
        "shaders/{PRELUDE_FILE} is missing"
    );
    let in_table: BTreeSet<String> = shaders().iter().map(|s| s.file.to_string()).collect();
    assert_eq!(on_disk, in_table, "shaders/ and the kernel table");
    let failures: Vec<String> = shaders().iter().filter_map(|s| parse(s).err()).collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The name of a type, or of its element type for a runtime-sized array.
fn type_name(module: &Module, ty: Handle<Type>) -> String {
    let t = &module.types[ty];
    match &t.inner {
        TypeInner::Array { base, .. } => format!("array<{}>", type_name(module, *base)),
        _ => t.name.clone().unwrap_or_else(|| format!("{:?}", t.inner)),
    }
}

/// Where a row of the table disagrees with its module: every variable the
/// entry point uses must be bound by the row with the row's address space
/// and type, and every binding of the row must be declared so in the module.
fn kernel_errors(k: &KernelDef, module: &Module, info: &ModuleInfo) -> Vec<String> {
    let mut errors = Vec::new();
    let at = |what: String| format!("{} ({}, {}): {what}", k.name, k.shader.file, k.entry);
    let entry = module.entry_points.iter().position(|e| e.name == k.entry);
    match entry.map(|i| &module.entry_points[i]) {
        None => errors.push(at("no such entry point".into())),
        Some(e) => {
            if e.stage != naga::ShaderStage::Compute {
                errors.push(at(format!("stage {:?}", e.stage)));
            }
            if e.workgroup_size[0] != k.width {
                errors.push(at(format!(
                    "workgroup size {:?}, the table says width {}",
                    e.workgroup_size, k.width
                )));
            }
        }
    }
    // (binding, address space, type name, used by the entry point).
    let mut bound: Vec<(u32, AddressSpace, String, bool)> = Vec::new();
    for (h, g) in module.global_variables.iter() {
        let Some(b) = &g.binding else { continue };
        if b.group != 0 {
            errors.push(at(format!("binding in group {}", b.group)));
        }
        let used = entry.is_some_and(|i| !info.get_entry_point(i)[h].is_empty());
        bound.push((b.binding, g.space, type_name(module, g.ty), used));
    }
    bound.sort_by_key(|b| b.0);
    // (binding, address space, type name) as the table says them.
    let uniform = AddressSpace::Uniform;
    let read = AddressSpace::Storage {
        access: StorageAccess::LOAD,
    };
    let write = AddressSpace::Storage {
        access: StorageAccess::LOAD | StorageAccess::STORE,
    };
    let mut want = vec![(0, uniform, Some(k.params.name.to_string()))];
    want.extend(k.slots.iter().enumerate().map(|(i, s)| {
        let (space, ty) = match s {
            Slot::Step => (uniform, Some("Step".to_string())),
            Slot::Read => (read, None),
            Slot::Write => (write, None),
        };
        (i as u32 + 1, space, ty)
    }));
    let fits = |b: &(u32, AddressSpace, String, bool), w: &(u32, AddressSpace, Option<String>)| {
        b.0 == w.0 && b.1 == w.1 && w.2.as_ref().is_none_or(|name| *name == b.2)
    };
    for b in bound.iter().filter(|b| b.3) {
        if !want.iter().any(|w| fits(b, w)) {
            errors.push(at(format!(
                "uses binding {b:?}, the table says {want:?} (None: any type)"
            )));
        }
    }
    for w in &want {
        if !bound.iter().any(|b| fits(b, w)) {
            errors.push(at(format!(
                "the table's binding {w:?} is not in the module, which has {bound:?}"
            )));
        }
    }
    errors
}

#[test]
fn gpu_kernel_table_matches_the_wgsl() {
    let modules = parsed();
    let mut errors = Vec::new();
    for k in KERNELS {
        let (_, module, info) = modules
            .iter()
            .find(|(s, _, _)| s.file == k.shader.file)
            .expect("every file of the table is parsed");
        errors.extend(kernel_errors(k, module, info));
    }
    let names: BTreeSet<&str> = KERNELS.iter().map(|k| k.name).collect();
    assert_eq!(names.len(), KERNELS.len(), "kernel names are unique");
    assert!(errors.is_empty(), "{}", errors.join("\n"));
}

/// Where a Rust mirror's layout differs from the WGSL struct `ty`.
fn layout_errors(
    rust: &Layout,
    module: &Module,
    layouter: &Layouter,
    ty: Handle<Type>,
) -> Vec<String> {
    let mut errors = Vec::new();
    let TypeInner::Struct { members, .. } = &module.types[ty].inner else {
        return vec![format!("{}: not a struct in WGSL", rust.name)];
    };
    let wgsl = layouter[ty];
    let wgsl_align = wgsl.alignment.round_up(1) as usize;
    if (wgsl.size as usize, wgsl_align) != (rust.size, rust.align) {
        errors.push(format!(
            "{}: WGSL size {} align {wgsl_align}, Rust size {} align {}",
            rust.name, wgsl.size, rust.size, rust.align
        ));
    }
    let scalar = |h: Handle<Type>| match module.types[h].inner {
        TypeInner::Scalar(naga::Scalar {
            kind: naga::ScalarKind::Uint,
            width: 4,
        }) => Some(Scalar::U32),
        TypeInner::Scalar(naga::Scalar {
            kind: naga::ScalarKind::Float,
            width: 4,
        }) => Some(Scalar::F32),
        _ => None,
    };
    let have: Vec<(String, usize, Option<Scalar>)> = members
        .iter()
        .map(|m| {
            let name = m.name.clone().unwrap_or_default();
            (name, m.offset as usize, scalar(m.ty))
        })
        .collect();
    let want: Vec<(String, usize, Option<Scalar>)> = rust
        .fields
        .iter()
        .map(|f| (f.name.to_string(), f.offset, Some(f.scalar)))
        .collect();
    if have != want {
        errors.push(format!(
            "{}: WGSL fields {have:?}, Rust fields {want:?}",
            rust.name
        ));
    }
    errors
}

/// The struct named `name` in `module`, if it has one.
fn find_struct(module: &Module, name: &str) -> Option<Handle<Type>> {
    module
        .types
        .iter()
        .find(|(_, t)| {
            t.name.as_deref() == Some(name) && matches!(t.inner, TypeInner::Struct { .. })
        })
        .map(|(h, _)| h)
}

/// Every Rust mirror: the table's parameter blocks and the prelude's structs.
fn mirrors() -> Vec<Layout> {
    let mut out: Vec<Layout> = Vec::new();
    for l in KERNELS.iter().map(|k| k.params).chain(PRELUDE_STRUCTS) {
        if !out.iter().any(|o| o.name == l.name) {
            out.push(l);
        }
    }
    out
}

#[test]
fn gpu_param_structs_match_the_wgsl_layout() {
    let modules = parsed();
    let mut errors = Vec::new();
    for rust in mirrors() {
        let mut seen = false;
        for (shader, module, _) in &modules {
            let Some(ty) = find_struct(module, rust.name) else {
                continue;
            };
            seen = true;
            let layouter = layouter(module);
            errors.extend(
                layout_errors(&rust, module, &layouter, ty)
                    .into_iter()
                    .map(|e| format!("{}: {e}", shader.file)),
            );
        }
        if !seen {
            errors.push(format!("{}: no WGSL struct of that name", rust.name));
        }
    }
    assert!(errors.is_empty(), "{}", errors.join("\n"));
}

/// The layout check itself fails on a mirror whose fields are out of place:
/// two fields swapped, a field missing, a wrong scalar type, a wrong size.
#[test]
fn gpu_layout_check_catches_mismatches() {
    let modules = parsed();
    let (_, module, _) = &modules[0];
    let layouter = layouter(module);
    let step = PRELUDE_STRUCTS
        .iter()
        .find(|l| l.name == "Step")
        .expect("the prelude has Step");
    let ty = find_struct(module, "Step").expect("every module has the prelude");
    assert!(layout_errors(step, module, &layouter, ty).is_empty());
    let mut swapped = step.fields.to_vec();
    let (a, b) = (swapped[0].offset, swapped[1].offset);
    swapped[0].offset = b;
    swapped[1].offset = a;
    let mut retyped = step.fields.to_vec();
    retyped[4].scalar = Scalar::U32;
    let short = &step.fields[..step.fields.len() - 1];
    for (fields, size) in [
        (swapped.as_slice(), step.size),
        (retyped.as_slice(), step.size),
        (short, step.size),
        (step.fields, step.size + 4),
    ] {
        let wrong = Layout {
            fields: fields.to_vec().leak(),
            size,
            ..*step
        };
        assert!(
            !layout_errors(&wrong, module, &layouter, ty).is_empty(),
            "{wrong:?} passed"
        );
    }
}
