//! The GPU backend through wgpu: WGSL kernels from `shaders/` (embedded at
//! build time), one device context shared by the denoiser and the PointNet
//! encoder, and small helpers that create buffers and bind groups. Design
//! notes (dispatch counts, buffer reuse, environment variables) are in
//! `docs/gpu.md`.
//!
//! - `kernels`: the kernel table (shader, entry point, parameter block,
//!   bindings of every kernel) and the pipelines made from it;
//! - `params`: the parameter blocks and shared structs, mirrors of the WGSL;
//! - `denoiser`: the engine (plans per shape, sampling, anomaly sweeps);
//! - `net`: what one forward records (a denoiser, or an FDP model's two trunks);
//! - `trunk`: the embedding, blocks and head of one transformer trunk;
//! - `fusion`: the fused-sense front-end of SPEC §9 (inference only);
//! - `pointnet`, `image`: the point cloud and image tokenizers' encoders;
//! - `tables`: the lookup tables the kernels read (modality of each feature,
//!   modality spans);
//! - `ops`: single kernels for the tests.

mod denoiser;
mod fusion;
mod image;
pub mod kernels;
mod net;
pub mod ops;
pub mod params;
mod pointnet;
mod tables;
mod trunk;

pub use denoiser::GpuDenoiser;
pub use image::GpuImageEncoder;
pub use params::StepCoeffs;
pub use pointnet::GpuPointNet;

use crate::bail;
use crate::error::Result;
use kernels::{Kernel, KernelRef, Slot};
use params::{MatmulParams, Mirror};
use std::marker::PhantomData;
use std::sync::Arc;
use wgpu::util::DeviceExt;

/// Set to 1 to let `--device auto` use a software adapter (lavapipe,
/// SwiftShader, WARP); `--device gpu` always may.
pub const ALLOW_SOFTWARE_ENV: &str = "FORCING_GPU_ALLOW_SOFTWARE";

/// The longest window the fused attention kernel takes (its T×T scores live
/// in workgroup memory beside the product's tiles; `matmul.wgsl`, MAX_T).
pub const MAX_STEPS: usize = 48;

/// Bytes of one prelude `Step` record.
const STEP_BYTES: u64 = std::mem::size_of::<StepCoeffs>() as u64;

/// An open device with every pipeline built.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    /// The pipelines of `kernels::KERNELS`, in its order.
    kernels: Vec<Kernel>,
    /// Stride of `Step` records: the device's dynamic uniform offset alignment.
    step_stride: u64,
}

fn is_software(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu
}

/// Hardware first: discrete, integrated, virtual, other, then software.
fn rank(info: &wgpu::AdapterInfo) -> u8 {
    match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Whether the environment lets `auto` take a software adapter.
pub fn software_allowed_by_env() -> bool {
    std::env::var(ALLOW_SOFTWARE_ENV).is_ok_and(|v| v == "1")
}

impl Gpu {
    /// Opens the best adapter; software adapters only with `allow_software`.
    pub fn open(allow_software: bool) -> Result<Arc<Gpu>> {
        quiet_device_select();
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let seen: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
        adapters.retain(|a| allow_software || !is_software(&a.get_info()));
        adapters.sort_by_key(|a| rank(&a.get_info()));
        let Some(adapter) = adapters.into_iter().next() else {
            if seen.is_empty() {
                bail!("no GPU adapter found (no Vulkan, Metal or DX12 device; on Linux install a driver, e.g. mesa-vulkan-drivers)");
            }
            bail!(
                "no hardware GPU adapter found (only software: {}); pass --device gpu or set {ALLOW_SOFTWARE_ENV}=1 to use it",
                seen.join(", ")
            );
        };
        let info = adapter.get_info();
        // The adapter's own limits: large sweeps need more than the
        // WebGPU defaults' 128 MiB per storage binding.
        let limits = adapter.limits();
        ensure_limits(&limits, &info)?;
        let desc = wgpu::DeviceDescriptor {
            label: Some("forcing"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        };
        let (device, queue) = match pollster::block_on(adapter.request_device(&desc)) {
            Ok(dq) => dq,
            Err(e) => bail!("cannot open GPU '{}': {e}", info.name),
        };
        let align = limits.min_uniform_buffer_offset_alignment as u64;
        let step_stride = STEP_BYTES.div_ceil(align) * align;
        let kernels = kernels::build(&device);
        Ok(Arc::new(Gpu {
            device,
            queue,
            info,
            kernels,
            step_stride,
        }))
    }

    /// "NVIDIA H100 (Vulkan, discrete)", "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, software)".
    pub fn name(&self) -> String {
        let kind = match self.info.device_type {
            wgpu::DeviceType::DiscreteGpu => "discrete",
            wgpu::DeviceType::IntegratedGpu => "integrated",
            wgpu::DeviceType::VirtualGpu => "virtual",
            wgpu::DeviceType::Other => "other",
            wgpu::DeviceType::Cpu => "software",
        };
        format!("{} ({:?}, {kind})", self.info.name, self.info.backend)
    }

    pub fn is_software(&self) -> bool {
        is_software(&self.info)
    }

    fn max_binding(&self) -> u64 {
        let l = self.device.limits();
        l.max_storage_buffer_binding_size.min(l.max_buffer_size)
    }

    /// Fails with one line when a buffer of `bytes` cannot be bound.
    fn check_size(&self, what: &str, bytes: u64) -> Result<()> {
        if bytes > self.max_binding() {
            bail!(
                "{what} needs a {} MiB GPU buffer; '{}' binds at most {} MiB (use a smaller batch or --device cpu)",
                bytes >> 20,
                self.info.name,
                self.max_binding() >> 20
            );
        }
        Ok(())
    }

    /// A storage buffer holding `data` (at least 16 bytes: empty bindings are invalid).
    fn upload(&self, label: &str, data: &[u8]) -> wgpu::Buffer {
        let mut bytes = data.to_vec();
        bytes.resize(data.len().max(16).next_multiple_of(4), 0);
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &bytes,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_DST
                    | wgpu::BufferUsages::COPY_SRC,
            })
    }

    /// An uninitialised storage buffer of `floats` 4-byte values.
    fn scratch(&self, label: &str, floats: usize) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: (floats.max(4) * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    /// A uniform buffer holding `value` (a `Step` record).
    fn uniform<T: bytemuck::Pod>(&self, label: &str, value: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::bytes_of(value),
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            })
    }

    /// A kernel's parameter block holding `params`.
    fn params<P: Mirror>(&self, params: &P) -> ParamBlock<P> {
        ParamBlock {
            buffer: self.uniform(P::LAYOUT.name, params),
            params: PhantomData,
        }
    }

    /// Replaces the contents of `block`, ordered before the next submission.
    fn write_params<P: Mirror>(&self, block: &ParamBlock<P>, params: &P) {
        self.queue
            .write_buffer(&block.buffer, 0, bytemuck::bytes_of(params));
    }

    /// A buffer the host maps to read results.
    fn staging(&self, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// A bind group for `kernel`: its parameter block, then `buffers` in
    /// binding order.
    fn bind(
        &self,
        kernel: &Kernel,
        params: &wgpu::Buffer,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        assert_eq!(
            buffers.len(),
            kernel.def.slots.len(),
            "bindings of a kernel"
        );
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        entries.extend(
            buffers
                .iter()
                .zip(kernel.def.slots)
                .enumerate()
                .map(|(i, (b, slot))| wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: if *slot == Slot::Step {
                        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: b,
                            offset: 0,
                            size: wgpu::BufferSize::new(STEP_BYTES),
                        })
                    } else {
                        b.as_entire_binding()
                    },
                }),
        );
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &kernel.layout,
            entries: &entries,
        })
    }

    /// Copies `bytes` of `src` into `staging` and waits for the queue; then
    /// returns the staged bytes. The only host–device synchronisation point.
    fn finish_and_read(
        &self,
        mut enc: wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        staging: &wgpu::Buffer,
        bytes: u64,
    ) -> Result<Vec<u8>> {
        enc.copy_buffer_to_buffer(src, 0, staging, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        if let Err(e) = self.device.poll(wgpu::PollType::wait_indefinitely()) {
            bail!(
                "GPU '{}' failed while waiting for results: {e}",
                self.info.name
            );
        }
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("GPU '{}': reading results back failed: {e}", self.info.name),
            Err(_) => bail!("GPU '{}': the result mapping was dropped", self.info.name),
        }
        let out = match slice.get_mapped_range() {
            Ok(view) => view.to_vec(),
            Err(e) => bail!("GPU '{}': reading results back failed: {e}", self.info.name),
        };
        staging.unmap();
        Ok(out)
    }

    fn encoder(&self) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
    }
}

/// Mesa's implicit `VK_LAYER_MESA_device_select` layer (installed with
/// mesa-vulkan-drivers) connects to Wayland/X11 to find a default device and
/// prints "error: XDG_RUNTIME_DIR is invalid" on stderr on headless machines,
/// breaking the CLI's one-line errors. We rank adapters ourselves, so the
/// layer is switched off (its documented `NODEVICE_SELECT=1`) unless the
/// user set the variable. Done once, before the first Vulkan instance
/// exists, so no Vulkan thread reads the environment meanwhile.
fn quiet_device_select() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("NODEVICE_SELECT").is_none() {
            std::env::set_var("NODEVICE_SELECT", "1");
        }
    });
}

fn ensure_limits(l: &wgpu::Limits, info: &wgpu::AdapterInfo) -> Result<()> {
    // kl.wgsl, fusion.wgsl and matmul.wgsl's embed bind 8 storage buffers; matmul.wgsl's
    // attention keeps its tiles, row statistics and 48² scores in 15 616 bytes of workgroup
    // memory (WebGPU's default is 16 KiB) and runs 256 threads per workgroup.
    if l.max_storage_buffers_per_shader_stage < 8
        || l.max_compute_workgroup_storage_size < 15_616
        || l.max_compute_invocations_per_workgroup < 256
    {
        bail!("GPU '{}' lacks the compute limits the kernels need (8 storage buffers, 15.25 KiB workgroup memory, 256 threads)", info.name);
    }
    Ok(())
}

/// A kernel's parameter block: a uniform buffer that holds a `P`.
pub(crate) struct ParamBlock<P> {
    buffer: wgpu::Buffer,
    params: PhantomData<fn() -> P>,
}

/// One recorded dispatch: pipeline (by its index in the kernel table), bind
/// group (made once) and grid.
struct Dispatch {
    kernel: usize,
    bind: wgpu::BindGroup,
    groups: (u32, u32),
}

/// A grid of `groups` workgroups folded into two dimensions, since one
/// dimension holds at most 65535; the kernels unfold it with num_workgroups.
fn fold(groups: usize) -> (u32, u32) {
    let g = groups.max(1);
    let x = g.min(65535);
    (x as u32, g.div_ceil(x) as u32)
}

impl Gpu {
    /// A dispatch of `kernel` with its parameter block and the buffers of
    /// its other bindings.
    fn dispatch<P>(
        &self,
        kernel: KernelRef<P>,
        params: &ParamBlock<P>,
        buffers: &[&wgpu::Buffer],
        groups: (u32, u32),
    ) -> Dispatch {
        Dispatch {
            kernel: kernel.index,
            bind: self.bind(&self.kernels[kernel.index], &params.buffer, buffers),
            groups,
        }
    }

    /// An element-wise dispatch over `threads` threads.
    fn dispatch_threads<P>(
        &self,
        kernel: KernelRef<P>,
        params: &ParamBlock<P>,
        buffers: &[&wgpu::Buffer],
        threads: usize,
    ) -> Dispatch {
        self.dispatch(kernel, params, buffers, self.threads(kernel, threads))
    }

    /// The grid of an element-wise `kernel` over `threads` threads.
    fn threads<P>(&self, kernel: KernelRef<P>, threads: usize) -> (u32, u32) {
        let width = self.kernels[kernel.index].def.width as usize;
        fold(threads.div_ceil(width))
    }

    /// Records `dispatches` into one compute pass; kernels with a `Step`
    /// binding read step record `step`.
    fn record(&self, pass: &mut wgpu::ComputePass, dispatches: &[Dispatch], step: u32) {
        for d in dispatches {
            let k = &self.kernels[d.kernel];
            pass.set_pipeline(&k.pipeline);
            if k.def.slots.contains(&Slot::Step) {
                pass.set_bind_group(0, &d.bind, &[step * self.step_stride as u32]);
            } else {
                pass.set_bind_group(0, &d.bind, &[]);
            }
            pass.dispatch_workgroups(d.groups.0, d.groups.1, 1);
        }
    }
}

/// A column range inside rows of `stride` floats, starting at column `off`:
/// where a product reads `x` or writes `y` when they are part of wider rows
/// (an expert reads its sense's span of `x` in place; a projection writes
/// its sense's slot of `[R, S·a]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cols {
    pub off: usize,
    pub stride: usize,
}

impl Cols {
    /// Whole rows of `width` floats.
    pub fn dense(width: usize) -> Cols {
        Cols {
            off: 0,
            stride: width,
        }
    }
}

fn matmul_groups(rows: usize, out: usize) -> (u32, u32) {
    (out.div_ceil(64) as u32, rows.div_ceil(32) as u32)
}

/// One side of a product: a buffer and the columns of its rows it uses.
pub(crate) type Side<'a> = (&'a wgpu::Buffer, Cols);

impl Gpu {
    /// A `matmul.wgsl` dispatch `y (+)= act(x Wᵀ + b) (+ pos)` over `rows`
    /// rows, with its parameter block; `weights` holds W, b and the positions.
    #[allow(clippy::too_many_arguments)]
    fn matmul(
        &self,
        weights: &wgpu::Buffer,
        lin: crate::model::Linear,
        flags: u32,
        rows: usize,
        pos: (usize, usize),
        x: Side,
        y: Side,
    ) -> Dispatch {
        let p = MatmulParams::new(rows, lin, flags, pos, x.1, y.1);
        self.product(weights, &p, x.0, y.0)
    }

    /// A `matmul.wgsl` `main` dispatch of the parameters `p` (a product
    /// with the NORM prologue, say).
    fn product(
        &self,
        weights: &wgpu::Buffer,
        p: &MatmulParams,
        x: &wgpu::Buffer,
        y: &wgpu::Buffer,
    ) -> Dispatch {
        let groups = matmul_groups(p.rows as usize, p.outd as usize);
        self.dispatch(kernels::MATMUL, &self.params(p), &[weights, x, y], groups)
    }
}

/// Flags of `matmul.wgsl`'s product: its epilogues, and NORM, the
/// LayerNorm of x's rows as its prologue.
pub mod flags {
    pub const BIAS: u32 = 1;
    pub const GELU: u32 = 2;
    pub const RELU: u32 = 4;
    pub const POS: u32 = 8;
    pub const RESIDUAL: u32 = 16;
    pub const NORM: u32 = 32;
}
