//! One training batch, drawn the same way by every trainer (`Trainer`,
//! `fdp::FdpTrainer`): windows, noise levels, ε and the noised input.

use super::objective::{noise_batch, sample_window_levels};
use super::TrainConfig;
use crate::config::Config;
use crate::error::Result;
use crate::fusion::Fusion;
use crate::rng::Rng;
use crate::schedule::Schedule;

/// The buffers of a batch of `rows = B·T` rows.
pub struct Batch {
    /// Clean windows `[B, T, D]`.
    pub x0: Vec<f32>,
    /// ε `[B, T, D]`.
    pub noise: Vec<f32>,
    /// The noised input `[B, T, D]`.
    pub x: Vec<f32>,
    /// Levels `[B, T, M]`.
    pub levels: Vec<u32>,
    /// The window index each of the B windows was copied from.
    pub picked: Vec<usize>,
}

impl Batch {
    pub fn new(rows: usize, d: usize, m: usize) -> Batch {
        Batch {
            x0: vec![0.0; rows * d],
            noise: vec![0.0; rows * d],
            x: vec![0.0; rows * d],
            levels: vec![0; rows * m],
            picked: Vec::new(),
        }
    }

    /// Draws a batch from `windows: [N, T, D]`. Randomness, in order: B
    /// window indices (uniform, with replacement), the level matrix
    /// (`sample_window_levels`), the fused senses' drops when `senses` is
    /// given (`fusion::drop_senses`), then ε for every value.
    #[allow(clippy::too_many_arguments)]
    pub fn draw(
        &mut self,
        rng: &mut Rng,
        windows: &[f32],
        shape: [usize; 3],
        tc: &TrainConfig,
        cfg: &Config,
        schedule: &Schedule,
        senses: Option<&Fusion>,
    ) -> Result<()> {
        let [n, t, d] = shape;
        let win = t * d;
        self.picked.clear();
        for b in 0..tc.batch {
            let i = rng.below(n as u64) as usize;
            self.picked.push(i);
            self.x0[b * win..(b + 1) * win].copy_from_slice(&windows[i * win..(i + 1) * win]);
        }
        sample_window_levels(
            rng,
            cfg,
            t,
            tc.structured_rate,
            tc.mode_rate,
            &tc.modes,
            &mut self.levels,
        )?;
        if let Some(f) = senses {
            crate::fusion::drop_senses(rng, f, cfg.levels, t, &mut self.levels);
        }
        rng.fill_normal(&mut self.noise);
        noise_batch(
            cfg,
            schedule,
            &self.x0,
            &self.noise,
            &self.levels,
            &mut self.x,
        );
        Ok(())
    }
}
