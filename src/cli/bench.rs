//! `forcing bench`: one forward and an S-step policy sample per model and
//! batch, on the chosen device (and on the CPU for comparison).

use crate::bench::{BenchModel, BenchOptions};
use crate::device::DeviceChoice;
use crate::error::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Where the timed runs go (the CPU is timed too, for comparison).
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Presets to run, comma-separated: small, base.
    #[arg(long, value_delimiter = ',', default_value = "small,base")]
    models: Vec<String>,
    /// A denoiser/1 or fdp/1 checkpoint to time instead of the presets.
    #[arg(long, conflicts_with = "models")]
    checkpoint: Option<PathBuf>,
    /// Batch sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,60")]
    batches: Vec<usize>,
    /// DDIM steps of the policy sample.
    #[arg(long, default_value_t = 200)]
    steps: usize,
    /// Timed repetitions (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

pub fn run(a: Args) -> Result<()> {
    let device = DeviceChoice::parse(&a.device)?;
    let models = a
        .models
        .iter()
        .map(|m| BenchModel::parse(m))
        .collect::<Result<Vec<_>>>()?;
    crate::ensure!(
        a.batches.iter().all(|&b| b >= 1),
        "--batches must all be at least 1"
    );
    let opts = BenchOptions {
        models,
        checkpoint: a.checkpoint,
        batches: a.batches,
        ddim_steps: a.steps,
        repeats: a.repeats,
    };
    crate::bench::run(device, &opts, &mut std::io::stdout())?;
    Ok(())
}
