//! What a backend offers: one denoiser forward over a batch of windows
//! (`Forward`), and whole sampling and anomaly calls (`Engine`), which a GPU
//! backend runs on the device without reading back between steps. The CPU
//! path takes the generic loops of `sampler` and `anomaly`.

use crate::anomaly::{AnomalyOptions, AnomalyScores};
use crate::config::Config;
use crate::error::Result;
use crate::level::Blocks;
use crate::model::Denoiser;
use crate::sampler::SampleOptions;
use crate::{bail, ensure};

pub trait Forward {
    fn model(&self) -> &Denoiser;

    /// The head output `o [B, T, D]` for inputs `x [B, T, D]` at levels
    /// `[B, T, M]` (SPEC §3).
    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()>;
}

/// The window checks every engine makes: `steps` within the model's
/// `max_len` and `x [B,T,D]` of that shape.
pub(crate) fn check_window(c: &Config, x: &[f32], batch: usize, steps: usize) -> Result<()> {
    ensure!(
        steps >= 1 && steps <= c.max_len,
        "window of {steps} steps: the model takes 1 to {}",
        c.max_len
    );
    let want = batch * steps * c.feature_dim();
    ensure!(
        x.len() == want,
        "x has {} values, expected B·T·D = {want}",
        x.len()
    );
    Ok(())
}

/// `levels [B,T,M]` of the window's shape, each within `0..=K`.
pub(crate) fn check_levels(c: &Config, levels: &[u32], batch: usize, steps: usize) -> Result<()> {
    let want = batch * steps * c.n_modalities();
    ensure!(
        levels.len() == want,
        "levels has {} values, expected B·T·M = {want}",
        levels.len()
    );
    if let Some(&bad) = levels.iter().find(|&&l| l as usize > c.levels) {
        bail!("level {bad} is outside 0..={}", c.levels);
    }
    Ok(())
}

/// The shape checks of a forward pass over `x [B,T,D]` and `levels
/// [B,T,M]` into `out [B,T,D]`.
pub(crate) fn check_io(
    c: &Config,
    x: &[f32],
    levels: &[u32],
    batch: usize,
    steps: usize,
    out_len: usize,
) -> Result<()> {
    check_window(c, x, batch, steps)?;
    check_levels(c, levels, batch, steps)?;
    let want = batch * steps * c.feature_dim();
    ensure!(
        out_len == want,
        "output has {out_len} values, expected {want}"
    );
    Ok(())
}

/// `Send`, so a caller may run an engine off its own thread (the Python
/// bindings release the GIL around each call).
pub trait Engine: Forward + Send {
    fn as_forward(&mut self) -> &mut dyn Forward;

    /// A human-readable name of the device ("cpu (faer, AVX-512)", an adapter name).
    fn device_name(&self) -> String;

    fn sample(
        &mut self,
        x: &[f32],
        blocks: &Blocks,
        noise: Option<&[f32]>,
        opts: &SampleOptions,
    ) -> Result<Vec<f32>> {
        crate::sampler::sample(self.as_forward(), x, blocks, noise, opts)
    }

    fn anomaly(
        &mut self,
        x: &[f32],
        batch: usize,
        steps: usize,
        noise: Option<&[f32]>,
        opts: &AnomalyOptions,
    ) -> Result<AnomalyScores> {
        crate::anomaly::anomaly(self.as_forward(), x, batch, steps, noise, opts)
    }
}
