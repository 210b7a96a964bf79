//! `forcing anomaly`: scores per (timestep, modality) and their argmax.

use super::inputs;
use crate::anomaly::{AnomalyOptions, Scoring};
use crate::bail;
use crate::error::Result;
use crate::tensors::{self, Out, TensorFile};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A `denoiser/1` or `fdp/1` checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tensors `x [B,T,D]` and optional `noise [B,T,D]` (ε of every entry, reused at every level).
    #[arg(long, required_unless_present = "dataset", conflicts_with = "dataset")]
    input: Option<PathBuf>,
    /// Windows from a dataset config instead of --input (raw units, normalised by the checkpoint).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Tokenizers for --dataset clouds and frames: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long, requires = "dataset")]
    tokenizer: Vec<PathBuf>,
    /// Window length with --dataset.
    #[arg(long, default_value_t = 10)]
    window: usize,
    /// Window start every this many ticks with --dataset (default: the window length).
    #[arg(long, requires = "dataset")]
    stride: Option<usize>,
    /// Also write the scores as ROS 2 messages on /forcing/anomaly.
    #[arg(long)]
    output_mcap: Option<PathBuf>,
    /// Tensors `score [B,T,M]` (f32) and `argmax [B,2]` (i32: t, m).
    #[arg(long)]
    output: PathBuf,
    /// I, comma-separated noise levels, each in 2..=K.
    #[arg(long, default_value = "50,150,300")]
    levels: String,
    /// `sweep` (one entry corrupted at a time), `isolated` (the sweep with the
    /// corrupted entry's step hidden at K) or `global` (all at once).
    #[arg(long, default_value = "sweep")]
    mode: String,
    /// Noise samples per level, averaged (without a `noise` tensor).
    #[arg(long, default_value_t = 1)]
    samples: usize,
    /// Seed of the noise samples (without a `noise` tensor).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the model runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

pub fn parse_levels(s: &str) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for part in s.split(',') {
        match part.trim().parse::<usize>() {
            Ok(v) => out.push(v),
            Err(_) => bail!("--levels takes comma-separated integers, got '{part}'"),
        }
    }
    Ok(out)
}

pub fn run(a: Args, verbose: bool) -> Result<()> {
    let (model, mut engine) = inputs::open(&a.checkpoint, &a.device, verbose)?;
    let c = &model.config;
    let opts = AnomalyOptions {
        levels: parse_levels(&a.levels)?,
        scoring: Scoring::parse(&a.mode)?,
        samples: a.samples,
        seed: a.seed,
    };
    opts.validate(c.levels)?;
    let (b, t, x, noise, stamps) = if let Some(ds) = &a.dataset {
        let w = inputs::from_dataset(
            ds,
            &a.tokenizer,
            &model,
            a.window,
            a.stride.unwrap_or(a.window),
        )?;
        (w.batch, w.steps, w.x, None, Some(w.stamps))
    } else {
        let input = a
            .input
            .as_ref()
            .expect("clap requires --input or --dataset");
        let mut file = TensorFile::read(input)?;
        let (b, t, x) = inputs::read_x(&mut file, &model, "x")?;
        let noise = inputs::read_like_x(&mut file, "noise", b, t, c.feature_dim())?;
        inputs::no_extra(&file)?;
        (b, t, x, noise, None)
    };
    let start = std::time::Instant::now();
    let scores = engine.anomaly(&x, b, t, noise.as_deref(), &opts)?;
    if verbose {
        eprintln!(
            "anomaly {} B={b} T={t}: {:.2} ms",
            a.mode,
            start.elapsed().as_secs_f64() * 1e3
        );
    }
    if let Some(path) = &a.output_mcap {
        let stamps = stamps.unwrap_or_else(|| inputs::synthetic_stamps(b, t));
        let names: Vec<String> = c.modalities.iter().map(|m| m.name.clone()).collect();
        let mut mc = crate::data::McapOut::new()?;
        mc.anomaly(&names, &stamps, t, &scores.score)?;
        mc.finish(path)?;
    }
    let argmax: Vec<i32> = scores
        .argmax
        .iter()
        .flat_map(|&(t, m)| [t as i32, m as i32])
        .collect();
    tensors::write(
        &a.output,
        &[
            (
                "score".into(),
                vec![b, t, c.n_modalities()],
                Out::F32(&scores.score),
            ),
            ("argmax".into(), vec![b, 2], Out::I32(&argmax)),
        ],
        None,
    )
}
