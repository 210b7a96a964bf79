//! `forcing train`: the MDF objective on a dataset config, with a progress
//! bar, a CSV loss log and a PNG loss curve next to the checkpoint, atomic
//! checkpoints at an interval, and a bit-for-bit `--resume`.

use super::obs_clip::ObsClip;
use super::progress;
use crate::checkpoint;
use crate::config::Config;
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::fdp::{FdpTrainer, ResidualConfig};
use crate::model::{Denoiser, Stats};
use crate::prepare;
use crate::runtime::OBS_CLIP;
use crate::tokenizer::end_to_end::{EndToEndTask, WindowClouds};
use crate::tokenizer::Encoders;
use crate::train::{Resumable, StepStats, TrainConfig, Trainable, Trainer, Training};
use crate::{bail, ensure};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// The dataset config (TOML, docs/data.md).
    #[arg(long)]
    pub(super) dataset: PathBuf,
    /// Model config JSON (required by `train` without `--recipe`). `modalities`
    /// may be left out (taken from the dataset); `prediction` defaults to
    /// `v_prediction` here (SPEC §3).
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// A named set of choices (docs/training.md). `policy`: every window a
    /// run-time mode's noise matrix (`--mode-rate 1`, all five modes), 44
    /// passes over the windows unless `--steps` or `--epochs` is given, and
    /// the small model (d_model 128, 4 layers) unless `--config` is given.
    #[arg(long, value_enum, conflicts_with_all = ["mode_rate", "modes"])]
    pub(super) recipe: Option<Recipe>,
    /// The checkpoint (EMA weights). Beside it: `NAME.state.safetensors`
    /// (everything `--resume` needs), `NAME.loss.csv`, `NAME.loss.png`.
    #[arg(long)]
    pub(super) output: PathBuf,
    /// Tokenizers frozen while the denoiser trains: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long)]
    pub(super) tokenizer: Vec<PathBuf>,
    /// Total optimiser steps (the length of the learning-rate schedule)
    /// [default: 2000, or the recipe's length].
    #[arg(long)]
    pub(super) steps: Option<u64>,
    /// The length in passes over the training windows instead of steps:
    /// ceil(E · windows / batch) steps, so more data trains longer at the
    /// same number of visits per window (docs/training.md).
    #[arg(long, conflicts_with = "steps", value_parser = parse_epochs)]
    pub(super) epochs: Option<f64>,
    /// Windows per optimiser step.
    #[arg(long, default_value_t = 64)]
    pub(super) batch: usize,
    /// Training window length T.
    #[arg(long, default_value_t = 10)]
    pub(super) window: usize,
    /// Step between window starts in each episode.
    #[arg(long, default_value_t = 1)]
    pub(super) stride: usize,
    /// Peak learning rate (AdamW; linear warm-up, then a cosine decay).
    #[arg(long, default_value_t = 1e-3)]
    pub(super) lr: f32,
    /// Seed of the weights, the batches and the noise levels.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Continue from `NAME.state.safetensors` (same dataset and flags).
    #[arg(long)]
    pub(super) resume: bool,
    /// Stop (saving everything) once this step is reached, e.g. to split a run.
    #[arg(long)]
    pub(super) stop_after: Option<u64>,
    /// Write the checkpoint, state and logs every this many steps.
    #[arg(long, default_value_t = 500)]
    pub(super) save_every: u64,
    /// Modalities the model never sees (zeros at level K, no loss): an FDP
    /// base on the prioritised modalities (SPEC §8).
    #[arg(long, value_delimiter = ',')]
    pub(super) hide: Vec<String>,
    /// Fraction of windows trained on a run-time mode's noise matrix
    /// (policy, world-action, …; docs/training.md) instead of MDF's
    /// independent levels.
    #[arg(long, default_value_t = 0.0)]
    pub(super) mode_rate: f64,
    /// The run-time modes mode windows are drawn from, comma-separated
    /// (default: all five); `--mode-rate 1 --modes policy` trains a pure policy.
    #[arg(long, value_delimiter = ',', value_parser = parse_mode)]
    pub(super) modes: Vec<crate::level::Mode>,
    /// Normalised observations are clipped to ±X training stds (or `off`),
    /// as the policy runtime clips what it feeds the model; keep the two alike.
    #[arg(long, default_value_t = ObsClip(Some(OBS_CLIP)), value_parser = ObsClip::parse)]
    pub(super) obs_clip: ObsClip,
    /// Translate each training window's observed point clouds by one
    /// N(0, M²) draw per axis (metres): a camera calibration error the model
    /// learns to see through (docs/training.md). 0: off.
    #[arg(long, default_value_t = 0.0, value_parser = parse_cloud_shift)]
    pub(super) cloud_shift: f32,
    /// Write the windows this command would train on (normalised and
    /// clipped), their statistics and the completed model config to this
    /// safetensors file, and exit without training: the data of another
    /// trainer (the PyTorch twin, docs/torch.md).
    #[arg(long)]
    pub(super) export_windows: Option<PathBuf>,
    /// Train the point cloud tokenizer's encoder with the denoiser's loss
    /// (end to end, as the 3D Diffusion Policy does) instead of freezing it;
    /// the trained tokenizer is written as `NAME.tokenizer.safetensors`
    /// beside the checkpoint, for the runtime's `--tokenizer`.
    #[arg(long)]
    pub(super) train_encoder: bool,
}

/// `train --recipe`: choices made together on one task and reported on
/// another (docs/benchmarks.md, "The supervised recipe carried to the
/// insertion task").
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Recipe {
    /// A policy that plans in every run-time mode.
    Policy,
}

impl Recipe {
    /// The length in passes over the training windows, chosen on the
    /// insertion task among 25, 33 and 44.
    const POLICY_EPOCHS: f64 = 44.0;
}

/// The run's length without `--steps` or `--epochs`.
const DEFAULT_STEPS: u64 = 2000;

/// The `forcing.format` of an `--export-windows` file.
pub const WINDOWS_FORMAT: &str = "windows/1";

/// `windows [N, T, D]`, `mean [D]` and `std [D]` with the model config in
/// the metadata, written atomically.
fn export_windows(
    path: &Path,
    cfg: &Config,
    x: &[f32],
    shape: [usize; 3],
    stats: &Stats,
) -> Result<()> {
    use crate::tensors::Out;
    let d = vec![shape[2]];
    crate::tensors::write(
        path,
        &[
            ("windows".into(), shape.to_vec(), Out::F32(x)),
            ("mean".into(), d.clone(), Out::F32(&stats.mean)),
            ("std".into(), d, Out::F32(&stats.std)),
        ],
        Some(checkpoint::metadata(WINDOWS_FORMAT, cfg)),
    )?;
    eprintln!(
        "wrote {} ({} windows of {} steps)",
        path.display(),
        shape[0],
        shape[1]
    );
    Ok(())
}

/// `--cloud-shift` of `train` and `tokenizer train`: a distance in metres.
pub(super) fn parse_cloud_shift(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v >= 0.0 && v.is_finite() => Ok(v),
        _ => Err(format!(
            "--cloud-shift must be a non-negative distance in metres, not '{s}'"
        )),
    }
}

/// `forcing train-residual`: the FDP residual trunk over a frozen base.
#[derive(clap::Args)]
pub struct ResidualArgs {
    /// The frozen base (`denoiser/1`, usually trained with `--hide`).
    #[arg(long)]
    base: PathBuf,
    /// Residual trunk width d_r.
    #[arg(long, default_value_t = 64)]
    residual_d_model: usize,
    /// Attention heads of the residual trunk (dividing --residual-d-model).
    #[arg(long, default_value_t = 4)]
    residual_heads: usize,
    /// MLP width of the residual trunk, as a multiple of --residual-d-model.
    #[arg(long, default_value_t = 4.0)]
    residual_mlp_ratio: f64,
    /// Everything `forcing train` takes; `--hide` names the de-prioritised
    /// modalities the base does not see, and the base's config is used.
    #[command(flatten)]
    common: Args,
}

/// `dir/NAME.ext` → `dir/NAME.<suffix>`.
fn beside(path: &Path, suffix: &str) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}.{suffix}"))
}

fn model_config(path: &Path, ds: &Dataset, enc: &Encoders) -> Result<Config> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::Msg(format!("{}: bad config: {e}", path.display())))?;
    config_for(v, ds, enc).map_err(|e| Error::Msg(format!("{}: {e}", path.display())))
}

/// A model config JSON completed for the dataset: `modalities` from the
/// dataset when left out, `prediction` `v_prediction` by default, and the
/// dataset's `rate_hz` recorded (`config::RATE_KEY`).
pub(super) fn config_for(mut v: serde_json::Value, ds: &Dataset, enc: &Encoders) -> Result<Config> {
    let Some(obj) = v.as_object_mut() else {
        bail!("bad config: not a JSON object");
    };
    let data_mods = prepare::model_modalities(ds, enc);
    obj.entry("modalities")
        .or_insert_with(|| serde_json::to_value(&data_mods).expect("JSON"));
    obj.entry("prediction")
        .or_insert_with(|| "v_prediction".into());
    let mut cfg = Config::from_json(&v.to_string())?;
    prepare::check_modalities(&cfg.modalities, &data_mods)?;
    // The runtime times its plans by the rate one window step stands for.
    cfg.set_rate_hz(ds.rate_hz());
    Ok(cfg)
}

/// Dataset windows in model units for `cfg`, and the statistics they were
/// normalised with (the dataset's own, or `stats` when given), and the raw
/// clouds `--train-encoder` needs.
fn windows(
    a: &Args,
    cfg: &Config,
    ds: &Dataset,
    enc: &Encoders,
    stats: Option<&Stats>,
) -> Result<Windows> {
    ensure!(
        a.window <= cfg.max_len,
        "--window {} exceeds the config's max_len {}",
        a.window,
        cfg.max_len
    );
    let w = ds.windows(a.window, a.stride)?;
    let mut x = if a.cloud_shift > 0.0 {
        prepare::shifted_features(ds, &w, enc, a.cloud_shift, a.seed ^ 0xC10D)?
    } else {
        prepare::features(ds, &w, enc)?
    };
    let d = cfg.feature_dim();
    let stats = stats.cloned().unwrap_or_else(|| prepare::stats(&x, d));
    stats.normalize(&mut x);
    if let Some(clip) = a.obs_clip.0 {
        prepare::clip_observations(cfg, &mut x, clip);
    }
    // The raw clouds `--train-encoder` encodes afresh, taken from the same
    // windows before they are dropped.
    let clouds = if a.train_encoder {
        prepare::window_clouds(ds, &w)
    } else {
        Vec::new()
    };
    Ok((x, [w.batch, w.steps, d], stats, clouds))
}

/// What `windows()` prepares: features `[N, T, D]` in model units, their
/// shape, the statistics they were normalised with and, for
/// `--train-encoder`, the raw clouds of their rows.
type Windows = (Vec<f32>, [usize; 3], Stats, Vec<WindowClouds>);

fn parse_mode(s: &str) -> std::result::Result<crate::level::Mode, String> {
    crate::level::Mode::parse(s).map_err(|e| e.to_string())
}

/// `--epochs`: a positive number of passes.
fn parse_epochs(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 1e6 => Ok(v),
        _ => Err(format!(
            "--epochs must be a number of passes in (0, 1e6], not '{s}'"
        )),
    }
}

/// The run's config for `windows` training windows: `--steps`, or the
/// steps `--epochs` asks for.
fn train_config(a: &Args, windows: usize) -> TrainConfig {
    let policy = a.recipe == Some(Recipe::Policy);
    let epochs = match (a.epochs, a.steps) {
        (None, None) if policy => Some(Recipe::POLICY_EPOCHS),
        (e, _) => e,
    };
    let steps = match epochs {
        Some(e) => ((e * windows as f64 / a.batch.max(1) as f64).ceil() as u64).max(1),
        None => a.steps.unwrap_or(DEFAULT_STEPS),
    };
    TrainConfig {
        batch: a.batch,
        total_steps: steps,
        lr: a.lr,
        warmup_steps: (steps / 10).min(200),
        seed: a.seed,
        hide: a.hide.clone(),
        // Clap refuses `--mode-rate` and `--modes` beside a recipe.
        mode_rate: if policy { 1.0 } else { a.mode_rate },
        modes: a.modes.clone(),
        ..TrainConfig::default()
    }
}

pub fn run(a: Args) -> Result<()> {
    let enc = Encoders::load(&a.tokenizer)?;
    if a.train_encoder {
        // Before the dataset is read: a wrong flag costs nothing.
        check_end_to_end(&a, &enc)?;
    }
    // Before the dataset is read, as the flags above.
    ensure!(
        a.config.is_some() || a.recipe.is_some(),
        "forcing train needs --config CFG.json (or --recipe policy)"
    );
    let ds = Dataset::load(&a.dataset)?;
    let cfg = match &a.config {
        Some(path) => model_config(path, &ds, &enc)?,
        None => {
            // The recipe's model: `presets::small`, the shipped denoiser's
            // size, on the dataset's modalities.
            let mut v = serde_json::to_value(crate::presets::small()).expect("a config is JSON");
            if let Some(o) = v.as_object_mut() {
                o.remove("modalities");
            }
            config_for(v, &ds, &enc)?
        }
    };
    train_on(&ds, &enc, cfg, &a)
}

/// `train` of a loaded dataset and tokenizer, for the model `cfg`.
pub(super) fn train_on(ds: &Dataset, enc: &Encoders, cfg: Config, a: &Args) -> Result<()> {
    let (x, shape, stats, clouds) = windows(a, &cfg, ds, enc, None)?;
    if let Some(p) = &a.export_windows {
        return export_windows(p, &cfg, &x, shape, &stats);
    }
    if a.train_encoder {
        return train_end_to_end(enc, cfg, a, (x, shape, stats, clouds));
    }
    let state = beside(&a.output, "state.safetensors");
    let mut trainer = if a.resume {
        let t = Trainer::resume(&state, x, shape)?;
        ensure!(
            t.model().config == cfg,
            "{}: saved for another model config",
            state.display()
        );
        t
    } else {
        let mut model = Denoiser::init(cfg, a.seed)?;
        model.stats = stats;
        Trainer::new(model, x, shape, train_config(a, shape[0]))?
    };
    let cfg = trainer.config().clone();
    drive(&mut trainer, &cfg, a, shape[0], |t| {
        save_resumable(t, a, &state)
    })
}

/// `train --train-encoder`: the denoiser and the point cloud encoder
/// trained together (`tokenizer::end_to_end`) on `windows` as `windows()`
/// prepares them with the encoder as given, and their raw clouds.
fn train_end_to_end(enc: &Encoders, cfg: Config, a: &Args, windows: Windows) -> Result<()> {
    check_end_to_end(a, enc)?;
    let tok = enc.cloud.clone().expect("checked");
    let (x, shape, stats, clouds) = windows;
    let mut model = Denoiser::init(cfg, a.seed)?;
    model.stats = stats;
    let tc = train_config(a, shape[0]);
    let task = EndToEndTask::new(model, tok, x, shape, clouds, a.obs_clip.0, tc.clone())?;
    let mut trainer = Training::fresh(task, tc.seed);
    let tok_path = beside(&a.output, "tokenizer.safetensors");
    drive(&mut trainer, &tc, a, shape[0], |t| {
        let (model, tok) = t.task().models(t.ema());
        checkpoint::save(&model, &a.output)?;
        tok.save(&tok_path)
    })?;
    eprintln!("wrote {} (the trained encoder)", tok_path.display());
    Ok(())
}

/// What `--train-encoder` needs of the other flags.
fn check_end_to_end(a: &Args, enc: &Encoders) -> Result<()> {
    ensure!(
        enc.cloud.is_some(),
        "--train-encoder needs a point cloud tokenizer (--tokenizer TOK.safetensors)"
    );
    ensure!(
        !a.resume,
        "--train-encoder runs cannot be resumed; start the run again without --resume"
    );
    ensure!(
        a.cloud_shift == 0.0,
        "--train-encoder reads the recorded clouds; it does not take --cloud-shift"
    );
    Ok(())
}

/// Saves a resumable run's checkpoint and its whole state.
fn save_resumable<T: Resumable>(t: &Training<T>, a: &Args, state: &Path) -> Result<()> {
    t.save_checkpoint(&a.output)?;
    t.save(state)
}

pub fn run_residual(r: ResidualArgs) -> Result<()> {
    let a = &r.common;
    let ds = Dataset::load(&a.dataset)?;
    let enc = Encoders::load(&a.tokenizer)?;
    let base = checkpoint::load(&r.base)?;
    prepare::check_modalities(
        &base.config.modalities,
        &prepare::model_modalities(&ds, &enc),
    )
    .map_err(|e| Error::Msg(format!("{}: {e}", r.base.display())))?;
    // The base's statistics, so the residual sees the units the base was trained in.
    let (x, shape, _, _) = windows(a, &base.config, &ds, &enc, Some(&base.stats))?;
    if let Some(p) = &a.export_windows {
        return export_windows(p, &base.config, &x, shape, &base.stats);
    }
    let state = beside(&a.output, "state.safetensors");
    let mut trainer = if a.resume {
        FdpTrainer::resume(&state, x, shape)?
    } else {
        let residual = ResidualConfig {
            d_model: r.residual_d_model,
            n_heads: r.residual_heads,
            mlp_ratio: r.residual_mlp_ratio,
        };
        ensure!(
            !a.hide.is_empty(),
            "train-residual needs --hide NAME[,NAME]: the modalities the base does not see"
        );
        FdpTrainer::new(base, &a.hide, residual, x, shape, train_config(a, shape[0]))?
    };
    let cfg = trainer.config().clone();
    drive(&mut trainer, &cfg, a, shape[0], |t| {
        save_resumable(t, a, &state)
    })
}

/// The training loop shared by `train` and `train-residual`: `save` writes
/// the run's files at every interval.
fn drive<T: Trainable>(
    trainer: &mut Training<T>,
    cfg: &TrainConfig,
    a: &Args,
    windows: usize,
    save_run: impl Fn(&Training<T>) -> Result<()>,
) -> Result<()> {
    let csv_path = beside(&a.output, "loss.csv");
    let png_path = beside(&a.output, "loss.png");
    let total = cfg.total_steps;
    let until = a.stop_after.unwrap_or(total).min(total);
    ensure!(a.save_every >= 1, "--save-every must be at least 1");
    let mut log = read_log(&csv_path, trainer.step_count(), a.resume)?;
    let batch = cfg.batch;
    eprintln!(
        "training {} parameters for {total} steps, batch {batch}: {:.1} passes over {windows} windows",
        trainer.task().params().len(),
        (total as f64 * batch as f64) / windows.max(1) as f64,
    );
    let bar = progress::bar(total, "train");
    bar.set_position(trainer.step_count());
    let start = std::time::Instant::now();
    let first = trainer.step_count();
    let batch = batch as f64;
    let save = |t: &Training<T>, log: &[StepStats]| -> Result<()> {
        save_run(t)?;
        write_log(&csv_path, &png_path, log)
    };
    while trainer.step_count() < until {
        let done = trainer.step_count();
        let chunk = (until - done).min(a.save_every - done % a.save_every);
        trainer.train(chunk, |s: &StepStats| {
            log.push(*s);
            let rate = (s.step - first) as f64 * batch / start.elapsed().as_secs_f64().max(1e-9);
            bar.set_position(s.step);
            bar.set_message(format!("loss {:.4} · {rate:.0} windows/s", s.loss));
        })?;
        save(trainer, &log)?;
    }
    bar.finish();
    if trainer.step_count() == first {
        save(trainer, &log)?;
    }
    eprintln!(
        "wrote {} (EMA weights at step {}), {}, {}",
        a.output.display(),
        trainer.step_count(),
        csv_path.display(),
        png_path.display()
    );
    Ok(())
}

fn write_log(csv: &Path, png: &Path, log: &[StepStats]) -> Result<()> {
    let mut text = String::from("step,loss,grad_norm,lr\n");
    for s in log {
        text.push_str(&format!("{},{},{},{}\n", s.step, s.loss, s.grad_norm, s.lr));
    }
    crate::tensors::write_atomic(csv, text.as_bytes())?;
    let points: Vec<(u64, f32)> = log.iter().map(|s| (s.step, s.loss)).collect();
    let name = png
        .file_name()
        .map(|n| {
            n.to_string_lossy()
                .trim_end_matches(".loss.png")
                .to_string()
        })
        .unwrap_or_default();
    crate::plot::loss_curve(&format!("Training loss of {name}"), &points, png)
}

/// The log so far: empty for a fresh run, the rows up to the resumed step otherwise.
fn read_log(path: &Path, step: u64, resume: bool) -> Result<Vec<StepStats>> {
    if !resume || !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let parsed = (|| {
            Some(StepStats {
                step: f.first()?.parse().ok()?,
                loss: f.get(1)?.parse().ok()?,
                grad_norm: f.get(2)?.parse().ok()?,
                lr: f.get(3)?.parse().ok()?,
            })
        })();
        match parsed {
            Some(s) if s.step <= step => out.push(s),
            Some(_) => {}
            None => bail!(
                "{}: line {} is not step,loss,grad_norm,lr",
                path.display(),
                i + 1
            ),
        }
    }
    Ok(out)
}
