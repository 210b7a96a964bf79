//! `forcing tokenizer train|encode|decode` (SPEC §5).

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::tensors::{self, Out, TensorFile};
use crate::tokenizer::{LrSchedule, Tokenizer, TokenizerConfig};
use crate::{bail, ensure};
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand)]
pub enum Command {
    /// Train a PointNet + diffusion-decoder autoencoder on a dataset's point clouds.
    Train {
        /// The dataset config (TOML) whose point clouds it learns.
        #[arg(long)]
        dataset: PathBuf,
        /// The point cloud modality to learn from (default: every point cloud modality).
        #[arg(long)]
        modality: Option<String>,
        /// Tokenizer config JSON (widths, z, points); defaults of docs/tokenizer.md otherwise.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the `pointnet-ae/1` tokenizer goes.
        #[arg(long)]
        output: PathBuf,
        /// Optimiser steps.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// Point clouds per step.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Learning rate (Adam).
        #[arg(long, default_value_t = 1e-3)]
        lr: f32,
        /// The learning rate at the last step, reached linearly over the second
        /// half of the run (Luo & Hu: 1e-4); default: `--lr` throughout.
        #[arg(long)]
        lr_end: Option<f32>,
        /// Seed of the weights, the batches and the noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Translate each observed cloud by its own N(0, M²) draw per axis
        /// (metres), so the latent keeps a calibration error the denoiser
        /// is taught to see through (`train --cloud-shift`). 0: off.
        #[arg(long, default_value_t = 0.0, value_parser = super::train::parse_cloud_shift)]
        cloud_shift: f32,
    },
    /// Encode point clouds `points [B,N,3]` (raw units) into latents `z [B,Z]`.
    Encode {
        /// The tokenizer (`pointnet-ae/1`).
        #[arg(long)]
        tokenizer: PathBuf,
        /// Tensor `points [B,N,3]` (f32, raw units).
        #[arg(long)]
        input: PathBuf,
        /// Where tensor `z [B,Z]` goes.
        #[arg(long)]
        output: PathBuf,
    },
    /// DDPM-sample point clouds `points [B,N,3]` from latents `z [B,Z]`.
    Decode {
        /// The tokenizer (`pointnet-ae/1`).
        #[arg(long)]
        tokenizer: PathBuf,
        /// Tensor `z [B,Z]` (f32).
        #[arg(long)]
        input: PathBuf,
        /// Where tensor `points [B,N,3]` goes.
        #[arg(long)]
        output: PathBuf,
        /// Points per cloud (default: the tokenizer's `points`).
        #[arg(long)]
        points: Option<usize>,
        /// Seed of the decoder's noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Train {
            dataset,
            modality,
            config,
            output,
            steps,
            batch,
            lr,
            lr_end,
            seed,
            cloud_shift,
        } => {
            let lr = LrSchedule {
                start: lr,
                end: lr_end.unwrap_or(lr),
            };
            lr.check()?;
            let ds = Dataset::load(&dataset)?;
            let cfg = match config {
                Some(p) => {
                    let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
                    TokenizerConfig::from_json(&text)
                        .map_err(|e| Error::Msg(format!("{}: {e}", p.display())))?
                }
                None => TokenizerConfig::default(),
            };
            let (tok, count, n) = train_on(
                &ds,
                &dataset,
                modality.as_deref(),
                cfg,
                &TrainOptions {
                    steps,
                    batch,
                    lr,
                    seed,
                    cloud_shift,
                },
            )?;
            tok.save(&output)?;
            eprintln!("wrote {} ({count} clouds of {n} points)", output.display());
        }
        Command::Encode {
            tokenizer,
            input,
            output,
        } => {
            let tok = Tokenizer::load(&tokenizer)?;
            let mut f = TensorFile::read(&input)?;
            let (shape, pts) = f.take_f32("points", &[None, None, Some(3)])?;
            super::inputs::no_extra(&f)?;
            let z = tok.encode(&pts, shape[0], shape[1])?;
            tensors::write(
                &output,
                &[("z".into(), vec![shape[0], tok.config.z], Out::F32(&z))],
                None,
            )?;
        }
        Command::Decode {
            tokenizer,
            input,
            output,
            points,
            seed,
        } => {
            let tok = Tokenizer::load(&tokenizer)?;
            let mut f = TensorFile::read(&input)?;
            let (shape, z) = f.take_f32("z", &[None, Some(tok.config.z)])?;
            super::inputs::no_extra(&f)?;
            let n = points.unwrap_or(tok.config.points);
            let bar = super::progress::spinner(format!(
                "decoding {} clouds of {n} points (200 DDPM steps)",
                shape[0]
            ));
            let pts = tok.decode(&z, shape[0], n, seed)?;
            bar.finish_and_clear();
            tensors::write(
                &output,
                &[("points".into(), vec![shape[0], n, 3], Out::F32(&pts))],
                None,
            )?;
        }
    }
    Ok(())
}

/// How `tokenizer train` trains.
pub(super) struct TrainOptions {
    pub steps: usize,
    pub batch: usize,
    pub lr: LrSchedule,
    pub seed: u64,
    pub cloud_shift: f32,
}

/// Trains a tokenizer of `cfg` on the point clouds of `ds` (the modality
/// named, or every point cloud modality); `dataset` names the dataset in
/// errors. Returns it with the number of clouds and points per cloud.
pub(super) fn train_on(
    ds: &Dataset,
    dataset: &Path,
    modality: Option<&str>,
    mut cfg: TokenizerConfig,
    o: &TrainOptions,
) -> Result<(Tokenizer, usize, usize)> {
    let outs = ds.out_modalities();
    let picked: Vec<usize> = (0..outs.len())
        .filter(|&i| outs[i].is_points() && modality.is_none_or(|m| m == outs[i].name))
        .collect();
    if picked.is_empty() {
        match modality {
            Some(m) => bail!("{}: no point cloud modality named '{m}'", dataset.display()),
            None => bail!(
                "{}: the dataset has no point cloud modality",
                dataset.display()
            ),
        }
    }
    let n = outs[picked[0]].dim / 3;
    ensure!(
        picked.iter().all(|&i| outs[i].dim / 3 == n),
        "point cloud modalities keep different point counts; pick one with --modality"
    );
    cfg.points = n;
    let w = ds.windows(1, 1)?;
    let data = if o.cloud_shift > 0.0 {
        crate::prepare::shifted_features(ds, &w, None, o.cloud_shift, o.seed ^ 0xC10D)?
    } else {
        w.data.clone()
    };
    let spans = ds.spans();
    let mut clouds = Vec::new();
    for row in data.chunks_exact(w.dim) {
        for &i in &picked {
            clouds.extend_from_slice(&row[spans[i].clone()]);
        }
    }
    let count = w.batch * picked.len();
    let mut tok = Tokenizer::init(cfg, o.seed)?;
    tok.fit_affine(&clouds, count, n)?;
    let bar = super::progress::bar(o.steps as u64, "tokenizer");
    tok.train(
        &clouds,
        count,
        n,
        o.steps,
        o.batch,
        o.lr,
        o.seed,
        |step, loss| {
            bar.set_position(step as u64);
            bar.set_message(format!("loss {loss:.4}"));
        },
    )?;
    bar.finish();
    Ok((tok, count, n))
}
