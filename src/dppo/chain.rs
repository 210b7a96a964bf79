//! The denoising chain as a policy (DPPO, Ren et al. 2024, §4). With η > 0
//! and a floor under σ, every DDIM step of a plan's targets is a Gaussian,
//! `x_next ~ N(μ_θ(x), σ²·I)` with `μ = c_x0·x̂0 + c_eps·ε̂` (SPEC §4), so a
//! plan's likelihood is the product of its steps' and its gradient needs
//! nothing but the head output's. Sampling records each step's input, so an
//! update can recompute μ under new weights.

use crate::backend::Forward;
use crate::config::Prediction;
use crate::error::Result;
use crate::level::{Block, Blocks};
use crate::prediction::{eps_hat, x0_hat};
use crate::rng::Rng;
use crate::sampler::{DdimStep, SampleOptions};
use crate::schedule::Schedule;
use crate::{bail, ensure};

/// The recorded chain of one plan (a window of batch 1).
#[derive(Clone, Debug, PartialEq)]
pub struct Chain {
    /// `[T, D]`: conditions as fed, discards' noise, targets' initial noise.
    pub x: Vec<f32>,
    pub blocks: Blocks,
    /// Indices into `x` of the target values, in row-major order.
    pub targets: Vec<usize>,
    /// `[S + 1, targets]`: the target values before each step and after the last.
    pub path: Vec<f32>,
    /// Per step, `log p(x_next | x)` of the draw under the weights that
    /// sampled it, without the constant `−n·ln(σ·sqrt(2π))` (the same
    /// under any weights, so ratios never need it).
    pub logp: Vec<f32>,
}

impl Chain {
    /// The target values after step `s` (`s = 0`: the initial noise).
    pub fn at(&self, s: usize) -> &[f32] {
        let n = self.targets.len();
        &self.path[s * n..(s + 1) * n]
    }

    /// The window fed to step `s`: `x` with the targets where the chain was.
    pub fn window_at(&self, s: usize, out: &mut [f32]) {
        out.copy_from_slice(&self.x);
        for (&i, &v) in self.targets.iter().zip(self.at(s)) {
            out[i] = v;
        }
    }

    /// The sampled plan: `x` with the targets at their final values.
    pub fn plan(&self) -> Vec<f32> {
        let mut out = self.x.clone();
        self.window_at(self.logp.len(), &mut out);
        out
    }
}

/// The steps of a chain: levels `trail[s] → trail[s + 1]` and their DDIM
/// coefficients, for the options a chain is sampled with.
#[derive(Clone, Debug)]
pub struct Steps {
    pub trail: Vec<usize>,
    pub coeffs: Vec<DdimStep>,
    pub prediction: Prediction,
}

impl Steps {
    /// Every step must be a Gaussian (σ > 0) and x̂0 unclipped: a clamp or
    /// a deterministic step would make the likelihood miss how μ moves.
    pub fn new(schedule: &Schedule, prediction: Prediction, opts: &SampleOptions) -> Result<Steps> {
        crate::sampler::check_noise(opts)?;
        ensure!(
            opts.clip.is_none(),
            "a policy-gradient chain cannot clip x̂0 (clip {:?}): sample a v_prediction or sample model unclipped",
            opts.clip
        );
        let trail = schedule.trailing_steps(opts.steps)?;
        let coeffs: Vec<DdimStep> = trail
            .windows(2)
            .map(|w| DdimStep::new(schedule, w[0], w[1], opts.eta, opts.min_sigma))
            .collect();
        if let Some(s) = coeffs.iter().position(|c| c.sigma <= 0.0) {
            bail!(
                "DDIM step {s} (level {} → {}) has σ = 0: give eta > 0 and min_sigma > 0",
                trail[s],
                trail[s + 1]
            );
        }
        Ok(Steps {
            trail,
            coeffs,
            prediction,
        })
    }

    pub fn len(&self) -> usize {
        self.coeffs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.coeffs.is_empty()
    }

    /// μ of step `s` for a target entry at `x` with head output `o`.
    #[inline]
    pub fn mean(&self, s: usize, x: f32, o: f32) -> f32 {
        let c = &self.coeffs[s];
        c.c_x0 * x0_hat(self.prediction, c.here, x, o)
            + c.c_eps * eps_hat(self.prediction, c.here, x, o)
    }

    /// ∂μ/∂o of step `s`: x̂0 and ε̂ are affine in o for every prediction type.
    pub fn mean_slope(&self, s: usize) -> f32 {
        self.mean(s, 0.0, 1.0) - self.mean(s, 0.0, 0.0)
    }
}

/// A window to plan: `[T, D]` values, its `[1, T, M]` blocks and the seed
/// of its noise.
pub type Window = (Vec<f32>, Blocks, u64);

/// Samples one chain per window, all in one batch: `windows[b]` is a `[T,
/// D]` window with its `[1, T, M]` blocks and the seed of its noise. Each
/// chain draws what `sampler::sample` draws for its window alone with that
/// seed (the initial noise, then z per step), so a batched plan is the plan
/// the streaming runtime would make.
pub fn sample_chains(f: &mut dyn Forward, windows: &[Window], steps: &Steps) -> Result<Vec<Chain>> {
    let cfg = f.model().config.clone();
    let (dx, m_count, k) = (cfg.feature_dim(), cfg.n_modalities(), cfg.levels as u32);
    let batch = windows.len();
    ensure!(batch > 0, "no windows to sample");
    let t_len = windows[0].1.steps;
    let spans = cfg.spans();
    let mut rngs = Vec::with_capacity(batch);
    let mut chains = Vec::with_capacity(batch);
    for (x, blocks, seed) in windows {
        ensure!(
            blocks.batch == 1 && blocks.steps == t_len && blocks.modalities == m_count,
            "every window of a batch needs [1, {t_len}, {m_count}] blocks"
        );
        crate::forward::check_window(&cfg, x, 1, t_len)?;
        crate::fusion::check_blocks(&f.model().layout, &cfg, blocks)?;
        let mut rng = Rng::new(*seed);
        let noise = rng.normals(x.len());
        let mut x = x.clone();
        let mut targets = Vec::new();
        for t in 0..t_len {
            for (m, span) in spans.iter().enumerate() {
                let b = blocks.block[t * m_count + m];
                if b == Block::Condition {
                    continue;
                }
                for i in t * dx + span.start..t * dx + span.end {
                    x[i] = noise[i];
                    if b == Block::Target {
                        targets.push(i);
                    }
                }
            }
        }
        let start: Vec<f32> = targets.iter().map(|&i| x[i]).collect();
        chains.push(Chain {
            x,
            blocks: blocks.clone(),
            targets,
            path: start,
            logp: Vec::with_capacity(steps.len()),
        });
        rngs.push(rng);
    }
    let w = t_len * dx;
    let mut cur = vec![0.0f32; batch * w];
    let mut levels = vec![0u32; batch * t_len * m_count];
    let mut out = vec![0.0f32; batch * w];
    let mut z = vec![0.0f32; w];
    for s in 0..steps.len() {
        for (b, ch) in chains.iter().enumerate() {
            ch.window_at(s, &mut cur[b * w..(b + 1) * w]);
            let lv = &mut levels[b * t_len * m_count..(b + 1) * t_len * m_count];
            ch.blocks
                .levels_with_targets_at(steps.trail[s] as u32, k, lv);
        }
        f.forward(&cur, &levels, batch, t_len, &mut out)?;
        let sigma = steps.coeffs[s].sigma;
        for (b, (ch, rng)) in chains.iter_mut().zip(&mut rngs).enumerate() {
            rng.fill_normal(&mut z);
            let mut logp = 0.0f64;
            for &i in &ch.targets {
                let j = b * w + i;
                ch.path.push(steps.mean(s, cur[j], out[j]) + sigma * z[i]);
                logp -= 0.5 * (z[i] as f64).powi(2);
            }
            ch.logp.push(logp as f32);
        }
    }
    Ok(chains)
}
