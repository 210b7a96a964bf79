//! The PPO update over recorded chains (DPPO's objective). Every DDIM step
//! of every plan is one action carrying its episode's advantage A; with the
//! likelihood ratio r = p_θ(x_next | x) / p_old(x_next | x) the loss is the
//! clipped surrogate `−min(r·A, clip(r, 1 − ε, 1 + ε)·A)`, averaged. Its
//! gradient reaches the head output through the Gaussian's log-likelihood,
//! `∂ log p / ∂o = (x_next − μ)/σ² · ∂μ/∂o`, and from there the trainer's
//! backward takes it to the weights.

use super::chain::Steps;
use super::rollout::Episode;
use crate::cpu::ops::level_embedding_table;
use crate::error::Result;
use crate::model::Denoiser;
use crate::rng::Rng;
use crate::train::optim::{self, OptimState};
use crate::train::split::{self, Part};
use crate::train::{AdamWConfig, Net, TrainConfig, Workspace};
use std::collections::HashMap;

#[derive(Clone, Debug, PartialEq)]
pub struct PpoConfig {
    /// ε of the ratio clip.
    pub clip: f32,
    /// Passes over the iteration's steps.
    pub epochs: usize,
    /// Steps (plan, DDIM step) per optimiser step.
    pub minibatch: usize,
    /// Fraction of the steps each epoch draws (without replacement): the
    /// episodes, not the steps within one, carry the signal, so a sample of
    /// the steps costs less and loses little.
    pub fraction: f64,
    pub lr: f32,
    pub grad_clip: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            clip: 0.1,
            epochs: 1,
            minibatch: 1024,
            fraction: 0.25,
            lr: 1e-5,
            grad_clip: 1.0,
        }
    }
}

impl PpoConfig {
    pub fn validate(&self) -> Result<()> {
        crate::ensure!(
            self.clip > 0.0 && self.clip < 1.0,
            "the PPO clip must be in (0, 1), got {}",
            self.clip
        );
        crate::ensure!(self.epochs >= 1, "epochs must be at least 1");
        crate::ensure!(self.minibatch >= 1, "the minibatch must be at least 1");
        crate::ensure!(
            self.fraction > 0.0 && self.fraction <= 1.0,
            "the fraction of steps must be in (0, 1], got {}",
            self.fraction
        );
        Ok(())
    }
}

/// What one update did, averaged over its minibatches.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub loss: f32,
    /// The k3 estimate of KL(old ‖ new), `(r − 1) − ln r`.
    pub approx_kl: f32,
    /// Fraction of steps whose ratio left the clip range.
    pub clip_frac: f32,
    pub grad_norm: f32,
    pub updates: usize,
}

/// The return of an episode: 1 for an insertion less half the fraction of
/// the step limit it took, so a faster insertion is worth more and a
/// failure (which runs to the limit) is worth −0.5.
pub fn episode_return(success: bool, steps: usize, max_steps: usize) -> f32 {
    success as u8 as f32 - 0.5 * steps as f32 / max_steps as f32
}

/// How a plan is credited with what followed it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Credit {
    /// Every plan of an episode carries the episode's return.
    Outcome,
    /// Each plan carries the discounted sum (γ per control step) of the
    /// rewards from its first action on: the step's `episode_return` share
    /// plus the change of `rollout::potential`. Near-term effects dominate,
    /// so a plan that brings the peg onto the hole is credited for it and
    /// not for the rest of the episode's luck.
    Shaped { gamma: f32 },
}

/// The return credited to each plan of an episode.
pub fn plan_returns(ep: &Episode, credit: Credit, max_steps: usize) -> Vec<f32> {
    let whole = episode_return(ep.success, ep.steps, max_steps);
    match credit {
        Credit::Outcome => vec![whole; ep.planned_at.len()],
        Credit::Shaped { gamma } => {
            // r_t for control step t (its action taken from state t).
            let mut to_go = vec![0.0f32; ep.steps + 1];
            for t in (0..ep.steps).rev() {
                let mut r = ep.potential[t + 1] - ep.potential[t] - 0.5 / max_steps as f32;
                if t + 1 == ep.steps && ep.success {
                    r += 1.0;
                }
                to_go[t] = r + gamma * to_go[t + 1];
            }
            ep.planned_at.iter().map(|&t| to_go[t]).collect()
        }
    }
}

/// Group-relative advantages (as GRPO, Shao et al. 2024), per episode and
/// plan: each plan's return less the mean over its scene's `group`
/// rollouts of the plans made at the same index, over the std of all those
/// differences. The simulator is deterministic, so the scene's rollouts
/// differ by the policy's own randomness only.
pub fn advantages(
    episodes: &[Episode],
    group: usize,
    credit: Credit,
    max_steps: usize,
) -> Vec<Vec<f32>> {
    let mut adv: Vec<Vec<f32>> = episodes
        .iter()
        .map(|e| plan_returns(e, credit, max_steps))
        .collect();
    for g in adv.chunks_mut(group) {
        let longest = g.iter().map(Vec::len).max().unwrap_or(0);
        for p in 0..longest {
            let at: Vec<f32> = g.iter().filter_map(|r| r.get(p).copied()).collect();
            let mean = at.iter().sum::<f32>() / at.len() as f32;
            for r in g.iter_mut() {
                if let Some(v) = r.get_mut(p) {
                    *v -= mean;
                }
            }
        }
    }
    let n = adv.iter().map(Vec::len).sum::<usize>().max(1);
    let var = adv.iter().flatten().map(|a| a * a).sum::<f32>() / n as f32;
    let scale = 1.0 / (var.sqrt() + 1e-6);
    adv.iter_mut().flatten().for_each(|a| *a *= scale);
    adv
}

/// The weights being tuned and the optimiser that moves them.
pub struct Learner {
    pub model: Denoiser,
    opt: OptimState,
    cfg: TrainConfig,
    table: Vec<f32>,
    /// Activations by (minibatch, window length), kept for full minibatches,
    /// one set per part of the minibatch (`train::split`).
    ws: HashMap<(usize, usize), Vec<Part>>,
    rng: Rng,
}

impl Learner {
    pub fn new(model: Denoiser, ppo: &PpoConfig, seed: u64) -> Result<Learner> {
        ppo.validate()?;
        // A constant rate, no weight decay (it would pull the tuned weights
        // away from the demonstrations' as much as towards anything).
        let cfg = TrainConfig {
            lr: ppo.lr,
            warmup_steps: 0,
            min_lr_ratio: 1.0,
            total_steps: u64::MAX,
            grad_clip: ppo.grad_clip,
            adamw: AdamWConfig {
                weight_decay: 0.0,
                ..AdamWConfig::default()
            },
            ema_decay: 0.0,
            ..TrainConfig::default()
        };
        cfg.validate()?;
        let opt = OptimState::fresh(&model.params, optim::decay_mask(&model.layout));
        let table = level_embedding_table(model.config.levels, model.config.level_embed_dim);
        Ok(Learner {
            model,
            opt,
            cfg,
            table,
            ws: HashMap::new(),
            rng: Rng::new(seed),
        })
    }

    /// PPO epochs over every step of every episode with a nonzero advantage.
    pub fn update(
        &mut self,
        episodes: &[Episode],
        adv: &[Vec<f32>],
        steps: &Steps,
        ppo: &PpoConfig,
    ) -> Result<UpdateStats> {
        // Units by window length: one minibatch holds one length.
        let mut units: HashMap<usize, Vec<Unit>> = HashMap::new();
        for (e, ep) in episodes.iter().enumerate() {
            for (p, ch) in ep.chains.iter().enumerate() {
                if adv[e][p] == 0.0 {
                    continue;
                }
                let u = units.entry(ch.blocks.steps).or_default();
                u.extend((0..steps.len()).map(|s| (e, p, s)));
            }
        }
        let mut total = UpdateStats::default();
        let mut lens: Vec<usize> = units.keys().copied().collect();
        lens.sort_unstable();
        for _ in 0..ppo.epochs {
            for t_len in &lens {
                let u = units.get_mut(t_len).expect("a key");
                shuffle(&mut self.rng, u);
                let take = ((u.len() as f64 * ppo.fraction).ceil() as usize).max(1);
                for mb in u[..take].chunks(ppo.minibatch) {
                    let s = self.minibatch(episodes, adv, steps, ppo, mb, *t_len)?;
                    total.loss += s.loss;
                    total.approx_kl += s.approx_kl;
                    total.clip_frac += s.clip_frac;
                    total.grad_norm += s.grad_norm;
                    total.updates += 1;
                }
            }
        }
        let n = total.updates.max(1) as f32;
        total.loss /= n;
        total.approx_kl /= n;
        total.clip_frac /= n;
        total.grad_norm /= n;
        Ok(total)
    }

    fn minibatch(
        &mut self,
        episodes: &[Episode],
        adv: &[Vec<f32>],
        steps: &Steps,
        ppo: &PpoConfig,
        mb: &[Unit],
        t_len: usize,
    ) -> Result<UpdateStats> {
        let (c, n_params) = (&self.model.config, self.model.params.len());
        let parts = self.ws.entry((mb.len(), t_len)).or_insert_with(|| {
            split::parts(
                c,
                n_params,
                mb.len(),
                t_len,
                split::count_for(mb.len() * t_len),
            )
        });
        let grads = self.opt.zeroed_grads();
        let net = Net::of(&self.model, &self.table);
        let mut stats = split_surrogate(&net, parts, episodes, adv, steps, ppo.clip, mb, grads);
        let done = self
            .opt
            .finish(&self.cfg.optimiser(), stats.loss, &mut self.model.params)?;
        stats.grad_norm = done.grad_norm;
        stats.updates = 1;
        // A short last minibatch differs in size from iteration to
        // iteration: keeping its activations would pile up one set per size.
        if mb.len() != ppo.minibatch {
            self.ws.remove(&(mb.len(), t_len));
        }
        Ok(stats)
    }
}

/// One (episode, plan, DDIM step) of the recorded rollouts.
pub type Unit = (usize, usize, usize);

/// `surrogate` with its gradient over the units `mb` split into `parts`
/// run in parallel (`train::split`): the surrogate is a mean over units, so
/// the parts' means weighted by their share of the units are the whole's.
#[allow(clippy::too_many_arguments)]
pub fn split_surrogate(
    net: &Net,
    parts: &mut [Part],
    episodes: &[Episode],
    adv: &[Vec<f32>],
    steps: &Steps,
    clip: f32,
    mb: &[Unit],
    grads: &mut [f32],
) -> UpdateStats {
    use rayon::prelude::*;
    if let [one] = parts {
        return surrogate(
            net,
            &mut one.ws,
            episodes,
            adv,
            steps,
            clip,
            mb,
            Some(grads),
        );
    }
    let all: Vec<UpdateStats> = parts
        .par_iter_mut()
        .map(|p| {
            p.grads.fill(0.0);
            let units = &mb[p.windows.clone()];
            surrogate(
                net,
                &mut p.ws,
                episodes,
                adv,
                steps,
                clip,
                units,
                Some(&mut p.grads),
            )
        })
        .collect();
    let shares: Vec<f32> = parts
        .iter()
        .map(|p| p.windows.len() as f32 / mb.len() as f32)
        .collect();
    split::combine(&split::grads_of(parts), &shares, grads);
    let mut stats = UpdateStats::default();
    for (s, &w) in all.iter().zip(&shares) {
        stats.loss += w * s.loss;
        stats.approx_kl += w * s.approx_kl;
        stats.clip_frac += w * s.clip_frac;
    }
    stats
}

/// The clipped surrogate over the units `mb` (all of one window length,
/// `ws` built for them) under the weights of `net`, and with `grads` its
/// gradient, accumulated. `clip` is PPO's ε.
#[allow(clippy::too_many_arguments)]
pub fn surrogate(
    net: &Net,
    ws: &mut Workspace,
    episodes: &[Episode],
    adv: &[Vec<f32>],
    steps: &Steps,
    clip: f32,
    mb: &[Unit],
    grads: Option<&mut [f32]>,
) -> UpdateStats {
    let c = net.config;
    let (dx, m_count, k) = (c.feature_dim(), c.n_modalities(), c.levels as u32);
    let (b, t_len) = (mb.len(), ws.steps);
    let w = t_len * dx;
    let mut x = vec![0.0f32; b * w];
    let mut levels = vec![0u32; b * t_len * m_count];
    for (i, &(e, p, s)) in mb.iter().enumerate() {
        let ch = &episodes[e].chains[p];
        ch.window_at(s, &mut x[i * w..(i + 1) * w]);
        ch.blocks.levels_with_targets_at(
            steps.trail[s] as u32,
            k,
            &mut levels[i * t_len * m_count..(i + 1) * t_len * m_count],
        );
    }
    net.forward(ws, &x, &levels);
    let mut d_out = vec![0.0f32; b * w];
    let mut stats = UpdateStats::default();
    for (i, &(e, p, s)) in mb.iter().enumerate() {
        let ch = &episodes[e].chains[p];
        let sigma = steps.coeffs[s].sigma;
        let next = ch.at(s + 1);
        let mu = |j: usize| steps.mean(s, x[i * w + j], ws.out[i * w + j]);
        let mut logp = 0.0f64;
        for (&j, &xn) in ch.targets.iter().zip(next) {
            logp -= 0.5 * (((xn - mu(j)) / sigma) as f64).powi(2);
        }
        let ratio = (logp - ch.logp[s] as f64).exp() as f32;
        let a = adv[e][p];
        let clipped = ratio.clamp(1.0 - clip, 1.0 + clip);
        stats.loss -= (ratio * a).min(clipped * a);
        stats.approx_kl += (ratio - 1.0) - ratio.ln();
        stats.clip_frac += (ratio != clipped) as u8 as f32;
        // The surrogate follows r·A until the clip takes over in A's
        // direction; there it is flat.
        let active = if a >= 0.0 {
            ratio < 1.0 + clip
        } else {
            ratio > 1.0 - clip
        };
        if !active {
            continue;
        }
        // ∂loss/∂log p = −A·r / B; ∂log p/∂o = (x_next − μ)/σ²·∂μ/∂o.
        let g = -a * ratio / b as f32 * steps.mean_slope(s) / (sigma * sigma);
        for (&j, &xn) in ch.targets.iter().zip(next) {
            d_out[i * w + j] = g * (xn - mu(j));
        }
    }
    stats.loss /= b as f32;
    stats.approx_kl /= b as f32;
    stats.clip_frac /= b as f32;
    if let Some(grads) = grads {
        net.backward(ws, &d_out, grads, None);
    }
    stats
}

/// Fisher–Yates.
fn shuffle<T>(rng: &mut Rng, v: &mut [T]) {
    for i in (1..v.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        v.swap(i, j);
    }
}
