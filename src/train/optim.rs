//! The optimiser every trainer shares: AdamW with decoupled weight decay
//! (Loshchilov & Hutter, as PyTorch's `torch.optim.AdamW`), a learning-rate
//! schedule, global gradient-norm clipping and an exponential moving average
//! of the weights.

use super::StepStats;
use crate::error::Result;
use crate::model::{Layout, Linear};
use crate::tensors::{Out, TensorFile};
use serde::{Deserialize, Serialize};

/// AdamW hyper-parameters. The betas are f64 so that a recipe given in
/// decimal (Luo & Hu's 0.9, 0.999) keeps its exact bias corrections under
/// `Rounding::F64`; the moments always use them rounded to f32.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f32,
    pub weight_decay: f32,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// Where a step's scalar factors (the bias corrections, the clip factor)
/// are rounded to f32. The two give the same update up to the last bit of
/// the weights; each trainer keeps the one its results were made with, so
/// checkpoints stay byte for byte what they were.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rounding {
    /// The denoiser's and the FDP residual's: the betas' powers from their
    /// f32 values, `sqrt(1 − β2^t)` rounded and divided by, the gradient
    /// norm rounded before the clip factor is formed.
    F32,
    /// The tokenizer's: the betas' powers from their f64 values, and
    /// `1/sqrt(1 − β2^t)` and the clip factor formed in f64, rounded once.
    F64,
}

/// The learning rate over a run of `total` steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LrSchedule {
    /// `lr_at`: a linear warm-up, then a cosine decay to `lr·min_ratio`.
    WarmupCosine {
        lr: f32,
        warmup: u64,
        total: u64,
        min_ratio: f32,
    },
    /// `start` for the first half of the steps, then a straight line to
    /// `end` at the last step (Luo & Hu's decay of 1e-3 to 1e-4).
    HoldLinear { start: f32, end: f32, total: u64 },
}

impl LrSchedule {
    /// The rate of step `t` (0-based).
    pub fn at(&self, t: u64) -> f32 {
        match *self {
            LrSchedule::WarmupCosine {
                lr,
                warmup,
                total,
                min_ratio,
            } => lr_at(t, lr, warmup, total, min_ratio),
            LrSchedule::HoldLinear { start, end, total } => {
                let (step, half) = (t + 1, total / 2);
                if step <= half {
                    return start;
                }
                let f = (step - half) as f64 / (total - half) as f64;
                (start as f64 + (end as f64 - start as f64) * f) as f32
            }
        }
    }
}

/// How a run updates its parameters after every backward: everything of
/// the optimiser but its state (`OptimState`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Optimiser {
    pub schedule: LrSchedule,
    pub adamw: AdamWConfig,
    pub rounding: Rounding,
    /// Global gradient-norm clip.
    pub grad_clip: f32,
    /// The EMA's decay (with the warm-up of `ema_decay_at`); `None` for a
    /// run whose product is its raw weights (the tokenizer), which keeps the
    /// EMA at its start and spends no pass on it.
    pub ema_decay: Option<f32>,
}

/// Which parameters weight decay shrinks: 1 for the weight matrices of the
/// linears, 0 for biases, LayerNorm affines and `embed.pos` — decaying
/// those pulls norms towards 0 and positions towards each other without
/// regularising anything (the usual GPT/ViT practice).
pub fn decay_mask(layout: &Layout) -> Vec<bool> {
    weights_mask(layout.len, &layout.linears())
}

/// `decay_mask` for any flat buffer of `len` values holding `linears` (the
/// FDP residual's layout as much as the denoiser's).
pub fn weights_mask(len: usize, linears: &[Linear]) -> Vec<bool> {
    let mut mask = vec![false; len];
    for lin in linears {
        mask[lin.w..lin.w + lin.out * lin.inp].fill(true);
    }
    mask
}

/// One AdamW update of `params` with `grads` at step `t` (1-based) and
/// learning rate `lr`, as PyTorch computes it: `p ← p·(1 − lr·λ)` on decayed
/// entries, then `p ← p − lr·m̂/(sqrt(v̂) + eps)` with bias-corrected moments,
/// the scalars rounded as `rounding` says.
#[allow(clippy::too_many_arguments)]
pub fn adamw_step(
    cfg: &AdamWConfig,
    rounding: Rounding,
    t: u64,
    lr: f32,
    decay: &[bool],
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let (b1, b2) = (cfg.beta1 as f32, cfg.beta2 as f32);
    let (pow1, pow2) = match rounding {
        Rounding::F32 => ((b1 as f64).powi(t as i32), (b2 as f64).powi(t as i32)),
        Rounding::F64 => (cfg.beta1.powi(t as i32), cfg.beta2.powi(t as i32)),
    };
    let (bc1, bc2) = (1.0 - pow1, 1.0 - pow2);
    let step = (lr as f64 / bc1) as f32;
    let shrink = 1.0 - lr * cfg.weight_decay;
    let moments = |p: &mut f32, g: f32, m: &mut f32, v: &mut f32, dec: bool| {
        if dec {
            *p *= shrink;
        }
        *m = b1 * *m + (1.0 - b1) * g;
        *v = b2 * *v + (1.0 - b2) * g * g;
    };
    let entries = params
        .iter_mut()
        .zip(grads)
        .zip(m.iter_mut())
        .zip(v.iter_mut())
        .zip(decay);
    match rounding {
        Rounding::F32 => {
            let bc2_sqrt = bc2.sqrt() as f32;
            for ((((p, &g), m), v), &dec) in entries {
                moments(p, g, m, v, dec);
                *p -= step * *m / ((*v).sqrt() / bc2_sqrt + cfg.eps);
            }
        }
        Rounding::F64 => {
            let inv_bc2_sqrt = (1.0 / bc2.sqrt()) as f32;
            for ((((p, &g), m), v), &dec) in entries {
                moments(p, g, m, v, dec);
                *p -= step * *m / ((*v).sqrt() * inv_bc2_sqrt + cfg.eps);
            }
        }
    }
}

/// Learning rate at step `t` (0-based) of `total`: linear warm-up from
/// `lr/warmup` to `lr` over the first `warmup` steps, then cosine decay to
/// `lr·min_ratio` at the last step.
pub fn lr_at(t: u64, lr: f32, warmup: u64, total: u64, min_ratio: f32) -> f32 {
    if t < warmup {
        return lr * (t + 1) as f32 / warmup as f32;
    }
    let span = total.saturating_sub(warmup).max(1);
    let frac = ((t - warmup) as f64 / span as f64).min(1.0);
    let cos = 0.5 * (1.0 + (std::f64::consts::PI * frac).cos());
    (lr as f64 * (min_ratio as f64 + (1.0 - min_ratio as f64) * cos)) as f32
}

/// Scales `grads` so their global L2 norm is at most `max_norm` (PyTorch's
/// `clip_grad_norm_`: factor `max_norm/(norm + 1e-6)` when above), the
/// factor rounded as `rounding` says. Returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut [f32], max_norm: f32, rounding: Rounding) -> f32 {
    let norm = grads
        .iter()
        .map(|&g| (g as f64) * (g as f64))
        .sum::<f64>()
        .sqrt();
    let factor = match rounding {
        Rounding::F32 => {
            let norm = norm as f32;
            (norm > max_norm).then(|| max_norm / (norm + 1e-6))
        }
        Rounding::F64 => (norm > max_norm as f64).then(|| (max_norm as f64 / (norm + 1e-6)) as f32),
    };
    if let Some(s) = factor {
        for g in grads.iter_mut() {
            *g *= s;
        }
    }
    norm as f32
}

/// The EMA decay used after update `t` (1-based): `min(decay, (1+t)/(10+t))`,
/// the usual warm-up so the average of a short run is not dominated by the
/// random initial weights.
pub fn ema_decay_at(decay: f32, t: u64) -> f32 {
    decay.min((1.0 + t as f32) / (10.0 + t as f32))
}

/// `ema ← β·ema + (1 − β)·params`.
pub fn ema_update(ema: &mut [f32], params: &[f32], beta: f32) {
    for (e, &p) in ema.iter_mut().zip(params) {
        *e = beta * *e + (1.0 - beta) * p;
    }
}

/// The optimiser's side of a run, everything but the parameters it updates:
/// the step count, the gradient buffer, the Adam moments, the EMA of the
/// weights and the decay mask. Every trainer holds one, so they all update
/// and save alike.
pub struct OptimState {
    step: u64,
    grads: Vec<f32>,
    adam_m: Vec<f32>,
    adam_v: Vec<f32>,
    ema: Vec<f32>,
    decay: Vec<bool>,
}

impl OptimState {
    /// A fresh run from `params`: the EMA starts equal to them, the moments
    /// at zero. `decay` is `decay_mask` of their layout.
    pub fn fresh(params: &[f32], decay: Vec<bool>) -> OptimState {
        let zeros = vec![0.0; params.len()];
        OptimState {
            step: 0,
            grads: zeros.clone(),
            adam_m: zeros.clone(),
            adam_v: zeros,
            ema: params.to_vec(),
            decay,
        }
    }

    /// Steps done so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The EMA of the parameters.
    pub fn ema(&self) -> &[f32] {
        &self.ema
    }

    /// The gradient buffer, zeroed for the next backward to accumulate into.
    pub fn zeroed_grads(&mut self) -> &mut [f32] {
        self.grads.fill(0.0);
        &mut self.grads
    }

    /// The end of every trainer's step, after the backward filled the
    /// gradients: refuse a non-finite loss or gradient, clip the gradient
    /// norm, take the learning rate of this step, one AdamW step of
    /// `params`, then the EMA.
    pub fn finish(&mut self, opt: &Optimiser, loss: f32, params: &mut [f32]) -> Result<StepStats> {
        let n = self.step + 1;
        crate::ensure!(
            loss.is_finite(),
            "step {n}: the loss is not finite ({loss}); lower the learning rate"
        );
        let grad_norm = clip_grad_norm(&mut self.grads, opt.grad_clip, opt.rounding);
        crate::ensure!(
            grad_norm.is_finite(),
            "step {n}: the gradient is not finite (loss {loss}); lower the learning rate"
        );
        let lr = opt.schedule.at(self.step);
        self.step = n;
        adamw_step(
            &opt.adamw,
            opt.rounding,
            self.step,
            lr,
            &self.decay,
            params,
            &self.grads,
            &mut self.adam_m,
            &mut self.adam_v,
        );
        if let Some(decay) = opt.ema_decay {
            ema_update(&mut self.ema, params, ema_decay_at(decay, self.step));
        }
        Ok(StepStats {
            step: self.step,
            loss,
            grad_norm,
            lr,
        })
    }

    /// The tensors a training state saves of the optimiser (the step goes in
    /// the metadata).
    pub fn tensors(&self) -> [(String, Vec<usize>, Out<'_>); 3] {
        let len = vec![self.ema.len()];
        [
            ("ema".to_string(), len.clone(), Out::F32(&self.ema)),
            ("adam.m".to_string(), len.clone(), Out::F32(&self.adam_m)),
            ("adam.v".to_string(), len, Out::F32(&self.adam_v)),
        ]
    }

    /// Takes back from `file` what `tensors` saved, for a run at `step` whose
    /// parameters have the decay mask `decay`.
    pub fn take(file: &mut TensorFile, step: u64, decay: Vec<bool>) -> Result<OptimState> {
        let len = decay.len();
        let mut take =
            |name: &str| -> Result<Vec<f32>> { Ok(file.take_f32(name, &[Some(len)])?.1) };
        Ok(OptimState {
            step,
            grads: vec![0.0; len],
            ema: take("ema")?,
            adam_m: take("adam.m")?,
            adam_v: take("adam.v")?,
            decay,
        })
    }
}
