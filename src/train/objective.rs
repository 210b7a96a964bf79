//! The MDF training objective (SPEC §3): noise levels per entry, forward
//! noising, and the mean squared error between the prediction type's target
//! and the head output over the entries with level ≥ 1.

use crate::config::{Config, Prediction, Role};
use crate::error::Result;
use crate::level::{Block, Mode, ModeSpec};
use crate::prediction::{target, LevelCoeffs};
use crate::rng::Rng;
use crate::schedule::Schedule;

/// Draws the level matrix `[B, T, M]` of a batch. Each window is, with
/// probability `structured_rate`, *structured*: every modality is clean
/// (level 0 at all steps) with probability ½ and the other modalities share
/// one level uniform in 1..=K, the shape of the matrices the sampler feeds
/// (conditions clean, targets moving down together). Otherwise every entry
/// gets its own level uniform in 0..=K (MDF's objective). Draw order, per
/// window: one uniform (structured or not), then either M uniforms (clean
/// or not) and one level, or T·M levels in row-major order.
pub fn sample_levels(
    rng: &mut Rng,
    k: usize,
    modalities: usize,
    steps: usize,
    structured_rate: f64,
    out: &mut [u32],
) {
    for win in out.chunks_exact_mut(steps * modalities) {
        if rng.uniform() < structured_rate {
            // The first row holds the clean flags (0 clean, 1 noisy), then
            // the shared level, and is copied to the other steps.
            let (first, rest) = win.split_at_mut(modalities);
            for f in first.iter_mut() {
                *f = u32::from(rng.uniform() >= 0.5);
            }
            let shared = 1 + rng.below(k as u64) as u32;
            for f in first.iter_mut() {
                *f *= shared;
            }
            for row in rest.chunks_exact_mut(modalities) {
                row.copy_from_slice(first);
            }
        } else {
            for o in win.iter_mut() {
                *o = rng.below(k as u64 + 1) as u32;
            }
        }
    }
}

/// Probability that an observation modality of a mode window is missing
/// for the whole window (a discard), as a sensor that is down at run time.
pub const MISSING_RATE: f64 = 0.1;

/// Draws the level matrix `[B, T, M]` of a batch: each window is, with
/// probability `mode_rate`, the noise matrix of a run-time mode
/// (`mode_levels`), otherwise as `sample_levels` draws it. With
/// `mode_rate = 0` no extra number is drawn, so the stream is
/// `sample_levels`'s exactly.
pub fn sample_window_levels(
    rng: &mut Rng,
    cfg: &Config,
    steps: usize,
    structured_rate: f64,
    mode_rate: f64,
    modes: &[Mode],
    out: &mut [u32],
) -> Result<()> {
    let (k, m_count) = (cfg.levels, cfg.n_modalities());
    for win in out.chunks_exact_mut(steps * m_count) {
        if mode_rate > 0.0 && rng.uniform() < mode_rate {
            mode_levels(rng, cfg, steps, modes, win)?;
        } else {
            sample_levels(rng, k, m_count, steps, structured_rate, win);
        }
    }
    Ok(())
}

/// One window's levels shaped as the sampler feeds a mode (SPEC §4): a mode
/// uniform over `modes` (all five when empty), a history of 1..T−1 steps, conditions at 0,
/// discards at K and the targets sharing one level uniform in 1..=K. In
/// policy mode the last history step's action is a target too, as the
/// runtime plans it (that action is not taken yet). Each observation
/// modality is missing (discarded at every step) with `MISSING_RATE`.
/// Draw order: mode, history, level, then one uniform per observation
/// modality.
pub fn mode_levels(
    rng: &mut Rng,
    cfg: &Config,
    steps: usize,
    modes: &[Mode],
    out: &mut [u32],
) -> Result<()> {
    let m_count = cfg.n_modalities();
    let pool = if modes.is_empty() {
        &Mode::ALL[..]
    } else {
        modes
    };
    let mode = pool[rng.below(pool.len() as u64) as usize];
    let history = (1 + rng.below((steps - 1).max(1) as u64) as usize).min(steps);
    let mut plan = ModeSpec::new(mode, history, steps - history).plan(cfg)?;
    if mode == Mode::Policy {
        for (m, modality) in cfg.modalities.iter().enumerate() {
            if modality.role == Role::Action {
                plan.block[(history - 1) * m_count + m] = Block::Target;
            }
        }
    }
    let shared = 1 + rng.below(cfg.levels as u64) as u32;
    for (m, modality) in cfg.modalities.iter().enumerate() {
        if modality.role == Role::Observation && rng.uniform() < MISSING_RATE {
            for t in 0..steps {
                plan.block[t * m_count + m] = Block::Discard;
            }
        }
    }
    for (o, b) in out.iter_mut().zip(&plan.block) {
        *o = match b {
            Block::Condition => 0,
            Block::Target => shared,
            Block::Discard => cfg.levels as u32,
        };
    }
    Ok(())
}

/// Forward noising (SPEC §2): `x = sqrt(ā)·x0 + sqrt(1 − ā)·ε` per entry at
/// its level; level 0 returns `x0` exactly.
pub fn noise_batch(
    cfg: &Config,
    schedule: &Schedule,
    x0: &[f32],
    noise: &[f32],
    levels: &[u32],
    x: &mut [f32],
) {
    let (dx, m_count) = (cfg.feature_dim(), cfg.n_modalities());
    let spans = cfg.spans();
    for (((x0r, nr), lr), xr) in x0
        .chunks_exact(dx)
        .zip(noise.chunks_exact(dx))
        .zip(levels.chunks_exact(m_count))
        .zip(x.chunks_exact_mut(dx))
    {
        for (span, &lvl) in spans.iter().zip(lr) {
            if lvl == 0 {
                xr[span.clone()].copy_from_slice(&x0r[span.clone()]);
                continue;
            }
            let c = LevelCoeffs::new(schedule.abar[lvl as usize]);
            for i in span.clone() {
                xr[i] = c.sqrt_a * x0r[i] + c.sqrt_1ma * nr[i];
            }
        }
    }
}

/// The loss `mean (o − target)²` over every scalar of the entries with
/// level ≥ 1, and its gradient `d_out = ∂loss/∂o` (0 on clean entries).
/// A batch with no noisy entry has loss 0 and a zero gradient.
#[allow(clippy::too_many_arguments)]
pub fn mse_loss(
    cfg: &Config,
    schedule: &Schedule,
    prediction: Prediction,
    x0: &[f32],
    noise: &[f32],
    levels: &[u32],
    out: &[f32],
    d_out: &mut [f32],
) -> f32 {
    mse_loss_masked(
        cfg,
        schedule,
        prediction,
        x0,
        noise,
        levels,
        &[],
        out,
        d_out,
    )
}

/// The number of values `mse_loss_masked` averages over: the features of
/// every entry at level ≥ 1 whose modality is not hidden.
pub fn counted_entries(cfg: &Config, levels: &[u32], hidden: &[bool]) -> usize {
    let spans = cfg.spans();
    levels
        .chunks_exact(cfg.n_modalities())
        .map(|lr| {
            spans
                .iter()
                .zip(lr)
                .enumerate()
                .filter(|&(m, (_, &l))| l >= 1 && !hidden.get(m).copied().unwrap_or(false))
                .map(|(_, (s, _))| s.len())
                .sum::<usize>()
        })
        .sum()
}

/// `mse_loss` without the modalities flagged in `hidden` (one flag per
/// modality; an empty slice hides none): they add nothing to the loss or
/// to the count it is averaged over, and get a zero gradient.
#[allow(clippy::too_many_arguments)]
pub fn mse_loss_masked(
    cfg: &Config,
    schedule: &Schedule,
    prediction: Prediction,
    x0: &[f32],
    noise: &[f32],
    levels: &[u32],
    hidden: &[bool],
    out: &[f32],
    d_out: &mut [f32],
) -> f32 {
    let (dx, m_count) = (cfg.feature_dim(), cfg.n_modalities());
    let spans = cfg.spans();
    let counted = |m: usize, lvl: u32| lvl >= 1 && !hidden.get(m).copied().unwrap_or(false);
    let count = counted_entries(cfg, levels, hidden);
    d_out.fill(0.0);
    if count == 0 {
        return 0.0;
    }
    let inv = 1.0 / count as f32;
    // Sum in f64: thousands of squares per batch, and the loss is logged.
    let mut sum = 0.0f64;
    for ((((x0r, nr), lr), or), dr) in x0
        .chunks_exact(dx)
        .zip(noise.chunks_exact(dx))
        .zip(levels.chunks_exact(m_count))
        .zip(out.chunks_exact(dx))
        .zip(d_out.chunks_exact_mut(dx))
    {
        for (m, (span, &lvl)) in spans.iter().zip(lr).enumerate() {
            if !counted(m, lvl) {
                continue;
            }
            let c = LevelCoeffs::new(schedule.abar[lvl as usize]);
            for i in span.clone() {
                let diff = or[i] - target(prediction, c, x0r[i], nr[i]);
                sum += (diff as f64) * (diff as f64);
                dr[i] = 2.0 * diff * inv;
            }
        }
    }
    (sum / count as f64) as f32
}
