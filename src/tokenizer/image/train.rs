//! Training the image tokenizer as a plain autoencoder: the mean squared
//! error between a normalised frame and its reconstruction, over every
//! value, in the shared training loop (`train::Training`) with the point
//! cloud tokenizer's Adam (β = (0.9, 0.999), no weight decay, gradient norm
//! clipped to 10) and learning-rate schedule.

use super::{net, ImageTokenizer};
use crate::ensure;
use crate::error::Result;
use crate::rng::Rng;
use crate::tokenizer::train::LrSchedule;
use crate::train::optim::{self, Optimiser};
use crate::train::{Trainable, Training};

impl ImageTokenizer {
    /// The reconstruction loss of normalised frames `x: [b, C, H, W]`, with
    /// its gradient accumulated into `grad` (parameter layout).
    pub fn loss_and_grad(&self, x: &[f32], b: usize, grad: &mut [f32]) -> Result<f32> {
        self.check_frames("loss_and_grad", x, b)?;
        ensure!(
            grad.len() == self.params.len(),
            "loss_and_grad: gradient has {} values, the model {}",
            grad.len(),
            self.params.len()
        );
        let (c, lay, p) = (&self.config, &self.layout, &self.params[..]);
        let enc = net::encoder_forward(p, lay, c, x, b);
        let dec = net::decoder_forward(p, lay, c, &enc.z, b);
        // The target in patch rows, so the loss compares like with like.
        let n = x.len() as f64;
        let scale = 2.0 / n as f32;
        let mut loss = 0.0f64;
        let dout: Vec<f32> = dec
            .patches
            .iter()
            .zip(&enc.patches)
            .map(|(&y, &t)| {
                let d = y - t;
                loss += (d as f64) * (d as f64);
                scale * d
            })
            .collect();
        let dz = net::decoder_backward(p, lay, &enc.z, &dec, &dout, b, grad);
        net::encoder_backward(p, lay, &enc, &dz, b, grad);
        Ok((loss / n) as f32)
    }

    /// Trains encoder and decoder jointly on raw frames `[n, C, H, W]` for
    /// `steps` Adam steps of `batch` frames drawn uniformly with
    /// replacement. The stored statistics map the frames (call
    /// [`ImageTokenizer::fit_norm`] first for a new tokenizer).
    /// `progress(step, loss)` is called after every step (1-based). A seed
    /// gives the same weights on every run; the optimiser starts fresh.
    #[allow(clippy::too_many_arguments)]
    pub fn train(
        &mut self,
        frames: &[f32],
        n: usize,
        steps: usize,
        batch: usize,
        lr: LrSchedule,
        seed: u64,
        mut progress: impl FnMut(usize, f32),
    ) -> Result<()> {
        self.check_frames("train", frames, n)?;
        ensure!(batch > 0, "train: batch must be positive");
        lr.check()?;
        let dim = self.config.frame_dim();
        let task = FrameTask {
            frames: self.map(frames),
            tok: self,
            n,
            batch,
            lr: lr.over(steps),
            x: vec![0.0; batch * dim],
        };
        Training::fresh(task, seed).train(steps as u64, |s| progress(s.step as usize, s.loss))
    }
}

/// A tokenizer with its frames (in model units) and the batch's scratch.
struct FrameTask<'a> {
    tok: &'a mut ImageTokenizer,
    frames: Vec<f32>,
    n: usize,
    batch: usize,
    lr: optim::LrSchedule,
    x: Vec<f32>,
}

impl Trainable for FrameTask<'_> {
    fn params(&self) -> &[f32] {
        &self.tok.params
    }

    fn params_mut(&mut self) -> &mut [f32] {
        &mut self.tok.params
    }

    fn decay_mask(&self) -> Vec<bool> {
        vec![false; self.tok.params.len()]
    }

    fn optimiser(&self) -> Optimiser {
        crate::tokenizer::train::optimiser(self.lr)
    }

    /// Draws the `batch` frame indices.
    fn loss_and_grad(&mut self, rng: &mut Rng, grads: &mut [f32]) -> Result<f32> {
        let dim = self.tok.config.frame_dim();
        for b in 0..self.batch {
            let i = rng.below(self.n as u64) as usize;
            self.x[b * dim..(b + 1) * dim].copy_from_slice(&self.frames[i * dim..(i + 1) * dim]);
        }
        self.tok.loss_and_grad(&self.x, self.batch, grads)
    }
}
