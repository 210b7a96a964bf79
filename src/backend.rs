//! What a backend offers the sampler and the anomaly scorer: one denoiser
//! forward over a batch of windows. The CPU path implements it with faer.

use crate::error::Result;
use crate::model::Denoiser;

pub trait Forward {
    fn model(&self) -> &Denoiser;

    /// The head output `o [B, T, D]` for inputs `x [B, T, D]` at levels
    /// `[B, T, M]` (SPEC §3).
    fn forward(&mut self, x: &[f32], levels: &[u32], batch: usize, steps: usize, out: &mut [f32]) -> Result<()>;
}
