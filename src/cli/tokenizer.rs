//! `forcing tokenizer train|encode|decode` (SPEC §5; the image tokenizer of
//! docs/tokenizer.md for camera modalities).

use crate::data::{Dataset, OutKind};
use crate::error::{Error, Result};
use crate::tensors::{self, Out, TensorFile};
use crate::tokenizer::image::metrics;
use crate::tokenizer::{
    Encoders, ImageTokenizer, ImageTokenizerConfig, LrSchedule, Supervision, Tokenizer,
    TokenizerConfig,
};
use crate::{bail, ensure};
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand)]
pub enum Command {
    /// Train a PointNet + diffusion-decoder autoencoder on a dataset's point
    /// clouds, or a patch autoencoder on one of its camera modalities.
    Train {
        /// The dataset config (TOML) whose point clouds or frames it learns.
        #[arg(long)]
        dataset: PathBuf,
        /// The modality to learn from: a camera modality trains an image
        /// tokenizer (default: every point cloud modality).
        #[arg(long)]
        modality: Option<String>,
        /// Tokenizer config JSON (point clouds: widths, z, points; frames:
        /// patch, embed, hidden, z); defaults of docs/tokenizer.md otherwise.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the tokenizer goes (`pointnet-ae/1`, or `patch-ae/1` for frames).
        #[arg(long)]
        output: PathBuf,
        /// Frames only: a PNG of eight training frames above their
        /// reconstructions.
        #[arg(long)]
        grid: Option<PathBuf>,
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
        /// A modality of the dataset (typically a privileged ground truth of
        /// the objects' positions) whose standardised values the latent's
        /// first dimensions are trained to carry, beside the reconstruction
        /// (docs/tokenizer.md, "A supervised latent").
        #[arg(long)]
        supervise: Option<String>,
        /// The weight of `--supervise`'s mean squared error against the
        /// reconstruction's.
        #[arg(long, default_value_t = 1.0, requires = "supervise")]
        supervise_weight: f32,
    },
    /// Encode point clouds `points [B,N,3]` (raw units), or frames
    /// `frames [B,C,H,W]` with an image tokenizer, into latents `z [B,Z]`.
    Encode {
        /// The tokenizer (`pointnet-ae/1` or `patch-ae/1`).
        #[arg(long)]
        tokenizer: PathBuf,
        /// Tensor `points [B,N,3]` or `frames [B,C,H,W]` (f32, raw units).
        #[arg(long)]
        input: PathBuf,
        /// Where tensor `z [B,Z]` goes.
        #[arg(long)]
        output: PathBuf,
    },
    /// Reconstruction error of an image tokenizer on a dataset's frames
    /// (MSE, PSNR and SSIM over every frame of the camera modality).
    Eval {
        /// The image tokenizer (`patch-ae/1`).
        #[arg(long)]
        tokenizer: PathBuf,
        /// The dataset config (TOML), e.g. held-out episodes.
        #[arg(long)]
        dataset: PathBuf,
        /// The camera modality.
        #[arg(long)]
        modality: String,
        /// A PNG of eight frames above their reconstructions.
        #[arg(long)]
        grid: Option<PathBuf>,
        /// One JSON object on stdout instead of the line on stderr.
        #[arg(long)]
        json: bool,
    },
    /// DDPM-sample point clouds `points [B,N,3]` from latents `z [B,Z]`, or
    /// decode frames `frames [B,C,H,W]` with an image tokenizer.
    Decode {
        /// The tokenizer (`pointnet-ae/1` or `patch-ae/1`).
        #[arg(long)]
        tokenizer: PathBuf,
        /// Tensor `z [B,Z]` (f32).
        #[arg(long)]
        input: PathBuf,
        /// Where tensor `points [B,N,3]` (or `frames [B,C,H,W]`) goes.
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
            grid,
            steps,
            batch,
            lr,
            lr_end,
            seed,
            cloud_shift,
            supervise,
            supervise_weight,
        } => {
            let lr = LrSchedule {
                start: lr,
                end: lr_end.unwrap_or(lr),
            };
            lr.check()?;
            let ds = Dataset::load(&dataset)?;
            let o = TrainOptions {
                steps,
                batch,
                lr,
                seed,
                cloud_shift,
                supervise: supervise.map(|m| (m, supervise_weight)),
            };
            let outs = ds.out_modalities();
            let camera = outs.iter().position(|m| {
                matches!(m.kind, OutKind::Image(_)) && modality.as_deref() == Some(&m.name)
            });
            if let Some(i) = camera {
                ensure!(
                    cloud_shift == 0.0 && o.supervise.is_none(),
                    "--cloud-shift and --supervise apply to point clouds, not the camera modality '{}'",
                    outs[i].name
                );
                let (frames, n, shape) = camera_frames(&ds, i)?;
                let tok = train_image_on(&frames, n, shape, config.as_deref(), &o)?;
                tok.save(&output)?;
                eprintln!("wrote {}", output.display());
                let r = Reconstruction::of(&tok, &outs[i].name, frames, n, shape)?;
                eprintln!("{}", r.line(&outs[i].name));
                if let Some(g) = &grid {
                    r.grid(&tok, &outs[i].name, g)?;
                }
                return Ok(());
            }
            ensure!(
                grid.is_none(),
                "--grid draws camera frames; pick a camera modality with --modality"
            );
            let cfg = match config {
                Some(p) => {
                    let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
                    TokenizerConfig::from_json(&text)
                        .map_err(|e| Error::Msg(format!("{}: {e}", p.display())))?
                }
                None => TokenizerConfig::default(),
            };
            let (tok, count, n) = train_on(&ds, &dataset, modality.as_deref(), cfg, &o)?;
            tok.save(&output)?;
            eprintln!("wrote {} ({count} clouds of {n} points)", output.display());
        }
        Command::Eval {
            tokenizer,
            dataset,
            modality,
            grid,
            json,
        } => {
            let Some(tok) = Encoders::load(&[&tokenizer])?.image else {
                bail!(
                    "{}: not an image tokenizer; eval measures patch-ae/1 files",
                    tokenizer.display()
                );
            };
            let ds = Dataset::load(&dataset)?;
            let outs = ds.out_modalities();
            let Some(i) = outs.iter().position(|m| m.name == modality) else {
                bail!("{}: no modality named '{modality}'", dataset.display());
            };
            let (frames, n, shape) = camera_frames(&ds, i)?;
            let r = Reconstruction::of(&tok, &modality, frames, n, shape)?;
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "frames": r.n, "mse": r.mse, "psnr_db": r.psnr(), "ssim": r.ssim
                    })
                );
            } else {
                eprintln!("{}", r.line(&modality));
            }
            if let Some(g) = &grid {
                r.grid(&tok, &modality, g)?;
            }
        }
        Command::Encode {
            tokenizer,
            input,
            output,
        } => {
            if let Some(tok) = Encoders::load(&[&tokenizer])?.image {
                let c = &tok.config;
                let mut f = TensorFile::read(&input)?;
                let want = [None, Some(c.channels), Some(c.height), Some(c.width)];
                let (shape, frames) = f.take_f32("frames", &want)?;
                super::inputs::no_extra(&f)?;
                let z = tok.encode(&frames, shape[0])?;
                let out = [("z".into(), vec![shape[0], c.z], Out::F32(&z))];
                return tensors::write(&output, &out, None);
            }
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
            if let Some(tok) = Encoders::load(&[&tokenizer])?.image {
                let c = &tok.config;
                ensure!(
                    points.is_none(),
                    "--points applies to point cloud tokenizers, not the image tokenizer {}",
                    tokenizer.display()
                );
                let mut f = TensorFile::read(&input)?;
                let (shape, z) = f.take_f32("z", &[None, Some(c.z)])?;
                super::inputs::no_extra(&f)?;
                let frames = tok.decode(&z, shape[0])?;
                let dims = vec![shape[0], c.channels, c.height, c.width];
                return tensors::write(
                    &output,
                    &[("frames".into(), dims, Out::F32(&frames))],
                    None,
                );
            }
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
    /// The modality the latent is supervised by, and the term's weight.
    pub supervise: Option<(String, f32)>,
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
        crate::prepare::shifted_features(
            ds,
            &w,
            &Default::default(),
            o.cloud_shift,
            o.seed ^ 0xC10D,
        )?
    } else {
        w.data.clone()
    };
    let spans = ds.spans();
    let supervised = match &o.supervise {
        None => None,
        Some((name, _)) => {
            let j = outs.iter().position(|m| &m.name == name).ok_or_else(|| {
                Error::Msg(format!(
                    "--supervise: {} has no modality named '{name}'",
                    dataset.display()
                ))
            })?;
            ensure!(
                !picked.contains(&j) && !matches!(outs[j].kind, OutKind::Image(_)),
                "--supervise: '{name}' is a point cloud or camera modality; name a vector of the dataset"
            );
            ensure!(
                outs[j].dim <= cfg.z,
                "--supervise: '{name}' has {} values, more than the latent's {}",
                outs[j].dim,
                cfg.z
            );
            Some(j)
        }
    };
    let mut clouds = Vec::new();
    let mut targets = Vec::new();
    for row in data.chunks_exact(w.dim) {
        for &i in &picked {
            clouds.extend_from_slice(&row[spans[i].clone()]);
            if let Some(j) = supervised {
                targets.extend_from_slice(&row[spans[j].clone()]);
            }
        }
    }
    let count = w.batch * picked.len();
    // Standardised as the denoiser's features are, so every supervised
    // value weighs alike.
    if let Some(j) = supervised {
        crate::prepare::stats(&targets, outs[j].dim).normalize(&mut targets);
    }
    let sup = supervised
        .zip(o.supervise.as_ref())
        .map(|(j, &(_, weight))| Supervision {
            targets: &targets,
            dim: outs[j].dim,
            weight,
        });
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
        sup,
        |step, loss| {
            bar.set_position(step as u64);
            bar.set_message(format!("loss {loss:.4}"));
        },
    )?;
    bar.finish();
    Ok((tok, count, n))
}

/// Every frame of the camera modality `i` of `ds` (`[n, C, H, W]`), with
/// its layout.
fn camera_frames(ds: &Dataset, i: usize) -> Result<(Vec<f32>, usize, crate::config::ImageShape)> {
    let outs = ds.out_modalities();
    let OutKind::Image(s) = outs[i].kind else {
        bail!("modality '{}' is not a camera modality", outs[i].name);
    };
    let w = ds.windows(1, 1)?;
    let span = ds.spans()[i].clone();
    let frames = w
        .data
        .chunks_exact(w.dim)
        .flat_map(|row| row[span.clone()].iter().copied())
        .collect();
    Ok((frames, w.batch, s))
}

/// Trains an image tokenizer on `n` camera frames of shape `s`, with the
/// widths of the JSON at `config` (defaults otherwise).
fn train_image_on(
    frames: &[f32],
    n: usize,
    s: crate::config::ImageShape,
    config: Option<&Path>,
    o: &TrainOptions,
) -> Result<ImageTokenizer> {
    let cfg = match config {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
            ImageTokenizerConfig::from_json_for(&text, s.channels, s.height, s.width)
                .map_err(|e| Error::Msg(format!("{}: {e}", p.display())))?
        }
        None => ImageTokenizerConfig::for_frame(s.channels, s.height, s.width),
    };
    let mut tok = ImageTokenizer::init(cfg, o.seed)?;
    tok.fit_norm(frames, n)?;
    let bar = super::progress::bar(o.steps as u64, "image tokenizer");
    tok.train(frames, n, o.steps, o.batch, o.lr, o.seed, |step, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.4}"));
    })?;
    bar.finish();
    Ok(tok)
}

/// An image tokenizer's reconstructions of a camera modality's frames.
struct Reconstruction {
    frames: Vec<f32>,
    recon: Vec<f32>,
    n: usize,
    shape: crate::config::ImageShape,
    mse: f64,
    /// Mean SSIM over the frames.
    ssim: f64,
}

impl Reconstruction {
    /// `tok`'s reconstructions of `n` frames of the camera modality `name`.
    fn of(
        tok: &ImageTokenizer,
        name: &str,
        frames: Vec<f32>,
        n: usize,
        shape: crate::config::ImageShape,
    ) -> Result<Reconstruction> {
        let c = &tok.config;
        ensure!(
            (shape.channels, shape.height, shape.width) == (c.channels, c.height, c.width),
            "modality '{}' has frames of {} × {} × {}, the tokenizer reads {} × {} × {}",
            name,
            shape.channels,
            shape.height,
            shape.width,
            c.channels,
            c.height,
            c.width
        );
        let recon = tok.decode(&tok.encode(&frames, n)?, n)?;
        let dim = c.frame_dim();
        let ssim = frames
            .chunks_exact(dim)
            .zip(recon.chunks_exact(dim))
            .map(|(a, b)| metrics::ssim(a, b, c.channels, c.height, c.width))
            .sum::<f64>()
            / n as f64;
        Ok(Reconstruction {
            mse: metrics::mse(&frames, &recon),
            frames,
            recon,
            n,
            shape,
            ssim,
        })
    }

    fn psnr(&self) -> f64 {
        metrics::psnr(self.mse)
    }

    fn line(&self, name: &str) -> String {
        let s = self.shape;
        format!(
            "'{name}': {} frames of {} × {} × {}: reconstruction MSE {:.5}, PSNR {:.1} dB, SSIM {:.3}",
            self.n,
            s.channels,
            s.height,
            s.width,
            self.mse,
            self.psnr(),
            self.ssim
        )
    }

    /// Eight frames, evenly spaced, above their reconstructions.
    fn grid(&self, tok: &ImageTokenizer, name: &str, path: &Path) -> Result<()> {
        let dim = tok.config.frame_dim();
        let cols = 8.min(self.n);
        let picks: Vec<usize> = (0..cols).map(|k| k * self.n / cols).collect();
        let take = |v: &[f32]| -> Vec<f32> {
            picks
                .iter()
                .flat_map(|&f| v[f * dim..(f + 1) * dim].iter().copied())
                .collect()
        };
        let columns: Vec<String> = picks.iter().map(|f| format!("frame {f}")).collect();
        crate::plot::FrameGrid {
            title: &format!(
                "'{name}': frames and their reconstructions (PSNR {:.1} dB, SSIM {:.3})",
                self.psnr(),
                self.ssim
            ),
            rows: &[
                ("frame".to_string(), take(&self.frames)),
                ("reconstruction".to_string(), take(&self.recon)),
            ],
            channels: self.shape.channels,
            height: self.shape.height,
            width: self.shape.width,
            columns: &columns,
        }
        .write(path)?;
        eprintln!("wrote {}", path.display());
        Ok(())
    }
}
