//! `forcing simulate`: the model as an action-conditioned simulator (§3 of
//! "Multimodal Representation Learning for Multisensory Video Simulation").
//! Over held-out dataset windows, the `dynamics` mode predicts the
//! future point cloud or camera frame latents from the history and the
//! recorded actions (a fused model's senses are discarded in the future,
//! never predicted); the tokenizer decodes them, and the per-step latent MSE
//! and Chamfer distance to the recorded clouds, or the frames' MSE, PSNR and
//! SSIM (that paper's Tables 1, 3 and 6), show how the prediction drifts
//! (its Fig. 3b).
//! `--drop-sense` discards named senses at every step, the test-time missing
//! modalities of its Table 1b and Table 6.

use super::inputs;
use crate::config::{Config, ImageShape, Role};
use crate::data::{Dataset, McapOut, OutKind};
use crate::error::{Error, Result};
use crate::level::{Mode, ModeSpec};
use crate::sampler::SampleOptions;
use crate::tokenizer::image::metrics;
use crate::tokenizer::{chamfer, Encoders, ImageTokenizer, Tokenizer};
use crate::{bail, ensure, prepare};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The model (`denoiser/1`) whose `dynamics` mode predicts the clouds or frames.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The tokenizers the model was trained with (they decode the latents):
    /// `pointnet-ae/1` for clouds, `patch-ae/1` for frames; repeat the flag for both.
    #[arg(long, required = true)]
    tokenizer: Vec<PathBuf>,
    /// The dataset config (TOML) the windows come from.
    #[arg(long)]
    dataset: PathBuf,
    /// The point cloud or camera modality to predict (default: the first
    /// point cloud, else the first camera modality).
    #[arg(long)]
    modality: Option<String>,
    /// History steps given to the model (recorded observations and actions).
    #[arg(long, default_value_t = 3)]
    history: usize,
    /// Future steps predicted from the recorded actions.
    #[arg(long, default_value_t = 5)]
    future: usize,
    /// Windows to roll out (held out: the last ones of the dataset).
    #[arg(long, default_value_t = 8)]
    windows: usize,
    /// DDIM steps per prediction.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Seed of the sampler's noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Predicted and recorded clouds (PointCloud2) or frames (Image) on
    /// /forcing/simulate/{predicted,recorded}.
    #[arg(long)]
    output_mcap: Option<PathBuf>,
    /// Frames only: a PNG strip of the first windows' recorded and predicted
    /// future frames.
    #[arg(long)]
    frames_png: Option<PathBuf>,
    /// Where the model runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Print `{"windows", "modality", "dropped", "future": [{"step", "latent_mse", "chamfer"}]}`
    /// (frames: `"mse", "psnr_db", "ssim"` for `"chamfer"`, and the same of the tokenizer's
    /// reconstruction, `recon_*`, and of the last history frame held, `last_*`) instead of a table.
    #[arg(long)]
    json: bool,
    /// Senses to discard at test time, comma-separated: their entries are
    /// discards (noise at level K) at every step, history included. A fused
    /// model's senses are its `fusion.senses`; a plain model's are its
    /// observations that are not point clouds.
    #[arg(long = "drop-sense", value_delimiter = ',', value_name = "NAME")]
    drop_sense: Vec<String>,
}

/// The modality indices of the senses named by `--drop-sense`, refused with
/// one line when a name is unknown, not a sense, or given twice. From the
/// model's config alone, so a bad name is refused before the dataset is
/// read; a plain model's point cloud observations are refused by the caller.
fn dropped_senses(c: &Config, names: &[String]) -> Result<Vec<usize>> {
    let senses: Vec<usize> = match crate::fusion::Fusion::resolve(c)? {
        Some(f) => f.senses,
        None => (0..c.n_modalities())
            .filter(|&m| c.modalities[m].role == Role::Observation)
            .collect(),
    };
    let mut out = Vec::with_capacity(names.len());
    for name in names {
        let m = c
            .modality_index(name)
            .map_err(|e| Error::Msg(format!("--drop-sense: {e}")))?;
        if !senses.contains(&m) {
            let list: Vec<&str> = senses
                .iter()
                .map(|&i| c.modalities[i].name.as_str())
                .collect();
            bail!(
                "--drop-sense: '{name}' is not a sense of this model (its senses: {})",
                if list.is_empty() {
                    "none".to_string()
                } else {
                    list.join(", ")
                }
            );
        }
        ensure!(!out.contains(&m), "--drop-sense: '{name}' is given twice");
        out.push(m);
    }
    Ok(out)
}

/// What decodes the predicted modality, and how a prediction is scored.
enum Decoded<'a> {
    Cloud(&'a Tokenizer),
    Frame(&'a ImageTokenizer, ImageShape),
}

pub fn run(a: Args, verbose: bool) -> Result<()> {
    let (model, mut engine) = inputs::open(&a.checkpoint, &a.device, verbose)?;
    let c = &model.config;
    let dropped = dropped_senses(c, &a.drop_sense)?;
    let enc = Encoders::load(&a.tokenizer)?;
    let ds = Dataset::load(&a.dataset)?;
    prepare::check_modalities(&c.modalities, &prepare::model_modalities(&ds, &enc))?;
    let outs = ds.out_modalities();
    let is_frame = |i: usize| matches!(outs[i].kind, OutKind::Image(_));
    let m = match &a.modality {
        Some(name) => c.modality_index(name)?,
        None => match (0..outs.len()).find(|&i| outs[i].is_points()) {
            Some(i) => i,
            None => match (0..outs.len()).find(|&i| is_frame(i)) {
                Some(i) => i,
                None => bail!(
                    "{}: the dataset has no point cloud or camera modality",
                    a.dataset.display()
                ),
            },
        },
    };
    let name = &c.modalities[m].name;
    let decoded = match (outs[m].kind, &enc.cloud, &enc.image) {
        (OutKind::Points, Some(t), _) => Decoded::Cloud(t),
        (OutKind::Image(s), _, Some(t)) => Decoded::Frame(t, s),
        (OutKind::Points, None, _) => {
            bail!("modality '{name}' is a point cloud: pass its tokenizer (pointnet-ae/1)")
        }
        (OutKind::Image(_), _, None) => {
            bail!("modality '{name}' is a camera modality: pass its image tokenizer (patch-ae/1)")
        }
        (OutKind::Vector, _, _) => {
            bail!("modality '{name}' is not a point cloud or camera modality")
        }
    };
    ensure!(
        a.frames_png.is_none() || matches!(decoded, Decoded::Frame(..)),
        "--frames-png draws camera frames; '{name}' is a point cloud"
    );
    ensure!(a.windows >= 1, "--windows must be at least 1");
    for &d in &dropped {
        let what = if outs[d].is_points() {
            "a point cloud"
        } else {
            "the predicted modality"
        };
        ensure!(
            !outs[d].is_points() && d != m,
            "--drop-sense: '{}' is {what}, not a sense",
            c.modalities[d].name
        );
    }
    let steps = a.history + a.future;
    let all = ds.windows(steps, steps)?;
    let take = a.windows.min(all.batch);
    let first = all.batch - take;
    let w = crate::data::Windows {
        batch: take,
        steps,
        dim: all.dim,
        data: all.data[first * steps * all.dim..].to_vec(),
        stamps: all.stamps[first * steps..].to_vec(),
        episode: all.episode[first..].to_vec(),
    };
    let mut x = prepare::features(&ds, &w, &enc)?;
    let truth_latent = x.clone();
    model.stats.normalize(&mut x);
    let mut spec = ModeSpec::new(Mode::Dynamics, a.history, a.future);
    spec.missing = a.drop_sense.clone();
    let plan = spec.plan(c)?.repeat(take);
    let opts = SampleOptions {
        seed: a.seed,
        ..SampleOptions::defaults(engine.model().config.prediction(), a.steps)
    };
    let mut pred = engine.sample(&x, &plan, None, &opts)?;
    model.stats.denormalize(&mut pred);

    let (dx, span) = (c.feature_dim(), c.span(m));
    let raw_off: usize = outs[..m].iter().map(|o| o.dim).sum();
    let raw_dim = outs[m].dim;
    let mut mc = a.output_mcap.as_ref().map(|_| McapOut::new()).transpose()?;
    let bar = super::progress::bar((take * a.future) as u64, "decoding");
    // Per future step: latent MSE and the decoded scores (Chamfer, or
    // frame MSE, PSNR and SSIM), each averaged over the windows.
    let mut rows: Vec<(usize, f64, Vec<f64>)> = Vec::new();
    // The strip's frames: per window drawn, recorded then predicted.
    let strip_windows = take.min(2);
    let mut strip: Vec<(Vec<f32>, Vec<f32>)> = vec![(Vec::new(), Vec::new()); strip_windows];
    for f in 0..a.future {
        let t = a.history + f;
        let mut mse = 0.0f64;
        // Clouds: Chamfer. Frames: MSE, PSNR and SSIM of the prediction, of
        // the tokenizer's reconstruction and of the last history frame.
        let n_scores = if matches!(decoded, Decoded::Cloud(_)) {
            1
        } else {
            9
        };
        let mut scores = vec![0.0f64; n_scores];
        for b in 0..take {
            let at = (b * steps + t) * dx;
            let z = &pred[at + span.start..at + span.end];
            let z_true = &truth_latent[at + span.start..at + span.end];
            mse += z
                .iter()
                .zip(z_true)
                .map(|(p, q)| ((p - q) as f64).powi(2))
                .sum::<f64>()
                / span.len() as f64;
            let truth = &w.data[(b * steps + t) * w.dim + raw_off..][..raw_dim];
            let stamp = w.stamps[b * steps + t];
            match decoded {
                Decoded::Cloud(tok) => {
                    let n = raw_dim / 3;
                    let seed = a.seed.wrapping_add((b * steps + t) as u64);
                    let cloud = tok.decode(z, 1, n, seed)?;
                    scores[0] += chamfer(&cloud, n, truth, n)? as f64;
                    if let Some(mc) = mc.as_mut() {
                        mc.point_cloud("/forcing/simulate/predicted", stamp, &cloud)?;
                        mc.point_cloud("/forcing/simulate/recorded", stamp, truth)?;
                    }
                }
                Decoded::Frame(tok, s) => {
                    let frame = tok.decode(z, 1)?;
                    // Two references: the tokenizer's own reconstruction of
                    // the recorded frame (the best a latent can score) and
                    // the last history frame held (the trivial predictor).
                    let recon = tok.decode(z_true, 1)?;
                    let last_at = (b * steps + a.history - 1) * w.dim + raw_off;
                    let last = &w.data[last_at..last_at + raw_dim];
                    for (k, guess) in [&frame[..], &recon, last].into_iter().enumerate() {
                        let e = metrics::mse(guess, truth);
                        scores[3 * k] += e;
                        scores[3 * k + 1] += metrics::psnr(e);
                        scores[3 * k + 2] +=
                            metrics::ssim(guess, truth, s.channels, s.height, s.width);
                    }
                    if let Some(mc) = mc.as_mut() {
                        mc.frame("/forcing/simulate/predicted", stamp, s, &frame)?;
                        mc.frame("/forcing/simulate/recorded", stamp, s, truth)?;
                    }
                    if let Some((rec, prd)) = strip.get_mut(b) {
                        rec.extend_from_slice(truth);
                        prd.extend_from_slice(&frame);
                    }
                }
            }
            bar.inc(1);
        }
        scores.iter_mut().for_each(|v| *v /= take as f64);
        rows.push((f + 1, mse / take as f64, scores));
    }
    bar.finish_and_clear();
    if let (Some(mc), Some(path)) = (mc, &a.output_mcap) {
        mc.finish(path)?;
    }
    if let (Decoded::Frame(_, s), Some(path)) = (&decoded, &a.frames_png) {
        let mut grid_rows = Vec::new();
        for (k, (rec, prd)) in strip.into_iter().enumerate() {
            grid_rows.push((format!("window {} recorded", k + 1), rec));
            grid_rows.push((format!("window {} predicted", k + 1), prd));
        }
        let columns: Vec<String> = (1..=a.future).map(|f| format!("step +{f}")).collect();
        crate::plot::FrameGrid {
            title: &format!(
                "'{name}': recorded and predicted future frames ({} history steps)",
                a.history
            ),
            rows: &grid_rows,
            channels: s.channels,
            height: s.height,
            width: s.width,
            columns: &columns,
        }
        .write(path)?;
    }
    let frames = matches!(decoded, Decoded::Frame(..));
    if a.json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(s, l, sc)| {
                if frames {
                    serde_json::json!({
                        "step": s, "latent_mse": l, "mse": sc[0], "psnr_db": sc[1], "ssim": sc[2],
                        "recon_mse": sc[3], "recon_psnr_db": sc[4], "recon_ssim": sc[5],
                        "last_mse": sc[6], "last_psnr_db": sc[7], "last_ssim": sc[8]
                    })
                } else {
                    serde_json::json!({"step": s, "latent_mse": l, "chamfer": sc[0]})
                }
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "windows": take,
                "modality": name,
                "dropped": a.drop_sense,
                "future": v
            })
        );
    } else {
        let dropped = if a.drop_sense.is_empty() {
            String::new()
        } else {
            format!(", without {}", a.drop_sense.join(", "))
        };
        println!(
            "action-conditioned simulation of '{name}' over {take} held-out windows ({} history steps{dropped})",
            a.history
        );
        if frames {
            println!("| future step | latent MSE | frame MSE | PSNR (dB) | SSIM | tokenizer's reconstruction: PSNR | SSIM | last frame held: PSNR | SSIM |");
            println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
            for (s, l, sc) in rows {
                println!(
                    "| {s} | {l:.4} | {:.5} | {:.2} | {:.3} | {:.2} | {:.3} | {:.2} | {:.3} |",
                    sc[0], sc[1], sc[2], sc[4], sc[5], sc[7], sc[8]
                );
            }
        } else {
            println!("| future step | latent MSE | Chamfer |");
            println!("| --- | --- | --- |");
            for (s, l, sc) in rows {
                println!("| {s} | {l:.4} | {:.5} |", sc[0]);
            }
        }
    }
    Ok(())
}
