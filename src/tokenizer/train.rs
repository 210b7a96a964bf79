//! Training the tokenizer as an autoencoder with Luo & Hu's objective: per
//! cloud a step `t ~ U{1 … 200}` and noise `ε ~ N(0, I)`, the decoder
//! conditioned on the encoder's `z` predicts ε from
//! `x_t = sqrt(ᾱ_t) x_0 + sqrt(1 − ᾱ_t) ε`, loss = mean squared error over
//! every coordinate. Encoder and decoder train jointly in the shared
//! training loop (`train::Training`) with Luo & Hu's settings: Adam with
//! β = (0.9, 0.999), ε = 1e-8, no weight decay, gradient norm clipped to 10.

use super::{check_points, net, schedule, Tokenizer};
use crate::error::Result;
use crate::rng::Rng;
use crate::train::optim::{self, AdamWConfig, Optimiser, Rounding};
use crate::train::{split, Trainable, Training};
use crate::{bail, ensure};

/// Luo & Hu's Adam: AdamW without weight decay.
pub const ADAM: AdamWConfig = AdamWConfig {
    beta1: 0.9,
    beta2: 0.999,
    eps: 1e-8,
    weight_decay: 0.0,
};
/// Global gradient-norm clip (Luo & Hu's `max_grad_norm`).
pub const MAX_GRAD_NORM: f32 = 10.0;
/// The optimiser both tokenizers train with: Luo & Hu's Adam on the raw
/// weights (no EMA: the tokenizer keeps its raw weights, as Luo & Hu's does),
/// the gradient norm clipped, f64 moments' rounding, at the rates of `schedule`.
pub fn optimiser(schedule: optim::LrSchedule) -> Optimiser {
    Optimiser {
        schedule,
        adamw: ADAM,
        rounding: Rounding::F64,
        grad_clip: MAX_GRAD_NORM,
        ema_decay: None,
    }
}

/// The learning rate Luo & Hu train their autoencoder with; the CLI default.
pub const DEFAULT_LR: f32 = 1e-3;

/// The two learning rates of a run: `start` for the first half of the
/// steps, then linear to `end` at the last step
/// (`optim::LrSchedule::HoldLinear`), as Luo & Hu decay 1e-3 to 1e-4 over
/// their run's second half (a late decay sharpens the latent after the fast
/// early progress a high rate buys). `end == start` is constant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LrSchedule {
    pub start: f32,
    pub end: f32,
}

impl LrSchedule {
    pub fn constant(lr: f32) -> LrSchedule {
        LrSchedule { start: lr, end: lr }
    }

    /// Both rates must be positive and finite.
    pub fn check(&self) -> Result<()> {
        for (name, v) in [
            ("learning rate", self.start),
            ("final learning rate", self.end),
        ] {
            ensure!(
                v.is_finite() && v > 0.0,
                "train: {name} must be positive, got {v}"
            );
        }
        Ok(())
    }

    /// The schedule of a run of `steps` steps.
    pub fn over(&self, steps: usize) -> optim::LrSchedule {
        optim::LrSchedule::HoldLinear {
            start: self.start,
            end: self.end,
            total: steps as u64,
        }
    }

    /// The rate of step `step` (1-based) of `steps`.
    pub fn at(&self, step: usize, steps: usize) -> f32 {
        self.over(steps).at(step as u64 - 1)
    }
}

/// Privileged supervision of the latent: the first `dim` values of each
/// cloud's `z` are pulled to that cloud's target (`targets: [batch, dim]`,
/// standardised) by `weight` times their mean squared error. A latent
/// trained only to reconstruct the scene keeps a small object's position
/// to centimetres (the diffusion loss spends its capacity on every point
/// alike); a recording's privileged ground truth, when it has one, makes
/// the latent carry the object's state to the precision a grasp needs, and
/// the decoder still reads the whole `z`.
#[derive(Clone, Copy, Debug)]
pub struct Supervision<'a> {
    pub targets: &'a [f32],
    pub dim: usize,
    pub weight: f32,
}

impl Supervision<'_> {
    /// One target row per cloud of `clouds`, no wider than the latent `z`,
    /// and a finite weight that is not negative; `what` names the caller.
    fn check(&self, what: &str, clouds: usize, z: usize) -> Result<()> {
        ensure!(
            self.dim <= z && self.targets.len() == clouds * self.dim,
            "{what}: {} targets for {clouds} clouds of {} supervised latent values (z {z})",
            self.targets.len(),
            self.dim
        );
        ensure!(
            self.weight.is_finite() && self.weight >= 0.0,
            "{what}: the supervision weight must be finite and not negative, got {}",
            self.weight
        );
        Ok(())
    }

    /// The clouds `a..b` of the batch.
    fn part(&self, a: usize, b: usize) -> Self {
        Supervision {
            targets: &self.targets[a * self.dim..b * self.dim],
            ..*self
        }
    }
}

/// A training batch: clouds and noise `[batch, n, 3]`, one step in
/// 1..=200 per cloud.
fn check_batch(x0: &[f32], batch: usize, n: usize, t: &[usize], noise: &[f32]) -> Result<()> {
    check_points("loss_and_grad: x0", x0, batch, n)?;
    check_points("loss_and_grad: noise", noise, batch, n)?;
    ensure!(
        t.len() == batch,
        "loss_and_grad: {} steps for {batch} clouds",
        t.len()
    );
    if let Some(s) = t.iter().find(|&&s| s == 0 || s > schedule::STEPS) {
        bail!("loss_and_grad: step {s} is not in 1..={}", schedule::STEPS);
    }
    Ok(())
}

impl Tokenizer {
    /// The training loss for affine-mapped clouds `x0: [batch, n, 3]`, steps
    /// `t[b] ∈ 1..=200` and noise `noise: [batch, n, 3]`, with its gradient
    /// accumulated into `grad` (parameter layout); with `sup`, plus the
    /// latent's supervised term ([`Supervision`]).
    #[allow(clippy::too_many_arguments)]
    pub fn loss_and_grad(
        &self,
        x0: &[f32],
        batch: usize,
        n: usize,
        t: &[usize],
        noise: &[f32],
        sup: Option<Supervision>,
        grad: &mut [f32],
    ) -> Result<f32> {
        check_batch(x0, batch, n, t, noise)?;
        if let Some(s) = &sup {
            s.check("loss_and_grad", batch, self.config.z)?;
        }
        ensure!(
            grad.len() == self.params.len(),
            "loss_and_grad: gradient has {} values, the model {}",
            grad.len(),
            self.params.len()
        );
        let lay = &self.layout;
        let zdim = self.config.z;
        let mut enc = net::encoder_forward(&self.params, lay, x0, batch, n);
        let betas: Vec<f32> = t.iter().map(|&s| self.schedule.beta(s) as f32).collect();
        let ctx = net::context(&betas, enc.z(), zdim);
        let per = n * 3;
        let mut xt = vec![0.0f32; batch * per];
        for (b, &tb) in t.iter().enumerate() {
            let abar = self.schedule.abar(tb);
            let (c0, c1) = (abar.sqrt() as f32, (1.0 - abar).sqrt() as f32);
            let r = b * per..(b + 1) * per;
            for ((o, &x), &e) in xt[r.clone()].iter_mut().zip(&x0[r.clone()]).zip(&noise[r]) {
                *o = c0 * x + c1 * e;
            }
        }
        let (eps, acts) = net::decoder_forward(&self.params, lay, &xt, &ctx, batch, n);
        let count = (batch * per) as f32;
        let mut loss = 0.0f64;
        let mut deps = vec![0.0f32; eps.len()];
        for ((d, &e), &target) in deps.iter_mut().zip(&eps).zip(noise) {
            let diff = e - target;
            loss += (diff as f64) * (diff as f64);
            *d = 2.0 * diff / count;
        }
        let mut dctx = vec![0.0f32; ctx.len()];
        net::decoder_backward(
            &self.params,
            lay,
            &xt,
            &ctx,
            &acts,
            &deps,
            batch,
            n,
            grad,
            &mut dctx,
        );
        // Only z, the tail of each context row, reaches the encoder.
        let mut dz: Vec<f32> = dctx
            .chunks_exact(3 + zdim)
            .flat_map(|row| row[3..].iter().copied())
            .collect();
        let mut loss = loss / count as f64;
        if let Some(s) = sup.filter(|s| s.dim > 0) {
            let m = (batch * s.dim) as f32;
            let mut sq = 0.0f64;
            for ((dzb, zb), yb) in dz
                .chunks_exact_mut(zdim)
                .zip(enc.z().chunks_exact(zdim))
                .zip(s.targets.chunks_exact(s.dim))
            {
                for ((d, &z), &y) in dzb.iter_mut().zip(zb).zip(yb) {
                    let diff = z - y;
                    sq += (diff as f64) * (diff as f64);
                    *d += 2.0 * s.weight * diff / m;
                }
            }
            loss += s.weight as f64 * sq / m as f64;
        }
        net::encoder_backward(&self.params, lay, x0, &mut enc, &dz, batch, n, grad);
        Ok(loss as f32)
    }

    /// [`Tokenizer::loss_and_grad`] with the batch split into one part per
    /// buffer of `parts`, run in parallel. The loss is a mean over clouds
    /// and no layer mixes clouds, so the parts' losses and gradients,
    /// weighted by their share of the batch, are the whole batch's; only the
    /// order of the gradient's sums changes. Each part's products stay on
    /// its own thread (`cpu::gemm::par_for`), which on small clouds beats
    /// splitting every product: the element-wise work and the allocations
    /// run in parallel too. `parts` are scratch gradients in the parameter
    /// layout; `grad +=` the result.
    #[allow(clippy::too_many_arguments)]
    pub fn split_loss_and_grad(
        &self,
        x0: &[f32],
        batch: usize,
        n: usize,
        t: &[usize],
        noise: &[f32],
        sup: Option<Supervision>,
        parts: &mut [Vec<f32>],
        grad: &mut [f32],
    ) -> Result<f32> {
        use rayon::prelude::*;
        check_batch(x0, batch, n, t, noise)?;
        if let Some(s) = &sup {
            s.check("loss_and_grad", batch, self.config.z)?;
        }
        ensure!(
            !parts.is_empty() && parts.iter().all(|p| p.len() == grad.len()),
            "loss_and_grad: the part gradients must match the parameters"
        );
        let count = parts.len().min(batch);
        let per = n * 3;
        let bounds: Vec<(usize, usize)> = (0..count)
            .map(|i| (i * batch / count, (i + 1) * batch / count))
            .collect();
        let losses: Vec<Result<f32>> = parts[..count]
            .par_iter_mut()
            .zip(&bounds)
            .map(|(g, &(a, b))| {
                g.fill(0.0);
                let r = a * per..b * per;
                let sup = sup.map(|s| s.part(a, b));
                self.loss_and_grad(&x0[r.clone()], b - a, n, &t[a..b], &noise[r], sup, g)
            })
            .collect();
        let shares: Vec<f32> = bounds
            .iter()
            .map(|&(a, b)| (b - a) as f32 / batch as f32)
            .collect();
        let mut loss = 0.0f64;
        for (l, &share) in losses.into_iter().zip(&shares) {
            loss += l? as f64 * share as f64;
        }
        let grads: Vec<&[f32]> = parts[..count].iter().map(|g| &g[..]).collect();
        crate::train::split::combine(&grads, &shares, grad);
        Ok(loss as f32)
    }

    /// Trains encoder and decoder jointly on raw clouds
    /// `clouds: [n_clouds, n_points, 3]` for `steps` Adam steps of `batch`
    /// clouds drawn uniformly with replacement, at the learning rates of
    /// `lr` ([`DEFAULT_LR`] is Luo & Hu's start). The stored affine maps the
    /// clouds (call [`Tokenizer::fit_affine`] first for a new tokenizer).
    /// `progress(step, loss)` is called after every step (1-based). From one
    /// seed the RNG draws, per step: the `batch` cloud indices, the `batch`
    /// steps t, then the noise in `[batch, n_points, 3]` order, so a seed
    /// gives the same weights on every run. The optimiser state starts fresh
    /// on every call. `sup` supervises the latent with one target per cloud
    /// (`targets: [n_clouds, dim]`, [`Supervision`]).
    #[allow(clippy::too_many_arguments)]
    pub fn train(
        &mut self,
        clouds: &[f32],
        n_clouds: usize,
        n_points: usize,
        steps: usize,
        batch: usize,
        lr: LrSchedule,
        seed: u64,
        sup: Option<Supervision>,
        mut progress: impl FnMut(usize, f32),
    ) -> Result<()> {
        check_points("train", clouds, n_clouds, n_points)?;
        ensure!(batch > 0, "train: batch must be positive");
        lr.check()?;
        if let Some(s) = &sup {
            s.check("train", n_clouds, self.config.z)?;
        }
        let mapped = self.affine.map(clouds);
        let per = n_points * 3;
        let count = split::count_for(batch * n_points).min(batch);
        let len = self.params.len();
        let task = TokenizerTask {
            tok: self,
            clouds: mapped,
            n_clouds,
            n_points,
            batch,
            lr: lr.over(steps),
            parts: vec![vec![0.0; len]; count],
            x0: vec![0.0; batch * per],
            noise: vec![0.0; batch * per],
            sup: sup.map(|s| (s.targets.to_vec(), s.dim, s.weight)),
            targets: Vec::with_capacity(batch * sup.map_or(0, |s| s.dim)),
        };
        Training::fresh(task, seed).train(steps as u64, |s| progress(s.step as usize, s.loss))
    }
}

/// A tokenizer with its clouds (in model units) and the batch's scratch.
struct TokenizerTask<'a> {
    tok: &'a mut Tokenizer,
    clouds: Vec<f32>,
    n_clouds: usize,
    n_points: usize,
    batch: usize,
    lr: optim::LrSchedule,
    /// Per-thread gradients (`Tokenizer::split_loss_and_grad`).
    parts: Vec<Vec<f32>>,
    x0: Vec<f32>,
    noise: Vec<f32>,
    /// Every cloud's supervised target `[n_clouds, dim]`, its width and
    /// weight, and the batch's targets.
    sup: Option<(Vec<f32>, usize, f32)>,
    targets: Vec<f32>,
}

impl Trainable for TokenizerTask<'_> {
    fn params(&self) -> &[f32] {
        &self.tok.params
    }

    fn params_mut(&mut self) -> &mut [f32] {
        &mut self.tok.params
    }

    /// Nothing decays (Luo & Hu's Adam).
    fn decay_mask(&self) -> Vec<bool> {
        vec![false; self.tok.params.len()]
    }

    fn optimiser(&self) -> Optimiser {
        optimiser(self.lr)
    }

    /// Draws the `batch` cloud indices, the `batch` steps t, then the noise.
    fn loss_and_grad(&mut self, rng: &mut Rng, grads: &mut [f32]) -> Result<f32> {
        let (batch, n) = (self.batch, self.n_points);
        let per = n * 3;
        self.targets.clear();
        for b in 0..batch {
            let i = rng.below(self.n_clouds as u64) as usize;
            self.x0[b * per..(b + 1) * per].copy_from_slice(&self.clouds[i * per..(i + 1) * per]);
            if let Some((all, dim, _)) = &self.sup {
                self.targets.extend_from_slice(&all[i * dim..(i + 1) * dim]);
            }
        }
        let t: Vec<usize> = (0..batch)
            .map(|_| 1 + rng.below(schedule::STEPS as u64) as usize)
            .collect();
        rng.fill_normal(&mut self.noise);
        let sup = self.sup.as_ref().map(|&(_, dim, weight)| Supervision {
            targets: &self.targets,
            dim,
            weight,
        });
        self.tok.split_loss_and_grad(
            &self.x0,
            batch,
            n,
            &t,
            &self.noise,
            sup,
            &mut self.parts,
            grads,
        )
    }
}
