//! `Trainer`: MDF training of a `Denoiser` on normalised windows `[N, T, D]`,
//! deterministic from its seed, with its whole state (step, weights, EMA,
//! Adam moments, RNG) saved to one safetensors file so that a resumed run
//! continues bit for bit.

use super::batch::Batch;
use super::net::{Net, Workspace};
use super::objective::{counted_entries, mse_loss_masked};
use super::optim::{self, AdamWConfig, OptimState};
use super::split::{self, Part};
use crate::config::Config;
use crate::cpu::ops::level_embedding_table;
use crate::error::{Error, Result};
use crate::model::{Denoiser, Stats};
use crate::rng::Rng;
use crate::tensors::{self, Out, TensorFile};
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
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
}

/// What one step did, for progress bars and loss logs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Steps done after this one (1-based).
    pub step: u64,
    pub loss: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    pub lr: f32,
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
    loss_and_grad_masked(model, table, ws, x, levels, x0, noise, &[], d_out, grads)
}

/// `loss_and_grad` with the modalities flagged in `hidden` (one flag per
/// modality, or empty for none) left out of the loss
/// (`objective::mse_loss_masked`).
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
    net.backward(ws, d_out, grads, None);
    loss
}

/// `loss_and_grad_masked` over a batch split into `parts` run in parallel
/// (`split`; a single part runs as the whole batch): `grads +=` the whole
/// batch's gradient. A fused model's SSL and norm terms are means of their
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
        );
    }
    let losses: Vec<f32> = parts
        .par_iter_mut()
        .map(|p| {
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
    losses.iter().zip(&shares).map(|(l, s)| l * s).sum()
}

pub const STATE_FORMAT: &str = "train-state/1";
const KEY_FORMAT: &str = "forcing.format";
const KEY_CONFIG: &str = "forcing.config";
const KEY_TRAIN: &str = "forcing.train";
const KEY_STEP: &str = "forcing.step";
const KEY_RNG: &str = "forcing.rng";
const KEY_DATA: &str = "forcing.data_shape";

#[derive(Serialize, Deserialize)]
struct RngState {
    s: [u64; 4],
    /// The cached Box–Muller normal as f64 bits, so it survives JSON exactly.
    spare: Option<u64>,
}

impl RngState {
    fn of(rng: &Rng) -> RngState {
        let (s, spare) = rng.state();
        RngState {
            s,
            spare: spare.map(f64::to_bits),
        }
    }

    fn rng(&self) -> Rng {
        Rng::from_state(self.s, self.spare.map(f64::from_bits))
    }
}

pub struct Trainer {
    cfg: TrainConfig,
    model: Denoiser,
    opt: OptimState,
    /// Per modality, hidden by `cfg.hide`; empty when nothing is hidden.
    hidden: Vec<bool>,
    table: Vec<f32>,
    windows: Vec<f32>,
    shape: [usize; 3],
    rng: Rng,
    /// The batch's parts, one per thread (`split`).
    parts: Vec<Part>,
    batch: Batch,
}

impl Trainer {
    /// A fresh run from `model`'s weights (the EMA starts equal to them) on
    /// `windows: [N, T, D]`, already normalised with `model.stats`.
    pub fn new(
        model: Denoiser,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<Trainer> {
        let opt = OptimState::fresh(&model.params, optim::decay_mask(&model.layout));
        let rng = Rng::new(cfg.seed);
        Self::assemble(model, windows, shape, cfg, opt, rng)
    }

    fn assemble(
        model: Denoiser,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
        opt: OptimState,
        rng: Rng,
    ) -> Result<Trainer> {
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
        Ok(Trainer {
            opt,
            hidden,
            table,
            windows,
            shape,
            rng,
            parts,
            batch: Batch::new(rows, d, m_count),
            cfg,
            model,
        })
    }

    /// One optimiser step (randomness: `Batch::draw`).
    pub fn step(&mut self) -> Result<StepStats> {
        let c = &self.model.config;
        let senses = self.model.layout.fusion.as_ref().map(|f| &f.fusion);
        let b = &mut self.batch;
        b.draw(
            &mut self.rng,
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
        let loss = split_loss_and_grad(
            &self.model,
            &self.table,
            &mut self.parts,
            &b.x,
            &b.levels,
            &b.x0,
            &b.noise,
            &self.hidden,
            self.opt.zeroed_grads(),
        );
        self.opt.finish(&self.cfg, loss, &mut self.model.params)
    }

    /// `steps` more steps, calling `progress` after each.
    pub fn train(&mut self, steps: u64, mut progress: impl FnMut(&StepStats)) -> Result<()> {
        for _ in 0..steps {
            let s = self.step()?;
            progress(&s);
        }
        Ok(())
    }

    /// Steps done so far.
    pub fn step_count(&self) -> u64 {
        self.opt.step()
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The model with the current (raw, not averaged) weights.
    pub fn model(&self) -> &Denoiser {
        &self.model
    }

    /// The model with the EMA weights, what `eval` and `sample` should use.
    pub fn ema_model(&self) -> Denoiser {
        Denoiser {
            params: self.opt.ema().to_vec(),
            ..self.model.clone()
        }
    }

    /// Saves the whole state atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let len = self.model.params.len();
        let d = self.model.config.feature_dim();
        let st = &self.model.stats;
        let mut list = vec![(
            "params".to_string(),
            vec![len],
            Out::F32(&self.model.params),
        )];
        list.extend(self.opt.tensors());
        list.extend([
            ("stats.mean".to_string(), vec![d], Out::F32(&st.mean)),
            ("stats.std".to_string(), vec![d], Out::F32(&st.std)),
        ]);
        let config = self.model.config.to_json();
        let step = self.opt.step();
        let meta = state_meta(STATE_FORMAT, config, &self.cfg, step, &self.rng, self.shape);
        tensors::write(path, &list, Some(meta))
    }

    /// Continues a run saved by `save` on the same windows: the steps that
    /// follow are bit for bit those the original run would have taken.
    pub fn resume(path: &Path, windows: Vec<f32>, shape: [usize; 3]) -> Result<Trainer> {
        let mut file = TensorFile::read(path)?;
        let p = file.path.clone();
        check_format(&file, STATE_FORMAT, "a training state")?;
        let config = Config::from_json(&meta_text(&file, KEY_CONFIG)?)
            .map_err(|e| Error::Msg(format!("{p}: {e}")))?;
        let (cfg, step, rng) = read_run(&file, shape)?;
        crate::checkpoint::check_fits(&file, &config, config.d_model, config.n_layers)?;
        let layout = crate::model::Layout::denoiser(&config);
        let d = config.feature_dim();
        let params = file.take_f32("params", &[Some(layout.len)])?.1;
        let opt = OptimState::take(&mut file, step, optim::decay_mask(&layout))?;
        let mut take =
            |name: &str, n: usize| -> Result<Vec<f32>> { Ok(file.take_f32(name, &[Some(n)])?.1) };
        let stats = Stats {
            mean: take("stats.mean", d)?,
            std: take("stats.std", d)?,
        };
        let model = Denoiser::from_parts(config, params, stats)?;
        Self::assemble(model, windows, shape, cfg, opt, rng)
    }
}

/// The metadata of a training state in `format` of a model with the config
/// `config` (JSON): with it, what the run needs to go on bit for bit (its
/// config, step, RNG and the shape of its windows).
pub(crate) fn state_meta(
    format: &str,
    config: String,
    cfg: &TrainConfig,
    step: u64,
    rng: &Rng,
    shape: [usize; 3],
) -> HashMap<String, String> {
    HashMap::from([
        (KEY_FORMAT.to_string(), format.to_string()),
        (KEY_CONFIG.to_string(), config),
        (KEY_TRAIN.to_string(), to_json(cfg)),
        (KEY_STEP.to_string(), step.to_string()),
        (KEY_RNG.to_string(), to_json(&RngState::of(rng))),
        (KEY_DATA.to_string(), to_json(&shape)),
    ])
}

/// Refuses a file that is not a training state in `format`; `what` names
/// that kind of state in the error.
pub(crate) fn check_format(file: &TensorFile, format: &str, what: &str) -> Result<()> {
    let saved = meta_text(file, KEY_FORMAT)?;
    ensure!(
        saved == format,
        "{}: format '{saved}' is not {what} ({format})",
        file.path
    );
    Ok(())
}

/// The run a state from `state_meta` goes on with (its config, step and
/// RNG), refused unless it was trained on windows of `shape`.
pub(crate) fn read_run(file: &TensorFile, shape: [usize; 3]) -> Result<(TrainConfig, u64, Rng)> {
    let p = &file.path;
    let cfg: TrainConfig = meta_json(file, KEY_TRAIN)?;
    let rng: RngState = meta_json(file, KEY_RNG)?;
    let saved: [usize; 3] = meta_json(file, KEY_DATA)?;
    ensure!(
        saved == shape,
        "{p}: the run was trained on windows of shape {saved:?}, these are {shape:?}"
    );
    let step: u64 = meta_json(file, KEY_STEP)?;
    Ok((cfg, step, rng.rng()))
}

/// The run a training state of either format goes on with: its config,
/// step and the shape of the windows it was trained on (`forcing inspect`).
pub fn state_run(file: &TensorFile) -> Result<(TrainConfig, u64, [usize; 3])> {
    let shape: [usize; 3] = meta_json(file, KEY_DATA)?;
    let (cfg, step, _) = read_run(file, shape)?;
    Ok((cfg, step, shape))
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

fn to_json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("plain data serialises")
}

fn meta_text(file: &TensorFile, key: &str) -> Result<String> {
    match file.metadata.get(key) {
        Some(v) => Ok(v.clone()),
        None => bail!(
            "{}: no '{key}' in the metadata; not a training state",
            file.path
        ),
    }
}

fn meta_json<T: serde::de::DeserializeOwned>(file: &TensorFile, key: &str) -> Result<T> {
    let text = meta_text(file, key)?;
    serde_json::from_str(&text)
        .map_err(|e| Error::Msg(format!("{}: bad '{key}' in the metadata: {e}", file.path)))
}
