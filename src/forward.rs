//! One denoiser forward over a batch of windows (`Forward`), the one thing
//! the generic loops of `sampler` and `anomaly` need from a backend, and
//! the shape checks every engine makes of its inputs.

use crate::config::Config;
use crate::error::Result;
use crate::model::Denoiser;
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
