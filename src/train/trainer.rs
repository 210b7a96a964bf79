//! `Trainer`: MDF training of a `Denoiser` on normalised windows `[N, T, D]`
//! (`DenoiserTask` run by the shared `Training` loop), its run config, and
//! the loss and gradient of a batch.

use super::batch::Batch;
use super::net::{Net, Workspace};
use super::objective::{counted_entries, mse_loss_masked};
use super::optim::{self, AdamWConfig, LrSchedule, Optimiser, Rounding};
use super::split::{self, Part};
use super::state;
use super::trainable::{Resumable, Trainable, Training};
use crate::config::Config;
use crate::cpu::ops::level_embedding_table;
use crate::error::{Error, Result};
use crate::model::{Denoiser, Stats};
use crate::rng::Rng;
use crate::tensors::{Out, TensorFile};
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Training hyper-parameters; saved with the state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Windows per step, drawn uniformly with replacement.
    pub batch: usize,
    /// The planned number of steps: the cosine schedule reaches its floor there.
    pub total_steps: u64,
    /// Peak learning rate.
    pub lr: f32,
    pub warmup_steps: u64,
    /// The final learning rate as a fraction of `lr`.
    pub min_lr_ratio: f32,
    pub adamw: AdamWConfig,
    /// Global gradient-norm clip.
    pub grad_clip: f32,
    /// The EMA's decay (with the warm-up of `optim::ema_decay_at`).
    pub ema_decay: f32,
    /// Fraction of windows with structured levels (`objective::sample_levels`).
    pub structured_rate: f64,
    /// Fraction of windows shaped as a run-time mode's noise matrix
    /// (`objective::mode_levels`), drawn before the structured/uniform choice.
    #[serde(default)]
    pub mode_rate: f64,
    /// The modes mode windows are drawn from (all five when empty): a pure
    /// policy trains on `[Policy]` at `mode_rate` 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub modes: Vec<crate::level::Mode>,
    pub seed: u64,
    /// Modalities the model never sees (FDP's base, SPEC §8): fed as zeros
    /// at level K and left out of the loss. Empty: the ordinary objective.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hide: Vec<String>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            batch: 64,
            total_steps: 10_000,
            lr: 1e-3,
            warmup_steps: 200,
            min_lr_ratio: 0.1,
            adamw: AdamWConfig::default(),
            grad_clip: 1.0,
            ema_decay: 0.999,
            structured_rate: 0.5,
            mode_rate: 0.0,
            modes: Vec::new(),
            seed: 0,
            hide: Vec::new(),
        }
    }
}

/// The largest batch a run may ask for.
pub const MAX_BATCH: usize = 1 << 14;

impl TrainConfig {
    pub fn validate(&self) -> Result<()> {
        // The workspace is allocated for the batch before the first step,
        // so a typo (or a corrupt training state) is refused here.
        ensure!(
            (1..=MAX_BATCH).contains(&self.batch),
            "batch must be in 1..={MAX_BATCH}, got {}",
            self.batch
        );
        ensure!(
            self.total_steps >= 1,
            "the number of steps must be at least 1"
        );
        ensure!(
            self.lr > 0.0 && self.lr.is_finite(),
            "lr must be a positive number, got {}",
            self.lr
        );
        ensure!(
            (0.0..=1.0).contains(&self.min_lr_ratio),
            "min_lr_ratio must be in [0, 1], got {}",
            self.min_lr_ratio
        );
        let a = &self.adamw;
        ensure!(
            (0.0..1.0).contains(&a.beta1) && (0.0..1.0).contains(&a.beta2),
            "AdamW betas must be in [0, 1), got {} and {}",
            a.beta1,
            a.beta2
        );
        ensure!(
            a.eps > 0.0 && a.eps.is_finite(),
            "AdamW eps must be positive, got {}",
            a.eps
        );
        ensure!(
            a.weight_decay >= 0.0 && a.weight_decay.is_finite(),
            "weight decay must be ≥ 0, got {}",
            a.weight_decay
        );
        ensure!(
            self.grad_clip > 0.0 && self.grad_clip.is_finite(),
            "grad_clip must be positive, got {}",
            self.grad_clip
        );
        ensure!(
            (0.0..1.0).contains(&self.ema_decay),
            "ema_decay must be in [0, 1), got {}",
            self.ema_decay
        );
        ensure!(
            (0.0..=1.0).contains(&self.structured_rate),
            "structured_rate must be in [0, 1], got {}",
            self.structured_rate
        );
        ensure!(
            (0.0..=1.0).contains(&self.mode_rate),
            "mode_rate must be in [0, 1], got {}",
            self.mode_rate
        );
        Ok(())
    }

    /// The optimiser of a run by this config: AdamW, the warm-up and cosine
    /// schedule, the clip and the EMA, scalars rounded to f32.
    pub fn optimiser(&self) -> Optimiser {
        Optimiser {
            schedule: LrSchedule::WarmupCosine {
                lr: self.lr,
                warmup: self.warmup_steps,
                total: self.total_steps,
                min_ratio: self.min_lr_ratio,
            },
            adamw: self.adamw,
            rounding: Rounding::F32,
            grad_clip: self.grad_clip,
            ema_decay: Some(self.ema_decay),
        }
    }
}

/// The loss of one batch and its gradient, accumulated into `grads`: `x` is
/// the noised input at `levels`, `x0` and `noise` the clean data and ε it
/// was made from. `ws` must have been built for this batch shape.
#[allow(clippy::too_many_arguments)]
pub fn loss_and_grad(
    model: &Denoiser,
    table: &[f32],
    ws: &mut Workspace,
    x: &[f32],
    levels: &[u32],
    x0: &[f32],
    noise: &[f32],
    d_out: &mut [f32],
    grads: &mut [f32],
) -> f32 {
    loss_and_grad_masked(
        model,
        table,
        ws,
        x,
        levels,
        x0,
        noise,
        &[],
        d_out,
        grads,
        None,
    )
}

/// `loss_and_grad` with the modalities flagged in `hidden` (one flag per
/// modality, or empty for none) left out of the loss
/// (`objective::mse_loss_masked`); with `dx` the gradient with respect to
/// the input `x: [B, T, D]` is added to it.
#[allow(clippy::too_many_arguments)]
pub fn loss_and_grad_masked(
    model: &Denoiser,
    table: &[f32],
    ws: &mut Workspace,
    x: &[f32],
    levels: &[u32],
    x0: &[f32],
    noise: &[f32],
    hidden: &[bool],
    d_out: &mut [f32],
    grads: &mut [f32],
    dx: Option<&mut [f32]>,
) -> f32 {
    let net = Net::of(model, table);
    net.forward(ws, x, levels);
    // With fusion the senses get no diffusion loss and the total is
    // λ1·L_diffusion + λ2·L_SSL + λ3·L_NORM (SPEC §9).
    let fusion = model.layout.fusion.as_ref();
    let with_senses: Vec<bool>;
    let hidden = match fusion {
        Some(f) => {
            with_senses = f
                .fusion
                .is_sense
                .iter()
                .enumerate()
                .map(|(m, &s)| s || hidden.get(m).copied().unwrap_or(false))
                .collect();
            &with_senses[..]
        }
        None => hidden,
    };
    let mse = mse_loss_masked(
        &model.config,
        &model.schedule,
        model.config.prediction(),
        x0,
        noise,
        levels,
        hidden,
        &ws.out,
        d_out,
    );
    let loss = match (ws.fusion(), fusion) {
        (Some(cache), Some(f)) => cache.total_loss(f.fusion.spec.lambda, mse, d_out),
        _ => mse,
    };
    net.backward(ws, d_out, grads, dx);
    loss
}

/// `loss_and_grad_masked` over a batch split into `parts` run in parallel
/// (`split`; a single part runs as the whole batch): `grads +=` the whole
/// batch's gradient, and with `dx` (zeroed, `[B, T, D]`) the gradient with
/// respect to `x`. A fused model's SSL and norm terms are means of their
/// own, so it must come as one part.
#[allow(clippy::too_many_arguments)]
pub fn split_loss_and_grad(
    model: &Denoiser,
    table: &[f32],
    parts: &mut [Part],
    x: &[f32],
    levels: &[u32],
    x0: &[f32],
    noise: &[f32],
    hidden: &[bool],
    grads: &mut [f32],
    dx: Option<&mut [f32]>,
) -> f32 {
    use rayon::prelude::*;
    assert!(
        model.layout.fusion.is_none() || parts.len() == 1,
        "a fused model's losses do not split across parts"
    );
    let c = &model.config;
    let steps = parts[0].ws.steps;
    let (w, wl) = (steps * c.feature_dim(), steps * c.n_modalities());
    if let [one] = parts {
        return loss_and_grad_masked(
            model,
            table,
            &mut one.ws,
            x,
            levels,
            x0,
            noise,
            hidden,
            &mut one.d_out,
            grads,
            dx,
        );
    }
    // Each part's share of dx: the rows of its windows.
    let mut dx_parts: Vec<Option<&mut [f32]>> = match dx {
        Some(all) => {
            let mut rest = all;
            parts
                .iter()
                .map(|p| {
                    let (mine, tail) = std::mem::take(&mut rest).split_at_mut(p.windows.len() * w);
                    rest = tail;
                    Some(mine)
                })
                .collect()
        }
        None => parts.iter().map(|_| None).collect(),
    };
    let losses: Vec<f32> = parts
        .par_iter_mut()
        .zip(dx_parts.par_iter_mut())
        .map(|(p, dxp)| {
            let (r, rl) = (
                p.windows.start * w..p.windows.end * w,
                p.windows.start * wl..p.windows.end * wl,
            );
            p.grads.fill(0.0);
            loss_and_grad_masked(
                model,
                table,
                &mut p.ws,
                &x[r.clone()],
                &levels[rl],
                &x0[r.clone()],
                &noise[r],
                hidden,
                &mut p.d_out,
                &mut p.grads,
                dxp.as_deref_mut(),
            )
        })
        .collect();
    let counts: Vec<usize> = parts
        .iter()
        .map(|p| counted_entries(c, &levels[p.windows.start * wl..p.windows.end * wl], hidden))
        .collect();
    let total = counts.iter().sum::<usize>().max(1) as f32;
    let shares: Vec<f32> = counts.iter().map(|&n| n as f32 / total).collect();
    split::combine(&split::grads_of(parts), &shares, grads);
    for (dxp, &share) in dx_parts.iter_mut().zip(&shares) {
        if let Some(d) = dxp {
            d.iter_mut().for_each(|v| *v *= share);
        }
    }
    losses.iter().zip(&shares).map(|(l, s)| l * s).sum()
}

pub const STATE_FORMAT: &str = "train-state/1";

/// MDF training of a `Denoiser`.
pub type Trainer = Training<DenoiserTask>;

impl Trainer {
    /// A fresh run from `model`'s weights (the EMA starts equal to them) on
    /// `windows: [N, T, D]`, already normalised with `model.stats`.
    pub fn new(
        model: Denoiser,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<Trainer> {
        let seed = cfg.seed;
        let task = DenoiserTask::assemble(model, windows, shape, cfg)?;
        Ok(Training::fresh(task, seed))
    }
}

/// A denoiser with its windows, the run config and the batch's scratch.
pub struct DenoiserTask {
    cfg: TrainConfig,
    model: Denoiser,
    /// Per modality, hidden by `cfg.hide`; empty when nothing is hidden.
    hidden: Vec<bool>,
    table: Vec<f32>,
    windows: Vec<f32>,
    shape: [usize; 3],
    /// The batch's parts, one per thread (`split`).
    parts: Vec<Part>,
    batch: Batch,
}

impl Trainable for DenoiserTask {
    fn params(&self) -> &[f32] {
        &self.model.params
    }

    fn params_mut(&mut self) -> &mut [f32] {
        &mut self.model.params
    }

    fn decay_mask(&self) -> Vec<bool> {
        optim::decay_mask(&self.model.layout)
    }

    fn optimiser(&self) -> Optimiser {
        self.cfg.optimiser()
    }

    /// Randomness: `Batch::draw`.
    fn loss_and_grad(&mut self, rng: &mut Rng, grads: &mut [f32]) -> Result<f32> {
        let c = &self.model.config;
        let senses = self.model.layout.fusion.as_ref().map(|f| &f.fusion);
        let b = &mut self.batch;
        b.draw(
            rng,
            &self.windows,
            self.shape,
            &self.cfg,
            c,
            &self.model.schedule,
            senses,
        )?;
        if !self.hidden.is_empty() {
            crate::model::base_view::apply_base_view(c, &self.hidden, &mut b.x, &mut b.levels);
        }
        Ok(split_loss_and_grad(
            &self.model,
            &self.table,
            &mut self.parts,
            &b.x,
            &b.levels,
            &b.x0,
            &b.noise,
            &self.hidden,
            grads,
            None,
        ))
    }
}

impl Resumable for DenoiserTask {
    type Model = Denoiser;
    const FORMAT: &'static str = STATE_FORMAT;
    const WHAT: &'static str = "a training state";

    fn model(&self) -> &Denoiser {
        &self.model
    }

    fn with_params(&self, params: &[f32]) -> Denoiser {
        Denoiser {
            params: params.to_vec(),
            ..self.model.clone()
        }
    }

    fn save_model(model: &Denoiser, path: &Path) -> Result<()> {
        crate::checkpoint::save(model, path)
    }

    fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    fn model_config(&self) -> String {
        self.model.config.to_json()
    }

    fn data_shape(&self) -> [usize; 3] {
        self.shape
    }

    fn tensors(&self) -> Vec<(String, Vec<usize>, Out<'_>)> {
        let (len, d) = (self.model.params.len(), self.model.config.feature_dim());
        let st = &self.model.stats;
        vec![
            (
                "params".to_string(),
                vec![len],
                Out::F32(&self.model.params),
            ),
            ("stats.mean".to_string(), vec![d], Out::F32(&st.mean)),
            ("stats.std".to_string(), vec![d], Out::F32(&st.std)),
        ]
    }

    fn take_model(file: &mut TensorFile) -> Result<Denoiser> {
        let p = file.path.clone();
        let config = Config::from_json(&state::model_config(file)?)
            .map_err(|e| Error::Msg(format!("{p}: {e}")))?;
        crate::checkpoint::check_fits(file, &config, config.d_model, config.n_layers)?;
        let layout = crate::model::Layout::denoiser(&config);
        let d = config.feature_dim();
        let params = file.take_f32("params", &[Some(layout.len)])?.1;
        let mut take =
            |name: &str, n: usize| -> Result<Vec<f32>> { Ok(file.take_f32(name, &[Some(n)])?.1) };
        let stats = Stats {
            mean: take("stats.mean", d)?,
            std: take("stats.std", d)?,
        };
        Denoiser::from_parts(config, params, stats)
    }

    fn assemble(
        model: Denoiser,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<DenoiserTask> {
        cfg.validate()?;
        let c = &model.config;
        check_windows(c, &windows, shape)?;
        let [_, t, d] = shape;
        let hidden = if cfg.hide.is_empty() {
            Vec::new()
        } else {
            crate::model::base_view::hidden_mask(c, &cfg.hide)
                .map_err(|e| Error::Msg(format!("hide: {e}")))?
        };
        let rows = cfg.batch * t;
        let count = match model.layout.fusion {
            Some(_) => 1,
            None => split::count_for(rows),
        };
        let parts = split::parts(c, model.params.len(), cfg.batch, t, count);
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        let m_count = c.n_modalities();
        Ok(DenoiserTask {
            hidden,
            table,
            windows,
            shape,
            parts,
            batch: Batch::new(rows, d, m_count),
            cfg,
            model,
        })
    }
}

/// Refuses training windows `[N, T, D]` that do not fit the model `c`.
pub(crate) fn check_windows(c: &Config, windows: &[f32], shape: [usize; 3]) -> Result<()> {
    let [n, t, d] = shape;
    ensure!(n >= 1, "no training windows");
    ensure!(
        t >= 1 && t <= c.max_len,
        "training window of {t} steps: the model's max_len is {}",
        c.max_len
    );
    ensure!(
        d == c.feature_dim(),
        "windows have {d} features per step, the model has D = {}",
        c.feature_dim()
    );
    ensure!(
        windows.len() == n * t * d,
        "windows hold {} values, expected N·T·D = {}",
        windows.len(),
        n * t * d
    );
    if let Some(i) = windows.iter().position(|v| !v.is_finite()) {
        bail!(
            "training windows: value {i} (window {}) is not finite",
            i / (t * d)
        );
    }
    Ok(())
}
