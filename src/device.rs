//! Choosing where a model runs: `cpu`, `gpu` or `auto`.
//!
//! `gpu` takes the best adapter there is, software ones (lavapipe) included,
//! and fails with one line when there is none. `auto` takes a hardware GPU
//! and otherwise the CPU; it accepts a software adapter only when
//! `FORCING_GPU_ALLOW_SOFTWARE=1`, since lavapipe is far slower than the CPU
//! path. Both formats run on either device: a `denoiser/1` model (fused or
//! not) and an `fdp/1` model.

use crate::backend::Engine;
use crate::bail;
use crate::cpu::Precision;
use crate::error::Result;
use crate::fdp::AnyModel;
#[cfg(feature = "gpu")]
use crate::gpu::{Gpu, GpuDenoiser};
use crate::model::Denoiser;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    /// The CPU with the linear weights rounded to f16 (docs/perf.md): half
    /// the bytes per forward, outputs a few 1e-4 of their scale off the f32
    /// ones.
    CpuF16,
    /// The CPU with the linear weights and inputs rounded to bfloat16
    /// (docs/perf.md): twice the multiply-adds per instruction on AVX-512
    /// BF16, outputs a few 1e-3 of their scale off the f32 ones.
    CpuBf16,
    Gpu,
    Auto,
}

impl DeviceChoice {
    pub fn parse(s: &str) -> Result<DeviceChoice> {
        match s {
            "cpu" => Ok(DeviceChoice::Cpu),
            "cpu-f16" => Ok(DeviceChoice::CpuF16),
            "cpu-bf16" => Ok(DeviceChoice::CpuBf16),
            "gpu" => Ok(DeviceChoice::Gpu),
            "auto" => Ok(DeviceChoice::Auto),
            _ => bail!("unknown device '{s}' (expected cpu, cpu-f16, cpu-bf16, gpu or auto)"),
        }
    }
}

/// Loads a `denoiser/1` model onto the chosen device.
pub fn open(model: Denoiser, choice: DeviceChoice) -> Result<Box<dyn Engine>> {
    open_any(AnyModel::Denoiser(model), choice)
}

/// Loads a model of either format onto the chosen device. `auto` falls back
/// to the CPU when no GPU opens or the GPU cannot take the model (a fusion
/// block wider than its kernels, weights larger than one binding).
#[cfg(feature = "gpu")]
pub fn open_any(model: AnyModel, choice: DeviceChoice) -> Result<Box<dyn Engine>> {
    match choice {
        DeviceChoice::Cpu => model.into_cpu(Precision::F32),
        DeviceChoice::CpuF16 => model.into_cpu(Precision::F16),
        DeviceChoice::CpuBf16 => model.into_cpu(Precision::Bf16),
        DeviceChoice::Gpu => match Gpu::open(true) {
            Ok(gpu) => Ok(Box::new(GpuDenoiser::from_any(model, gpu)?)),
            Err(e) => bail!("--device gpu: {e}; use --device cpu"),
        },
        DeviceChoice::Auto => match Gpu::open(crate::gpu::software_allowed_by_env()) {
            Ok(gpu) if GpuDenoiser::takes(&model, &gpu) => {
                Ok(Box::new(GpuDenoiser::from_any(model, gpu)?))
            }
            _ => model.into_cpu(Precision::F32),
        },
    }
}

/// Without the `gpu` feature, `auto` is the CPU and `gpu` is refused.
#[cfg(not(feature = "gpu"))]
pub fn open_any(model: AnyModel, choice: DeviceChoice) -> Result<Box<dyn Engine>> {
    match choice {
        DeviceChoice::Gpu => {
            bail!("--device gpu: this build of forcing has no GPU backend (the `gpu` feature); use --device cpu")
        }
        DeviceChoice::Cpu | DeviceChoice::Auto => model.into_cpu(Precision::F32),
        DeviceChoice::CpuF16 => model.into_cpu(Precision::F16),
        DeviceChoice::CpuBf16 => model.into_cpu(Precision::Bf16),
    }
}
