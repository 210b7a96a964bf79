//! Training the tokenizer as an autoencoder with Luo & Hu's objective: per
//! cloud a step `t ~ U{1 … 200}` and noise `ε ~ N(0, I)`, the decoder
//! conditioned on the encoder's `z` predicts ε from
//! `x_t = sqrt(ᾱ_t) x_0 + sqrt(1 − ᾱ_t) ε`, loss = mean squared error over
//! every coordinate. Encoder and decoder train jointly with Adam (Luo &
//! Hu's settings: β = (0.9, 0.999), ε = 1e-8, no weight decay, gradient
//! norm clipped to 10).

use super::{check_points, net, schedule, Tokenizer};
use crate::error::Result;
use crate::rng::Rng;
use crate::{bail, ensure};

pub const ADAM_BETA1: f64 = 0.9;
pub const ADAM_BETA2: f64 = 0.999;
pub const ADAM_EPS: f64 = 1e-8;
/// Global gradient-norm clip (Luo & Hu's `max_grad_norm`).
pub const MAX_GRAD_NORM: f64 = 10.0;
/// The learning rate Luo & Hu train their autoencoder with; the CLI default.
pub const DEFAULT_LR: f32 = 1e-3;

/// The learning rate over a run: `start` for the first half of the steps,
/// then linear to `end` at the last step, as Luo & Hu decay 1e-3 to 1e-4
/// over their run's second half (a late decay sharpens the latent after
/// the fast early progress a high rate buys). `end == start` is constant.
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

    /// The rate of step `step` (1-based) of `steps`.
    pub fn at(&self, step: usize, steps: usize) -> f32 {
        let half = steps / 2;
        if step <= half {
            return self.start;
        }
        let f = (step - half) as f64 / (steps - half) as f64;
        (self.start as f64 + (self.end as f64 - self.start as f64) * f) as f32
    }
}

/// Adam (Kingma & Ba) in PyTorch's form, moments in the parameter layout.
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    step: u64,
}

impl Adam {
    pub fn new(len: usize) -> Adam {
        Adam {
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
        }
    }

    pub fn update(&mut self, params: &mut [f32], grad: &[f32], lr: f32) {
        self.step += 1;
        let bc1 = 1.0 - ADAM_BETA1.powi(self.step as i32);
        let bc2 = 1.0 - ADAM_BETA2.powi(self.step as i32);
        let step_size = (lr as f64 / bc1) as f32;
        let inv_bc2 = (1.0 / bc2.sqrt()) as f32;
        let (b1, b2, eps) = (ADAM_BETA1 as f32, ADAM_BETA2 as f32, ADAM_EPS as f32);
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grad)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step_size * *m / (v.sqrt() * inv_bc2 + eps);
        }
    }
}

/// Scales `grad` so its global L2 norm is at most `max` (as PyTorch's
/// `clip_grad_norm_`); returns the norm before clipping.
pub fn clip_grad_norm(grad: &mut [f32], max: f64) -> f64 {
    let norm = grad
        .iter()
        .map(|&g| (g as f64) * (g as f64))
        .sum::<f64>()
        .sqrt();
    if norm > max {
        let coef = (max / (norm + 1e-6)) as f32;
        grad.iter_mut().for_each(|g| *g *= coef);
    }
    norm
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
    /// accumulated into `grad` (parameter layout).
    pub fn loss_and_grad(
        &self,
        x0: &[f32],
        batch: usize,
        n: usize,
        t: &[usize],
        noise: &[f32],
        grad: &mut [f32],
    ) -> Result<f32> {
        check_batch(x0, batch, n, t, noise)?;
        ensure!(
            grad.len() == self.params.len(),
            "loss_and_grad: gradient has {} values, the model {}",
            grad.len(),
            self.params.len()
        );
        let lay = &self.layout;
        let zdim = self.config.z;
        let enc = net::encoder_forward(&self.params, lay, x0, batch, n);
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
        let dz: Vec<f32> = dctx
            .chunks_exact(3 + zdim)
            .flat_map(|row| row[3..].iter().copied())
            .collect();
        net::encoder_backward(&self.params, lay, x0, &enc, &dz, batch, n, grad);
        Ok((loss / count as f64) as f32)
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
        parts: &mut [Vec<f32>],
        grad: &mut [f32],
    ) -> Result<f32> {
        use rayon::prelude::*;
        check_batch(x0, batch, n, t, noise)?;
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
                self.loss_and_grad(&x0[r.clone()], b - a, n, &t[a..b], &noise[r], g)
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
    /// on every call.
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
        mut progress: impl FnMut(usize, f32),
    ) -> Result<()> {
        check_points("train", clouds, n_clouds, n_points)?;
        ensure!(batch > 0, "train: batch must be positive");
        lr.check()?;
        let mapped = self.affine.map(clouds);
        let per = n_points * 3;
        let mut rng = Rng::new(seed);
        let mut adam = Adam::new(self.params.len());
        let mut grad = vec![0.0f32; self.params.len()];
        let count = crate::train::split::count_for(batch * n_points).min(batch);
        let mut parts = vec![vec![0.0f32; self.params.len()]; count];
        let mut x0 = vec![0.0f32; batch * per];
        let mut noise = vec![0.0f32; batch * per];
        for step in 1..=steps {
            for b in 0..batch {
                let i = rng.below(n_clouds as u64) as usize;
                x0[b * per..(b + 1) * per].copy_from_slice(&mapped[i * per..(i + 1) * per]);
            }
            let t: Vec<usize> = (0..batch)
                .map(|_| 1 + rng.below(schedule::STEPS as u64) as usize)
                .collect();
            rng.fill_normal(&mut noise);
            grad.fill(0.0);
            let loss =
                self.split_loss_and_grad(&x0, batch, n_points, &t, &noise, &mut parts, &mut grad)?;
            if !loss.is_finite() || grad.iter().any(|g| !g.is_finite()) {
                bail!("train: the loss diverged at step {step} (loss {loss}); lower the learning rate");
            }
            clip_grad_norm(&mut grad, MAX_GRAD_NORM);
            adam.update(&mut self.params, &grad, lr.at(step, steps));
            progress(step, loss);
        }
        Ok(())
    }
}
