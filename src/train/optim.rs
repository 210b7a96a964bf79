//! The optimiser: AdamW with decoupled weight decay (Loshchilov & Hutter, as
//! PyTorch's `torch.optim.AdamW`), a linear warm-up then cosine learning
//! rate, global gradient-norm clipping and an exponential moving average of
//! the weights.

use crate::model::Layout;
use serde::{Deserialize, Serialize};

/// AdamW hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f32,
    pub beta2: f32,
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

/// Which parameters weight decay shrinks: 1 for the weight matrices of the
/// linears, 0 for biases, LayerNorm affines and `embed.pos` — decaying
/// those pulls norms towards 0 and positions towards each other without
/// regularising anything (the usual GPT/ViT practice).
pub fn decay_mask(layout: &Layout) -> Vec<bool> {
    let mut mask = vec![false; layout.len];
    for lin in layout.linears() {
        mask[lin.w..lin.w + lin.out * lin.inp].fill(true);
    }
    mask
}

/// One AdamW update of `params` with `grads` at step `t` (1-based) and
/// learning rate `lr`, as PyTorch computes it: `p ← p·(1 − lr·λ)` on decayed
/// entries, then `p ← p − lr·m̂/(sqrt(v̂) + eps)` with bias-corrected moments.
#[allow(clippy::too_many_arguments)]
pub fn adamw_step(
    cfg: &AdamWConfig,
    t: u64,
    lr: f32,
    decay: &[bool],
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let (b1, b2) = (cfg.beta1, cfg.beta2);
    let bc1 = 1.0 - (b1 as f64).powi(t as i32);
    let bc2 = 1.0 - (b2 as f64).powi(t as i32);
    let step = (lr as f64 / bc1) as f32;
    let bc2_sqrt = bc2.sqrt() as f32;
    let shrink = 1.0 - lr * cfg.weight_decay;
    for ((((p, &g), m), v), &dec) in params
        .iter_mut()
        .zip(grads)
        .zip(m.iter_mut())
        .zip(v.iter_mut())
        .zip(decay)
    {
        if dec {
            *p *= shrink;
        }
        *m = b1 * *m + (1.0 - b1) * g;
        *v = b2 * *v + (1.0 - b2) * g * g;
        *p -= step * *m / ((*v).sqrt() / bc2_sqrt + cfg.eps);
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
/// `clip_grad_norm_`: factor `max_norm/(norm + 1e-6)` when above). Returns
/// the norm before clipping.
pub fn clip_grad_norm(grads: &mut [f32], max_norm: f32) -> f32 {
    let norm = grads
        .iter()
        .map(|&g| (g as f64) * (g as f64))
        .sum::<f64>()
        .sqrt() as f32;
    if norm > max_norm {
        let s = max_norm / (norm + 1e-6);
        for g in grads.iter_mut() {
            *g *= s;
        }
    }
    norm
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

/// Moments and EMA of a run, beside the parameters they follow.
pub struct OptState<'a> {
    pub params: &'a mut [f32],
    pub grads: &'a mut [f32],
    pub adam_m: &'a mut [f32],
    pub adam_v: &'a mut [f32],
    pub ema: &'a mut [f32],
    pub decay: &'a [bool],
}

/// The update after a backward pass, the same for every trainer: clip the
/// gradient norm, take the learning rate of `step`, one AdamW step, then the
/// EMA. Returns (gradient norm before clipping, learning rate); `step`
/// advances by one.
pub fn update(cfg: &super::TrainConfig, step: &mut u64, s: OptState<'_>) -> (f32, f32) {
    let grad_norm = clip_grad_norm(s.grads, cfg.grad_clip);
    let lr = lr_at(
        *step,
        cfg.lr,
        cfg.warmup_steps,
        cfg.total_steps,
        cfg.min_lr_ratio,
    );
    *step += 1;
    adamw_step(
        &cfg.adamw, *step, lr, s.decay, s.params, s.grads, s.adam_m, s.adam_v,
    );
    ema_update(s.ema, s.params, ema_decay_at(cfg.ema_decay, *step));
    (grad_norm, lr)
}

/// The end of every trainer's step: refuse a non-finite loss, then `update`.
pub fn finish(
    cfg: &super::TrainConfig,
    step: &mut u64,
    loss: f32,
    s: OptState<'_>,
) -> crate::error::Result<super::StepStats> {
    crate::ensure!(
        loss.is_finite(),
        "step {}: the loss is not finite ({loss}); lower the learning rate",
        *step + 1
    );
    let (grad_norm, lr) = update(cfg, step, s);
    Ok(super::StepStats {
        step: *step,
        loss,
        grad_norm,
        lr,
    })
}
