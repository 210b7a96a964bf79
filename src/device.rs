//! Choosing where a model runs: `cpu`, `gpu` or `auto`.

use crate::backend::Engine;
use crate::bail;
use crate::cpu::CpuDenoiser;
use crate::error::Result;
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

/// Loads the model onto the chosen device. `auto` uses the CPU until the
/// GPU backend lands.
pub fn open(model: Denoiser, choice: DeviceChoice) -> Result<Box<dyn Engine>> {
    match choice {
        DeviceChoice::Cpu | DeviceChoice::Auto => Ok(Box::new(CpuDenoiser::new(model))),
        DeviceChoice::Gpu => bail!(
            "--device gpu: the GPU backend is not available in this build yet; use --device cpu"
        ),
    }
}
