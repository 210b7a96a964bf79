//! The kernel table: every compute kernel as one row (shader, entry point,
//! parameter block, threads per workgroup, bindings), from which the
//! pipelines and their bind group layouts are made. A new kernel is one row
//! plus its parameter struct in `params.rs`. The table is public so that
//! `tests/gpu_shaders.rs` can check every row against its WGSL.

use super::params::{FusionParams, JobParams, Layout, MatmulParams, Mirror, PoolParams};
use std::marker::PhantomData;

/// A WGSL file of `shaders/`, embedded at build time with the prelude in
/// front (WGSL has no #include).
#[derive(Clone, Copy, Debug)]
pub struct Shader {
    pub file: &'static str,
    /// The module's source: `prelude.wgsl`, then the file.
    pub source: &'static str,
}

/// The file every shader module starts with.
pub const PRELUDE_FILE: &str = "prelude.wgsl";

macro_rules! shader {
    ($file:literal) => {
        Shader {
            file: $file,
            source: concat!(
                include_str!("../../shaders/prelude.wgsl"),
                include_str!(concat!("../../shaders/", $file))
            ),
        }
    };
}

/// What a binding after the parameter block (binding 0, a uniform) is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    /// One prelude `Step` record per sampling step, a uniform bound at a
    /// dynamic offset.
    Step,
    /// A read-only storage buffer.
    Read,
    /// A read-write storage buffer.
    Write,
}

/// One row of the kernel table.
#[derive(Clone, Copy, Debug)]
pub struct KernelDef {
    pub name: &'static str,
    pub shader: Shader,
    pub entry: &'static str,
    /// The parameter block at binding 0.
    pub params: Layout,
    /// Threads per workgroup along x (the shader's `@workgroup_size`), for
    /// the element-wise grid helper.
    pub width: u32,
    /// Bindings 1, 2, … in order.
    pub slots: &'static [Slot],
}

/// A kernel of the table whose parameter block is `P`, so a dispatch can
/// only be given a block of the right type.
pub(crate) struct KernelRef<P> {
    pub index: usize,
    params: PhantomData<fn() -> P>,
}

impl<P> Clone for KernelRef<P> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<P> Copy for KernelRef<P> {}

impl<P: Mirror> KernelRef<P> {
    const fn new(index: usize) -> Self {
        KernelRef {
            index,
            params: PhantomData,
        }
    }

    pub fn def(self) -> &'static KernelDef {
        &KERNELS[self.index]
    }
}

/// The table: `NAME: "file.wgsl", "entry", Params, width, [slots];`
/// defines the typed `KernelRef` `NAME` and its row of `KERNELS`.
macro_rules! kernels {
    ($($id:ident: $file:literal, $entry:literal, $params:ty, $width:literal, [$($slot:ident),*];)*) => {
        // The rows' positions; variants named as the kernels' constants.
        #[allow(non_camel_case_types, clippy::upper_case_acronyms)]
        enum Index {
            $($id,)*
        }

        $(pub(crate) const $id: KernelRef<$params> = KernelRef::new(Index::$id as usize);)*

        /// Every kernel, in `KernelRef` index order.
        pub const KERNELS: &[KernelDef] = &[$(KernelDef {
            name: stringify!($id),
            shader: shader!($file),
            entry: $entry,
            params: <$params as Mirror>::LAYOUT,
            width: $width,
            slots: &[$(Slot::$slot),*],
        },)*];
    };
}

kernels! {
    // matmul.wgsl: weights, x, y, then per entry point: step, codes, cond,
    // column map, level embeddings, window (embed); step, codes, feature
    // modalities, z (ddim).
    MATMUL: "matmul.wgsl", "main", MatmulParams, 16, [Read, Read, Write];
    EMBED: "matmul.wgsl", "embed", MatmulParams, 16, [Read, Read, Write, Step, Read, Read, Read, Read, Read];
    ATTENTION: "matmul.wgsl", "attention", MatmulParams, 16, [Read, Read, Write];
    DDIM: "matmul.wgsl", "ddim", MatmulParams, 16, [Read, Read, Write, Step, Read, Read, Read];
    NOISE: "noise.wgsl", "main", JobParams, 256, [Read, Read, Read, Read, Read, Write, Write];
    KL: "kl.wgsl", "kl", JobParams, 256, [Read, Read, Read, Read, Read, Read, Write, Write];
    ACCUMULATE: "kl.wgsl", "accumulate", JobParams, 256, [Read, Read, Read, Read, Read, Read, Write, Write];
    POOL: "pointnet.wgsl", "main", PoolParams, 64, [Read, Read, Write];
    // fusion.wgsl: step, codes, cond, sense modalities, level table, c, c̄,
    // z, u (every entry point binds the same set).
    CONTEXT: "fusion.wgsl", "context", FusionParams, 64, [Step, Read, Read, Read, Read, Read, Write, Write, Write];
    ANCHOR: "fusion.wgsl", "anchor", FusionParams, 64, [Step, Read, Read, Read, Read, Read, Write, Write, Write];
    FUSE: "fusion.wgsl", "fuse", FusionParams, 64, [Step, Read, Read, Read, Read, Read, Write, Write, Write];
}

/// A compute pipeline with its explicit bind group layout.
pub(crate) struct Kernel {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub def: &'static KernelDef,
}

/// Every pipeline of the table, in its order; one shader module per file.
pub(crate) fn build(device: &wgpu::Device) -> Vec<Kernel> {
    let mut modules: Vec<(&str, wgpu::ShaderModule)> = Vec::new();
    KERNELS
        .iter()
        .map(|def| {
            let file = def.shader.file;
            let module = match modules.iter().position(|(f, _)| *f == file) {
                Some(i) => modules[i].1.clone(),
                None => {
                    let m = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(file),
                        source: wgpu::ShaderSource::Wgsl(def.shader.source.into()),
                    });
                    modules.push((file, m.clone()));
                    m
                }
            };
            pipeline(device, def, &module)
        })
        .collect()
}

fn pipeline(device: &wgpu::Device, def: &'static KernelDef, module: &wgpu::ShaderModule) -> Kernel {
    let buffer = |binding: usize, ty, has_dynamic_offset| wgpu::BindGroupLayoutEntry {
        binding: binding as u32,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset,
            min_binding_size: None,
        },
        count: None,
    };
    let mut entries = vec![buffer(0, wgpu::BufferBindingType::Uniform, false)];
    entries.extend(def.slots.iter().enumerate().map(|(i, s)| match s {
        Slot::Step => buffer(i + 1, wgpu::BufferBindingType::Uniform, true),
        Slot::Read => buffer(
            i + 1,
            wgpu::BufferBindingType::Storage { read_only: true },
            false,
        ),
        Slot::Write => buffer(
            i + 1,
            wgpu::BufferBindingType::Storage { read_only: false },
            false,
        ),
    }));
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(def.name),
        entries: &entries,
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(def.name),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(def.name),
        layout: Some(&pl),
        module,
        entry_point: Some(def.entry),
        compilation_options: Default::default(),
        cache: None,
    });
    Kernel {
        pipeline,
        layout,
        def,
    }
}
