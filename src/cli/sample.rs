//! `forcing sample`: DDIM over blocks from the input file or a named mode.

use super::inputs;
use crate::error::{Error, Result};
use crate::level::{sample_blocks, Mode, ModeSpec};
use crate::sampler::{default_clip, SampleOptions};
use crate::tensors::{self, Out, TensorFile};
use crate::{bail, ensure};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A `denoiser/1` or `fdp/1` checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tensors `x [B,T,D]` (condition values), `block [B,T,M]` (i32: 0
    /// condition, 1 target, 2 discard; not with --mode), optional `levels
    /// [B,T,M]` (condition levels) and `noise [B,T,D]`.
    #[arg(long, required_unless_present = "dataset", conflicts_with = "dataset")]
    input: Option<PathBuf>,
    /// Windows from a dataset config instead of --input (needs --mode; raw
    /// units in and out through the checkpoint's statistics).
    #[arg(long, requires = "mode")]
    dataset: Option<PathBuf>,
    /// Tokenizers for --dataset clouds and frames: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long, requires = "dataset")]
    tokenizer: Vec<PathBuf>,
    /// Window start every this many ticks with --dataset (default: T).
    #[arg(long, requires = "dataset")]
    stride: Option<usize>,
    /// Tensor `x [B,T,D]` (normalised units; raw units with --dataset).
    #[arg(long)]
    output: PathBuf,
    /// Also write the samples as ROS 2 messages on /forcing/prediction/{modality}.
    #[arg(long)]
    output_mcap: Option<PathBuf>,
    /// S, the number of DDIM steps.
    #[arg(long)]
    steps: usize,
    /// η of the DDIM steps: 0 is deterministic given the initial noise, 1 DDPM-like.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    eta: f32,
    /// A floor under every step's σ (0: plain DDIM), as `dppo` samples.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    min_sigma: f32,
    /// Clamp x̂0 to [−X, X], or `off`. Default: 5 for epsilon models, off otherwise.
    #[arg(long, allow_hyphen_values = true)]
    clip: Option<String>,
    /// Seed of the initial and per-step noise (without a `noise` tensor).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the model runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Build the blocks from a named mode instead of `block`: policy,
    /// world-action, dynamics, inverse-dynamics, state-estimation.
    #[arg(long)]
    mode: Option<String>,
    /// History steps of the mode's window (t < h).
    #[arg(long, requires = "mode")]
    history: Option<usize>,
    /// Future steps of the mode's window; history + future must equal T.
    #[arg(long, requires = "mode")]
    future: Option<usize>,
    /// Modalities to treat as missing (discarded), comma-separated.
    #[arg(long, value_delimiter = ',', requires = "mode")]
    missing: Vec<String>,
    /// FDP baseline, score composition (PoCo): ε̂ = ε̂(this) + λ·ε̂(OTHER).
    #[arg(long, value_name = "OTHER_CK")]
    compose: Option<PathBuf>,
    /// λ of --compose.
    #[arg(long, default_value_t = 0.1, requires = "compose")]
    lambda: f32,
    /// FDP baseline, modality-level guidance: ε̂ = ε̂(these discarded) + w·(ε̂(all) − ε̂(these discarded)).
    #[arg(long, value_delimiter = ',', conflicts_with = "compose")]
    guide: Vec<String>,
    /// w of --guide.
    #[arg(long, default_value_t = 1.0)]
    guidance_w: f32,
    /// Extra modalities to sample as targets, comma-separated.
    #[arg(long = "target", value_delimiter = ',', requires = "mode")]
    targets: Vec<String>,
}

pub fn parse_clip(arg: Option<&str>, default: Option<f32>) -> Result<Option<f32>> {
    match arg {
        None => Ok(default),
        Some("off") => Ok(None),
        Some(s) => match s.parse::<f32>() {
            Ok(v) if v > 0.0 && v.is_finite() => Ok(Some(v)),
            _ => bail!("--clip takes a positive number or 'off', got '{s}'"),
        },
    }
}

pub fn run(a: Args, verbose: bool) -> Result<()> {
    let (model, engine) = inputs::open(&a.checkpoint, &a.device, verbose)?;
    let mut engine = inputs::baseline(
        &model,
        engine,
        a.compose.as_deref().map(|p| (p, a.lambda)),
        (&a.guide, a.guidance_w),
        &a.device,
        a.seed,
    )?;
    let c = &model.config;
    // A baseline answers as an epsilon model (its ε̂): defaults follow it.
    let prediction = engine.model().config.prediction();
    // Flags first, so a bad flag is reported before any file is read.
    let opts = SampleOptions {
        steps: a.steps,
        eta: a.eta,
        min_sigma: a.min_sigma,
        clip: parse_clip(a.clip.as_deref(), default_clip(prediction))?,
        seed: a.seed,
    };
    model.schedule.trailing_steps(opts.steps)?;
    let m_count = c.n_modalities();
    let mode_spec = |t: usize| -> Result<Option<ModeSpec>> {
        let Some(name) = &a.mode else { return Ok(None) };
        let mut spec = ModeSpec::fitting(Mode::parse(name)?, a.history, a.future, t);
        spec.missing = a.missing.clone();
        spec.targets = a.targets.clone();
        Ok(Some(spec))
    };
    let (b, t, x, blocks, noise, from) = if let Some(ds) = &a.dataset {
        let (Some(h), Some(f)) = (a.history, a.future) else {
            bail!("--dataset needs --history and --future (the window is history + future steps)");
        };
        let (ds, enc) = (
            crate::data::Dataset::load(ds)?,
            crate::tokenizer::Encoders::load(&a.tokenizer)?,
        );
        let w = inputs::from_loaded(&ds, &enc, &model, h + f, a.stride.unwrap_or(h + f))?;
        let spec = mode_spec(w.steps)?;
        let blocks = sample_blocks(c, w.batch, w.steps, spec.as_ref(), None, None)?;
        (
            w.batch,
            w.steps,
            w.x,
            blocks,
            None,
            Some((w.stamps, ds, enc)),
        )
    } else {
        let input = a
            .input
            .as_ref()
            .expect("clap requires --input or --dataset");
        let mut file = TensorFile::read(input)?;
        let (b, t, x) = inputs::read_x(&mut file, &model, "x")?;
        let cond_levels = if file.has("levels") {
            Some(inputs::read_bt_m(&mut file, "levels", b, t, m_count)?)
        } else {
            None
        };
        let spec = mode_spec(t)?;
        let codes = match &spec {
            Some(_) => {
                ensure!(
                    !file.has("block"),
                    "{}: has a 'block' tensor and --mode was given; use one",
                    file.path
                );
                None
            }
            None => {
                if !file.has("block") {
                    bail!("{}: missing tensor 'block' (or give --mode)", file.path);
                }
                Some(inputs::read_bt_m(&mut file, "block", b, t, m_count)?)
            }
        };
        let blocks = sample_blocks(
            c,
            b,
            t,
            spec.as_ref(),
            codes.as_deref(),
            cond_levels.as_deref(),
        )
        .map_err(|e| match codes {
            Some(_) => Error::Msg(format!("{}: {e}", file.path)),
            None => e,
        })?;
        let noise = inputs::read_like_x(&mut file, "noise", b, t, c.feature_dim())?;
        inputs::no_extra(&file)?;
        (b, t, x, blocks, noise, None)
    };
    let start = std::time::Instant::now();
    let mut out = engine.sample(&x, &blocks, noise.as_deref(), &opts)?;
    if verbose {
        let ms = start.elapsed().as_secs_f64() * 1e3;
        eprintln!(
            "sample B={b} T={t} S={}: {ms:.2} ms ({:.3} ms/step)",
            a.steps,
            ms / a.steps as f64
        );
    }
    if a.dataset.is_some() {
        model.stats.denormalize(&mut out);
    }
    if let Some(path) = &a.output_mcap {
        let mut mc = crate::data::McapOut::new()?;
        match &from {
            Some((stamps, ds, enc)) => {
                let (outs, values) = inputs::decoded_outputs(ds, enc, &model, &out)?;
                mc.predictions(&outs, stamps, t, &values)?;
            }
            None => {
                let stamps = inputs::synthetic_stamps(b, t);
                mc.predictions(&inputs::out_modalities(&model), &stamps, t, &out)?;
            }
        }
        mc.finish(path)?;
    }
    tensors::write(
        &a.output,
        &[("x".into(), vec![b, t, c.feature_dim()], Out::F32(&out))],
        None,
    )
}
