//! The denoiser's loss through the point cloud encoder: the encoder of a
//! `pointnet-ae/1` tokenizer trained with the policy, as the 3D Diffusion
//! Policy trains its point cloud encoder end to end instead of freezing a
//! reconstruction latent (SPEC §5's default). A latent trained only to
//! rebuild the scene keeps an object's position to centimetres; the
//! policy's loss asks for what the actions depend on.
//!
//! Every clean (level 0) observed cloud entry of a batch is encoded afresh
//! by the current encoder, normalised with the model's statistics and
//! clipped as the runtime clips it; the input gradient of those entries
//! flows back through the encoder. A noised cloud entry keeps the frozen
//! latent it was prepared with: it is a diffusion target, and a target
//! that moved with the encoder could collapse to a constant. The policy
//! reads only clean clouds, so what it is trained on is what it runs on.
//! The decoder is not trained; the tokenizer written with the checkpoint
//! holds the trained encoder beside it.
//!
//! The latent's normalisation follows the encoder as batch normalisation's
//! running statistics do: each step normalises with the current mean and
//! std of the cloud's features, then moves them towards the batch's (a
//! constant to the gradient). With the statistics of the encoder it started
//! from, a tenth of the trained latents' values left the ±3 std the runtime
//! clips to within 500 steps on the pick-and-place demonstrations, and a
//! clipped value neither reaches the policy nor trains the encoder; the
//! checkpoint keeps the final statistics, so the runtime normalises as the
//! last steps did.

use super::{net, Tokenizer};
use crate::cpu::ops::level_embedding_table;
use crate::data::window::STD_FLOOR;
use crate::ensure;
use crate::error::Result;
use crate::model::Denoiser;
use crate::rng::Rng;
use crate::train::batch::Batch;
use crate::train::optim::{self, Optimiser};
use crate::train::split::{self, Part};
use crate::train::trainer::{check_windows, split_loss_and_grad, TrainConfig};
use crate::train::Trainable;

/// The raw clouds of one point cloud modality for every window row.
pub struct WindowClouds {
    /// The modality's index in the model config.
    pub modality: usize,
    /// Points per cloud.
    pub points: usize,
    /// Distinct clouds `[U, points, 3]`, raw units.
    pub clouds: Vec<f32>,
    /// `[N · T]`: the cloud of each window row.
    pub of_row: Vec<u32>,
}

impl WindowClouds {
    fn check(&self, rows: usize, n_modalities: usize) -> Result<()> {
        let per = self.points * 3;
        ensure!(
            self.modality < n_modalities && self.points > 0,
            "end-to-end clouds: modality {} or {} points out of range",
            self.modality,
            self.points
        );
        ensure!(
            self.of_row.len() == rows,
            "end-to-end clouds: {} rows, the windows have {rows}",
            self.of_row.len()
        );
        ensure!(
            self.clouds.len().is_multiple_of(per)
                && self
                    .of_row
                    .iter()
                    .all(|&u| (u as usize) < self.clouds.len() / per),
            "end-to-end clouds: a row names a cloud that is not there"
        );
        Ok(())
    }
}

/// The parameters of the tokenizer's encoder: a prefix of its buffer
/// (`TokLayout` lays out the encoder first).
pub fn encoder_len(tok: &Tokenizer) -> usize {
    let l = tok
        .layout
        .head
        .last()
        .expect("the head has at least one layer");
    l.b.map_or(l.w + l.out * l.inp, |b| b + l.out)
}

/// A denoiser and a tokenizer's encoder trained together on windows
/// `[N, T, D]` (normalised, the clouds' frozen latents in place) and the raw
/// clouds of their rows.
pub struct EndToEndTask {
    cfg: TrainConfig,
    model: Denoiser,
    tok: Tokenizer,
    /// `[denoiser | encoder]`, what the optimiser updates; copied into
    /// `model.params` before each step so that the trainer's forward reads
    /// a whole `Denoiser`.
    params: Vec<f32>,
    clip: Option<f32>,
    clouds: Vec<WindowClouds>,
    table: Vec<f32>,
    windows: Vec<f32>,
    shape: [usize; 3],
    parts: Vec<Part>,
    batch: Batch,
    /// ∂loss/∂x of the batch.
    dx: Vec<f32>,
    /// Per cloud modality, the batch's encoding, kept between steps for
    /// its buffers.
    encoded: Vec<Encoded>,
    /// Per cloud modality and latent feature, the running mean and
    /// variance `model.stats` normalises with.
    running: Vec<Vec<(f64, f64)>>,
}

/// How far the latents' statistics move towards each batch's.
pub const STATS_MOMENTUM: f64 = 0.01;

impl EndToEndTask {
    /// `clip`: the ± bound the windows' observations were clipped to.
    pub fn new(
        model: Denoiser,
        tok: Tokenizer,
        windows: Vec<f32>,
        shape: [usize; 3],
        clouds: Vec<WindowClouds>,
        clip: Option<f32>,
        cfg: TrainConfig,
    ) -> Result<EndToEndTask> {
        cfg.validate()?;
        let c = &model.config;
        check_windows(c, &windows, shape)?;
        ensure!(
            model.layout.fusion.is_none() && cfg.hide.is_empty(),
            "the encoder trains end to end with a plain denoiser (no fusion front-end, no --hide)"
        );
        ensure!(
            !clouds.is_empty(),
            "no point cloud modality to train the encoder on"
        );
        let [n, t, d] = shape;
        let spans = c.spans();
        for wc in &clouds {
            wc.check(n * t, c.n_modalities())?;
            ensure!(
                spans[wc.modality].len() == tok.config.z,
                "modality '{}' has {} features, the tokenizer's z is {}",
                c.modalities[wc.modality].name,
                spans[wc.modality].len(),
                tok.config.z
            );
        }
        let rows = cfg.batch * t;
        let parts = split::parts(c, model.params.len(), cfg.batch, t, split::count_for(rows));
        let mut params = model.params.clone();
        params.extend_from_slice(&tok.params[..encoder_len(&tok)]);
        Ok(EndToEndTask {
            table: level_embedding_table(c.levels, c.level_embed_dim),
            batch: Batch::new(rows, d, c.n_modalities()),
            dx: vec![0.0; rows * d],
            encoded: clouds.iter().map(|_| Encoded::default()).collect(),
            running: clouds
                .iter()
                .map(|wc| {
                    spans[wc.modality]
                        .clone()
                        .map(|j| {
                            let sd = model.stats.std[j] as f64;
                            (model.stats.mean[j] as f64, sd * sd)
                        })
                        .collect()
                })
                .collect(),
            params,
            clip,
            clouds,
            windows,
            shape,
            parts,
            cfg,
            model,
            tok,
        })
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The denoiser and the tokenizer of a parameter buffer in this task's
    /// layout (the EMA's, for checkpoints): the decoder stays the one given.
    pub fn models(&self, params: &[f32]) -> (Denoiser, Tokenizer) {
        let n = self.model.params.len();
        let model = Denoiser {
            params: params[..n].to_vec(),
            ..self.model.clone()
        };
        let mut tok = self.tok.clone();
        tok.params[..params.len() - n].copy_from_slice(&params[n..]);
        (model, tok)
    }
}

/// Moves running `(mean, variance)` per feature towards those of the
/// batch's latents `z: [rows, features]`.
fn update_running(run: &mut [(f64, f64)], z: &[f32], rows: usize) {
    let f = run.len();
    for (i, (mean, var)) in run.iter_mut().enumerate() {
        let col = || z.chunks_exact(f).take(rows).map(|r| r[i] as f64);
        let m = col().sum::<f64>() / rows as f64;
        let v = col().map(|x| (x - m).powi(2)).sum::<f64>() / rows as f64;
        *mean += STATS_MOMENTUM * (m - *mean);
        *var = (1.0 - STATS_MOMENTUM) * *var + STATS_MOMENTUM * (v + (m - *mean).powi(2));
    }
}

/// The fresh latents of the clean entries of one modality, and what their
/// backward needs.
#[derive(Default)]
struct Encoded {
    /// Batch rows encoded.
    rows: Vec<usize>,
    /// Affine-mapped points `[rows, P, 3]`.
    x: Vec<f32>,
    acts: net::EncoderActs,
}

impl Trainable for EndToEndTask {
    fn params(&self) -> &[f32] {
        &self.params
    }

    fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// The denoiser's mask, then the encoder's weights (not its biases).
    fn decay_mask(&self) -> Vec<bool> {
        let mut mask = optim::decay_mask(&self.model.layout);
        let mut enc = vec![false; self.params.len() - mask.len()];
        for l in self.tok.layout.mlp.iter().chain(&self.tok.layout.head) {
            enc[l.w..l.w + l.out * l.inp].fill(true);
        }
        mask.extend(enc);
        mask
    }

    fn optimiser(&self) -> Optimiser {
        self.cfg.optimiser()
    }

    /// Randomness: `Batch::draw`, nothing else.
    fn loss_and_grad(&mut self, rng: &mut Rng, grads: &mut [f32]) -> Result<f32> {
        let n = self.model.params.len();
        self.model.params.copy_from_slice(&self.params[..n]);
        let enc = &self.params[n..];
        let c = &self.model.config;
        let (t, d, m_count) = (self.shape[1], self.shape[2], c.n_modalities());
        let b = &mut self.batch;
        b.draw(
            rng,
            &self.windows,
            self.shape,
            &self.cfg,
            c,
            &self.model.schedule,
            None,
        )?;
        let spans = c.spans();
        let stats = &self.model.stats;
        for (wc, e) in self.clouds.iter().zip(&mut self.encoded) {
            let m = wc.modality;
            e.rows.clear();
            e.rows
                .extend((0..b.levels.len() / m_count).filter(|r| b.levels[r * m_count + m] == 0));
            let per = wc.points * 3;
            e.x.clear();
            for &r in &e.rows {
                let u = wc.of_row[b.picked[r / t] * t + r % t] as usize;
                e.x.extend_from_slice(&wc.clouds[u * per..(u + 1) * per]);
            }
            self.tok.affine.map_in_place(&mut e.x);
            if e.rows.is_empty() {
                continue;
            }
            net::encoder_forward_into(
                enc,
                &self.tok.layout,
                &e.x,
                e.rows.len(),
                wc.points,
                &mut e.acts,
            );
            let span = spans[m].clone();
            for (k, &r) in e.rows.iter().enumerate() {
                let z = &e.acts.z()[k * span.len()..(k + 1) * span.len()];
                for (j, &v) in span.clone().zip(z) {
                    let mut v = (v - stats.mean[j]) / stats.std[j];
                    if let Some(clip) = self.clip {
                        v = v.clamp(-clip, clip);
                    }
                    // Level 0: the input is the clean value itself.
                    b.x0[r * d + j] = v;
                    b.x[r * d + j] = v;
                }
            }
        }
        self.dx.fill(0.0);
        let (head, tail) = grads.split_at_mut(n);
        let loss = split_loss_and_grad(
            &self.model,
            &self.table,
            &mut self.parts,
            &b.x,
            &b.levels,
            &b.x0,
            &b.noise,
            &[],
            head,
            Some(&mut self.dx),
        );
        for (wc, e) in self.clouds.iter().zip(&mut self.encoded) {
            let span = spans[wc.modality].clone();
            let zd = span.len();
            let mut dz = vec![0.0f32; e.rows.len() * zd];
            for (k, &r) in e.rows.iter().enumerate() {
                for (i, j) in span.clone().enumerate() {
                    let v = b.x[r * d + j];
                    // A clipped latent does not move the loss.
                    let clipped = self.clip.is_some_and(|c| v.abs() >= c);
                    if !clipped {
                        dz[k * zd + i] = self.dx[r * d + j] / stats.std[j];
                    }
                }
            }
            if !e.rows.is_empty() {
                net::encoder_backward(
                    enc,
                    &self.tok.layout,
                    &e.x,
                    &mut e.acts,
                    &dz,
                    e.rows.len(),
                    wc.points,
                    tail,
                );
            }
        }
        // The step normalised with the statistics so far; the next one
        // uses them moved towards this batch's.
        let stats = &mut self.model.stats;
        for ((wc, e), run) in self.clouds.iter().zip(&self.encoded).zip(&mut self.running) {
            if e.rows.is_empty() {
                continue;
            }
            update_running(run, e.acts.z(), e.rows.len());
            for (j, &(mean, var)) in spans[wc.modality].clone().zip(run.iter()) {
                stats.mean[j] = mean as f32;
                stats.std[j] = var.sqrt().max(STD_FLOOR) as f32;
            }
        }
        Ok(loss)
    }
}
