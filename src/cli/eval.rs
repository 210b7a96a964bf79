//! `forcing eval`: one forward (SPEC §7).

use super::inputs;
use crate::error::Result;
use crate::prediction::eps_hats;
use crate::tensors::{self, Out, TensorFile};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A `denoiser/1` or `fdp/1` checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tensors `x [B,T,D]` (f32) and `levels [B,T,M]` (i32).
    #[arg(long)]
    input: PathBuf,
    /// Tensors `output [B,T,D]` (head output) and `eps [B,T,D]` (ε̂).
    #[arg(long)]
    output: PathBuf,
    /// Where the model runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

pub fn run(a: Args, verbose: bool) -> Result<()> {
    let (model, mut engine) = inputs::open(&a.checkpoint, &a.device, verbose)?;
    let c = &model.config;
    let mut file = TensorFile::read(&a.input)?;
    let (b, t, x) = inputs::read_x(&mut file, &model, "x")?;
    let levels = inputs::read_levels(&mut file, "levels", b, t, c.n_modalities(), c.levels)?;
    inputs::no_extra(&file)?;
    let mut out = vec![0.0f32; x.len()];
    let start = std::time::Instant::now();
    engine.forward(&x, &levels, b, t, &mut out)?;
    if verbose {
        eprintln!(
            "forward B={b} T={t}: {:.3} ms",
            start.elapsed().as_secs_f64() * 1e3
        );
    }
    let eps = eps_hats(&model, &x, &out, &levels);
    let shape = vec![b, t, c.feature_dim()];
    tensors::write(
        &a.output,
        &[
            ("output".into(), shape.clone(), Out::F32(&out)),
            ("eps".into(), shape, Out::F32(&eps)),
        ],
        None,
    )
}
