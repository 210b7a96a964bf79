//! `forcing simulate`: the model as an action-conditioned simulator (§3 of
//! "Multimodal Representation Learning for Multisensory Video Simulation").
//! Over held-out dataset windows, the `dynamics` mode predicts the
//! future point cloud latents from the history and the recorded actions (a
//! fused model's senses are discarded in the future, never predicted); the
//! tokenizer decodes them, and the per-step latent MSE and Chamfer distance
//! to the recorded clouds show how the prediction drifts (that paper's Fig. 3b).
//! `--drop-sense` discards named senses at every step, the test-time missing
//! modalities of its Table 1b and Table 6.

use super::inputs;
use crate::config::{Config, Role};
use crate::data::{Dataset, McapOut};
use crate::error::{Error, Result};
use crate::level::{Mode, ModeSpec};
use crate::sampler::SampleOptions;
use crate::tokenizer::{chamfer, Encoders, Tokenizer};
use crate::{bail, ensure, prepare};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The model (`denoiser/1`) whose `dynamics` mode predicts the clouds.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The point cloud tokenizer the model was trained with (decodes the latents).
    #[arg(long)]
    tokenizer: PathBuf,
    /// The dataset config (TOML) the windows come from.
    #[arg(long)]
    dataset: PathBuf,
    /// The point cloud modality to predict (default: the first one).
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
    /// Predicted and recorded clouds as PointCloud2 on /forcing/simulate/{predicted,recorded}.
    #[arg(long)]
    output_mcap: Option<PathBuf>,
    /// Where the model runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Print `{"windows", "modality", "dropped", "future": [{"step", "latent_mse", "chamfer"}]}` instead of a table.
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

pub fn run(a: Args, verbose: bool) -> Result<()> {
    let (model, mut engine) = inputs::open(&a.checkpoint, &a.device, verbose)?;
    let c = &model.config;
    let dropped = dropped_senses(c, &a.drop_sense)?;
    let tok = Tokenizer::load(&a.tokenizer)?;
    let enc = Encoders::from(tok.clone());
    let ds = Dataset::load(&a.dataset)?;
    prepare::check_modalities(&c.modalities, &prepare::model_modalities(&ds, &enc))?;
    let outs = ds.out_modalities();
    let m = match &a.modality {
        Some(name) => c.modality_index(name)?,
        None => match outs.iter().position(|o| o.is_points()) {
            Some(i) => i,
            None => bail!(
                "{}: the dataset has no point cloud modality",
                a.dataset.display()
            ),
        },
    };
    ensure!(
        outs[m].is_points(),
        "modality '{}' is not a point cloud",
        c.modalities[m].name
    );
    ensure!(a.windows >= 1, "--windows must be at least 1");
    for &d in &dropped {
        ensure!(
            !outs[d].is_points(),
            "--drop-sense: '{}' is a point cloud, not a sense",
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
    let n_points = outs[m].dim / 3;
    let mut mc = a.output_mcap.as_ref().map(|_| McapOut::new()).transpose()?;
    let bar = super::progress::bar((take * a.future) as u64, "decoding");
    let mut rows = Vec::new();
    for f in 0..a.future {
        let t = a.history + f;
        let (mut mse, mut cd) = (0.0f64, 0.0f64);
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
            let cloud = tok.decode(z, 1, n_points, a.seed.wrapping_add((b * steps + t) as u64))?;
            let truth = &w.data[(b * steps + t) * w.dim + raw_off..][..outs[m].dim];
            cd += chamfer(&cloud, n_points, truth, n_points)? as f64;
            if let Some(mc) = mc.as_mut() {
                let stamp = w.stamps[b * steps + t];
                mc.point_cloud("/forcing/simulate/predicted", stamp, &cloud)?;
                mc.point_cloud("/forcing/simulate/recorded", stamp, truth)?;
            }
            bar.inc(1);
        }
        rows.push((f + 1, mse / take as f64, cd / take as f64));
    }
    bar.finish_and_clear();
    if let (Some(mc), Some(path)) = (mc, &a.output_mcap) {
        mc.finish(path)?;
    }
    if a.json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|&(s, l, ch)| serde_json::json!({"step": s, "latent_mse": l, "chamfer": ch}))
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "windows": take,
                "modality": c.modalities[m].name,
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
            "action-conditioned simulation of '{}' over {take} held-out windows ({} history steps{dropped})",
            c.modalities[m].name, a.history
        );
        println!("| future step | latent MSE | Chamfer |");
        println!("| --- | --- | --- |");
        for (s, l, ch) in rows {
            println!("| {s} | {l:.4} | {ch:.5} |");
        }
    }
    Ok(())
}
