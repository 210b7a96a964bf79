//! DDIM over the blocks of the noise-level matrix (SPEC §4). Targets start as
//! ε at level K and move down the trailing levels together; conditions are
//! fed unchanged at their own level; discards stay the noise drawn once, at K.

use crate::config::Prediction;
use crate::ensure;
use crate::error::Result;
use crate::forward::Forward;
use crate::level::{Block, Blocks};
use crate::prediction::{eps_hat, x0_hat, LevelCoeffs};
use crate::rng::Rng;
use crate::schedule::Schedule;

#[derive(Clone, Debug, PartialEq)]
pub struct SampleOptions {
    /// S, the number of DDIM steps.
    pub steps: usize,
    /// η: 0 is deterministic DDIM, 1 is DDPM-like.
    pub eta: f32,
    /// A floor under each step's σ (0: the SPEC's DDIM). DPPO fine-tuning
    /// (`dppo`) samples with one so that every step, the last included, is
    /// a Gaussian whose likelihood the policy gradient can use.
    pub min_sigma: f32,
    /// Clamp x̂0 to [−c, c]; `None` is off.
    pub clip: Option<f32>,
    /// Seeds the noise that is not given and the per-step z when η > 0.
    pub seed: u64,
}

impl SampleOptions {
    /// The SPEC §4 defaults for a prediction type: clipping at 5 for
    /// `epsilon` (the first step from level K divides by sqrt(ᾱ(K))), off
    /// for `v_prediction` and `sample`.
    pub fn defaults(prediction: Prediction, steps: usize) -> SampleOptions {
        SampleOptions {
            steps,
            eta: 0.0,
            min_sigma: 0.0,
            clip: default_clip(prediction),
            seed: 0,
        }
    }
}

pub fn default_clip(prediction: Prediction) -> Option<f32> {
    match prediction {
        Prediction::Epsilon => Some(5.0),
        Prediction::VPrediction | Prediction::Sample => None,
    }
}

/// The coefficients of one DDIM step from level `from` to `to` (SPEC §4),
/// computed in f64 and held in f32 as every sampler (CPU, GPU, `dppo`) uses
/// them: `x_next = c_x0·x̂0 + c_eps·ε̂ + sigma·z`.
#[derive(Clone, Copy, Debug)]
pub struct DdimStep {
    pub here: LevelCoeffs,
    pub c_x0: f32,
    pub c_eps: f32,
    pub sigma: f32,
}

impl DdimStep {
    pub fn new(s: &Schedule, from: usize, to: usize, eta: f32, min_sigma: f32) -> DdimStep {
        let (a, a_next) = (s.abar(from), s.abar(to));
        let sigma =
            (eta as f64 * ((1.0 - a_next) / (1.0 - a)).sqrt() * (1.0 - a / a_next).max(0.0).sqrt())
                .max(min_sigma as f64);
        DdimStep {
            here: LevelCoeffs::new(s.abar[from]),
            c_x0: a_next.sqrt() as f32,
            c_eps: (1.0 - a_next - sigma * sigma).max(0.0).sqrt() as f32,
            sigma: sigma as f32,
        }
    }
}

/// The checks every sampler makes of η and σ's floor.
pub(crate) fn check_noise(opts: &SampleOptions) -> Result<()> {
    ensure!(
        opts.eta >= 0.0 && opts.eta.is_finite(),
        "eta must be a finite number ≥ 0, got {}",
        opts.eta
    );
    ensure!(
        opts.min_sigma >= 0.0 && opts.min_sigma.is_finite(),
        "min_sigma must be a finite number ≥ 0, got {}",
        opts.min_sigma
    );
    Ok(())
}

/// Samples the target entries of `x [B, T, D]` given the blocks. `noise`
/// (`[B, T, D]`) is the ε of target and discard entries; when absent it is
/// drawn from the seed (one normal per value, in row-major order). With
/// η > 0 each step then draws a fresh `[B, T, D]` z from the same stream.
pub fn sample(
    f: &mut dyn Forward,
    x: &[f32],
    blocks: &Blocks,
    noise: Option<&[f32]>,
    opts: &SampleOptions,
) -> Result<Vec<f32>> {
    sample_with(
        f,
        x,
        blocks,
        noise,
        Draws::Shared(Rng::new(opts.seed)),
        opts,
    )
}

/// `sample` over a batch whose window b draws from its own stream,
/// `seeds[b]` (`opts.seed` is ignored): each window gets exactly the draws
/// `sample` gives it alone with that seed, so windows of independent
/// callers (`serve`'s clients) batch into one forward per step without
/// changing anyone's plan.
pub fn sample_windows(
    f: &mut dyn Forward,
    x: &[f32],
    blocks: &Blocks,
    seeds: &[u64],
    opts: &SampleOptions,
) -> Result<Vec<f32>> {
    ensure!(
        seeds.len() == blocks.batch,
        "{} seeds for a batch of {} windows",
        seeds.len(),
        blocks.batch
    );
    let rngs = seeds.iter().map(|&s| Rng::new(s)).collect();
    sample_with(f, x, blocks, None, Draws::PerWindow(rngs), opts)
}

/// Where a sampler's random draws come from: one stream over the whole
/// `[B, T, D]` batch, or one stream per window.
enum Draws {
    Shared(Rng),
    PerWindow(Vec<Rng>),
}

impl Draws {
    /// Fills `out` (`[B, T, D]`) with standard normals.
    fn fill(&mut self, out: &mut [f32]) {
        match self {
            Draws::Shared(rng) => rng.fill_normal(out),
            Draws::PerWindow(rngs) => {
                // Each window's stream is its own, so the windows draw side
                // by side: with η > 0 a step's normals (Box–Muller, a log
                // and a sine and cosine a pair) are about a tenth of a
                // served batch's time (perf), all on one core if drawn in
                // turn.
                use rayon::prelude::*;
                let w = out.len() / rngs.len();
                rngs.par_iter_mut()
                    .zip(out.par_chunks_exact_mut(w))
                    .with_min_len(4)
                    .for_each(|(rng, chunk)| rng.fill_normal(chunk));
            }
        }
    }
}

fn sample_with(
    f: &mut dyn Forward,
    x: &[f32],
    blocks: &Blocks,
    noise: Option<&[f32]>,
    mut draws: Draws,
    opts: &SampleOptions,
) -> Result<Vec<f32>> {
    let cfg = f.model().config.clone();
    let schedule = f.model().schedule.clone();
    let (batch, steps) = (blocks.batch, blocks.steps);
    let dx = cfg.feature_dim();
    let m_count = cfg.n_modalities();
    let k = cfg.levels as u32;
    ensure!(
        blocks.modalities == m_count,
        "blocks have {} modalities, the model has {m_count}",
        blocks.modalities
    );
    crate::forward::check_window(&cfg, x, batch, steps)?;
    check_noise(opts)?;
    if let Some(c) = opts.clip {
        ensure!(
            c > 0.0 && c.is_finite(),
            "clip must be a positive number, got {c}"
        );
    }
    let fusion = f.model().layout.fusion.as_ref().map(|s| &s.fusion);
    crate::level::check_fused_senses(fusion, &cfg, blocks)?;
    let trail = schedule.trailing_steps(opts.steps)?;
    let mut drawn;
    let noise = match noise {
        Some(n) => {
            ensure!(
                n.len() == x.len(),
                "noise has {} values, expected {}",
                n.len(),
                x.len()
            );
            n
        }
        None => {
            drawn = vec![0.0f32; x.len()];
            draws.fill(&mut drawn);
            &drawn[..]
        }
    };
    let spans = cfg.spans();
    let entries = |kind: Block| -> Vec<std::ops::Range<usize>> {
        let mut out = Vec::new();
        for bt in 0..batch * steps {
            for (m, span) in spans.iter().enumerate() {
                if blocks.block[bt * m_count + m] == kind {
                    out.push(bt * dx + span.start..bt * dx + span.end);
                }
            }
        }
        out
    };
    let targets = entries(Block::Target);
    let mut cur = x.to_vec();
    for r in targets.iter().chain(&entries(Block::Discard)) {
        cur[r.clone()].copy_from_slice(&noise[r.clone()]);
    }
    let prediction = cfg.prediction();
    let mut levels = vec![0u32; batch * steps * m_count];
    let mut out = vec![0.0f32; x.len()];
    let mut z = vec![0.0f32; x.len()];
    for w in trail.windows(2) {
        let (from, to) = (w[0], w[1]);
        blocks.levels_with_targets_at(from as u32, k, &mut levels);
        f.forward(&cur, &levels, batch, steps, &mut out)?;
        let DdimStep {
            here,
            c_x0,
            c_eps,
            sigma,
        } = DdimStep::new(&schedule, from, to, opts.eta, opts.min_sigma);
        if sigma > 0.0 {
            draws.fill(&mut z);
        }
        for r in &targets {
            for i in r.clone() {
                let mut x0 = x0_hat(prediction, here, cur[i], out[i]);
                if let Some(c) = opts.clip {
                    x0 = x0.clamp(-c, c);
                }
                let eps = eps_hat(prediction, here, cur[i], out[i]);
                let mut next = c_x0 * x0 + c_eps * eps;
                if sigma > 0.0 {
                    next += sigma * z[i];
                }
                cur[i] = next;
            }
        }
    }
    Ok(cur)
}
