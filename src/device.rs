//! Choosing where a model runs: `cpu`, `gpu` or `auto`.
//!
//! `gpu` takes the best adapter there is, software ones (lavapipe) included,
//! and fails with one line when there is none. `auto` takes a hardware GPU
//! and otherwise the CPU; it accepts a software adapter only when
//! `FORCING_GPU_ALLOW_SOFTWARE=1`, since lavapipe is far slower than the CPU path.

use crate::backend::Engine;
use crate::bail;
use crate::cpu::CpuDenoiser;
use crate::error::Result;
use crate::gpu::{Gpu, GpuDenoiser};
use crate::model::Denoiser;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    Gpu,
    Auto,
}

impl DeviceChoice {
    pub fn parse(s: &str) -> Result<DeviceChoice> {
        match s {
            "cpu" => Ok(DeviceChoice::Cpu),
            "gpu" => Ok(DeviceChoice::Gpu),
            "auto" => Ok(DeviceChoice::Auto),
            _ => bail!("unknown device '{s}' (expected cpu, gpu or auto)"),
        }
    }
}

/// Loads the model onto the chosen device.
pub fn open(model: Denoiser, choice: DeviceChoice) -> Result<Box<dyn Engine>> {
    match choice {
        DeviceChoice::Cpu => Ok(Box::new(CpuDenoiser::new(model))),
        DeviceChoice::Gpu => match Gpu::open(true) {
            Ok(gpu) => Ok(Box::new(GpuDenoiser::new(model, gpu)?)),
            Err(e) => bail!("--device gpu: {e}; use --device cpu"),
        },
        // The GPU has no fusion front-end: a fused model runs on the CPU.
        DeviceChoice::Auto if model.layout.fusion.is_some() => {
            Ok(Box::new(CpuDenoiser::new(model)))
        }
        DeviceChoice::Auto => match Gpu::open(crate::gpu::software_allowed_by_env()) {
            Ok(gpu) => Ok(Box::new(GpuDenoiser::new(model, gpu)?)),
            Err(_) => Ok(Box::new(CpuDenoiser::new(model))),
        },
    }
}
