//! `forcing train`: the MDF objective on a dataset config, with a progress
//! bar, a CSV loss log and a PNG loss curve next to the checkpoint, atomic
//! checkpoints at an interval, and a bit-for-bit `--resume`.

use super::progress;
use crate::checkpoint;
use crate::config::Config;
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::model::Denoiser;
use crate::prepare;
use crate::tokenizer::Tokenizer;
use crate::train::{StepStats, TrainConfig, Trainer};
use crate::{bail, ensure};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    dataset: PathBuf,
    /// Model config JSON. `modalities` may be left out (taken from the
    /// dataset); `prediction` defaults to `v_prediction` here (SPEC §3).
    #[arg(long)]
    config: PathBuf,
    /// The checkpoint (EMA weights). Beside it: `NAME.state.safetensors`
    /// (everything `--resume` needs), `NAME.loss.csv`, `NAME.loss.png`.
    #[arg(long)]
    output: PathBuf,
    /// A frozen point cloud tokenizer: point cloud modalities become latents.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Total optimiser steps (the length of the learning-rate schedule).
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Training window length T.
    #[arg(long, default_value_t = 10)]
    window: usize,
    /// Step between window starts in each episode.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue from `NAME.state.safetensors` (same dataset and flags).
    #[arg(long)]
    resume: bool,
    /// Stop (saving everything) once this step is reached, e.g. to split a run.
    #[arg(long)]
    stop_after: Option<u64>,
    /// Write the checkpoint, state and logs every this many steps.
    #[arg(long, default_value_t = 500)]
    save_every: u64,
}

/// `dir/NAME.ext` → `dir/NAME.<suffix>`.
fn beside(path: &Path, suffix: &str) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}.{suffix}"))
}

fn model_config(path: &Path, ds: &Dataset, tok: Option<&Tokenizer>) -> Result<Config> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::Msg(format!("{}: bad config: {e}", path.display())))?;
    let Some(obj) = v.as_object_mut() else {
        bail!("{}: bad config: not a JSON object", path.display());
    };
    let data_mods = prepare::model_modalities(ds, tok);
    obj.entry("modalities")
        .or_insert_with(|| serde_json::to_value(&data_mods).expect("JSON"));
    obj.entry("prediction")
        .or_insert_with(|| "v_prediction".into());
    let cfg = Config::from_json(&v.to_string())
        .map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
    prepare::check_modalities(&cfg.modalities, &data_mods)
        .map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
    Ok(cfg)
}

pub fn run(a: Args) -> Result<()> {
    let ds = Dataset::load(&a.dataset)?;
    let tok = a.tokenizer.as_deref().map(Tokenizer::load).transpose()?;
    let cfg = model_config(&a.config, &ds, tok.as_ref())?;
    ensure!(
        a.window <= cfg.max_len,
        "--window {} exceeds the config's max_len {}",
        a.window,
        cfg.max_len
    );
    let w = ds.windows(a.window, a.stride)?;
    let mut x = prepare::features(&ds, &w, tok.as_ref())?;
    let d = cfg.feature_dim();
    let stats = prepare::stats(&x, d);
    stats.normalize(&mut x);
    let shape = [w.batch, w.steps, d];
    let state_path = beside(&a.output, "state.safetensors");
    let csv_path = beside(&a.output, "loss.csv");
    let png_path = beside(&a.output, "loss.png");
    let mut trainer = if a.resume {
        let t = Trainer::resume(&state_path, x, shape)?;
        ensure!(
            t.model().config == cfg,
            "{}: saved for another model config",
            state_path.display()
        );
        t
    } else {
        let mut model = Denoiser::init(cfg, a.seed)?;
        model.stats = stats;
        let tc = TrainConfig {
            batch: a.batch,
            total_steps: a.steps,
            lr: a.lr,
            warmup_steps: (a.steps / 10).min(200),
            seed: a.seed,
            ..TrainConfig::default()
        };
        Trainer::new(model, x, shape, tc)?
    };
    let total = trainer.config().total_steps;
    let until = a.stop_after.unwrap_or(total).min(total);
    ensure!(a.save_every >= 1, "--save-every must be at least 1");
    let mut log = read_log(&csv_path, trainer.step_count(), a.resume)?;
    eprintln!(
        "training on {} windows of T = {} (D = {}), {} parameters, {} steps, batch {}",
        w.batch,
        w.steps,
        d,
        trainer.model().param_count(),
        total,
        trainer.config().batch
    );
    let bar = progress::bar(total, "train");
    bar.set_position(trainer.step_count());
    let start = std::time::Instant::now();
    let first = trainer.step_count();
    while trainer.step_count() < until {
        let chunk =
            (until - trainer.step_count()).min(a.save_every - trainer.step_count() % a.save_every);
        let batch = trainer.config().batch as f64;
        trainer.train(chunk, |s: &StepStats| {
            log.push(*s);
            let rate = (s.step - first) as f64 * batch / start.elapsed().as_secs_f64().max(1e-9);
            bar.set_position(s.step);
            bar.set_message(format!("loss {:.4} · {rate:.0} windows/s", s.loss));
        })?;
        save_all(&trainer, &a.output, &state_path, &csv_path, &png_path, &log)?;
    }
    bar.finish();
    if trainer.step_count() == first {
        save_all(&trainer, &a.output, &state_path, &csv_path, &png_path, &log)?;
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

fn save_all(
    t: &Trainer,
    ck: &Path,
    state: &Path,
    csv: &Path,
    png: &Path,
    log: &[StepStats],
) -> Result<()> {
    checkpoint::save(&t.ema_model(), ck)?;
    t.save(state)?;
    let mut text = String::from("step,loss,grad_norm,lr\n");
    for s in log {
        text.push_str(&format!("{},{},{},{}\n", s.step, s.loss, s.grad_norm, s.lr));
    }
    crate::tensors::write_atomic(csv, text.as_bytes())?;
    let losses: Vec<f32> = log.iter().map(|s| s.loss).collect();
    crate::plot::loss_curve(&losses, png)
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
