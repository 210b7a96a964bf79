//! Fine-grained anomaly scores (SPEC §4, MDF eq. 2 and Alg. 1): corrupt
//! entries at levels i ∈ I, compare the model's ε̂ with the true ε through the
//! KL between the DDPM posterior and the model's reverse step, and average.
//! The sweep corrupts one entry at a time (all others clean) and runs every
//! corruption of a chunk as one batch; global corrupts all entries at once.
//! The isolated sweep is the sweep with the corrupted entry's step hidden:
//! the other modalities of that step are at the top level K, so an entry is
//! judged by the other steps only, and one corrupted reading cannot make
//! the readings taken beside it look anomalous (docs/spec-notes.md).

use crate::error::Result;
use crate::forward::Forward;
use crate::prediction::{eps_hat, LevelCoeffs};
use crate::rng::Rng;
use crate::schedule::Schedule;
use crate::{bail, ensure};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scoring {
    Sweep,
    Global,
    Isolated,
}

impl Scoring {
    pub fn parse(s: &str) -> Result<Scoring> {
        match s {
            "sweep" => Ok(Scoring::Sweep),
            "global" => Ok(Scoring::Global),
            "isolated" => Ok(Scoring::Isolated),
            _ => bail!("unknown anomaly mode '{s}' (expected sweep, global or isolated)"),
        }
    }

    /// A sweep (plain or isolated) scores one entry per corrupted window;
    /// global scores every entry of each.
    pub fn is_sweep(self) -> bool {
        self != Scoring::Global
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct AnomalyOptions {
    /// I, the noise levels, each in 2..=K.
    pub levels: Vec<usize>,
    pub scoring: Scoring,
    /// Noise samples per level; scores are averaged over them.
    pub samples: usize,
    pub seed: u64,
}

impl AnomalyOptions {
    /// The same options with another scoring.
    pub fn with_scoring(&self, scoring: Scoring) -> AnomalyOptions {
        AnomalyOptions {
            scoring,
            ..self.clone()
        }
    }

    /// Checks the options against a model with K levels.
    pub fn validate(&self, k: usize) -> Result<()> {
        ensure!(!self.levels.is_empty(), "no anomaly levels given");
        for &i in &self.levels {
            ensure!((2..=k).contains(&i), "anomaly level {i} is outside 2..={k}");
        }
        ensure!(self.samples >= 1, "samples must be at least 1");
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct AnomalyScores {
    pub batch: usize,
    pub steps: usize,
    pub modalities: usize,
    /// D `[B, T, M]`.
    pub score: Vec<f32>,
    /// `argmax_{t,m} D` per batch element (first in row-major order on ties).
    pub argmax: Vec<(usize, usize)>,
}

/// `argmax_{t,m} D` of each batch element of `score [B, T, M]`: the first
/// maximum in row-major (t, then m) order.
pub fn localise(score: &[f32], steps: usize, m_count: usize) -> Vec<(usize, usize)> {
    score
        .chunks_exact(steps * m_count)
        .map(|s| {
            let mut best = 0;
            for (i, &v) in s.iter().enumerate() {
                if v > s[best] {
                    best = i;
                }
            }
            (best / m_count, best % m_count)
        })
        .collect()
}

/// The KL weight of level i: β(i)² / (2 β̃_i α(i) (1 − ᾱ(i))).
pub fn kl_weight(s: &Schedule, i: usize) -> f64 {
    let beta = s.beta(i);
    beta * beta / (2.0 * s.posterior_variance(i) * s.alpha(i) * (1.0 - s.abar(i)))
}

/// Windows per forward call in the sweep, bounding memory on long inputs.
const SWEEP_CHUNK: usize = 1024;

/// Scores every entry of `x [B, T, D]`. `noise` is the ε of every entry,
/// reused at every level (then `samples` must be 1); otherwise each sample
/// draws a `[B, T, D]` ε from the seed.
pub fn anomaly(
    f: &mut dyn Forward,
    x: &[f32],
    batch: usize,
    steps: usize,
    noise: Option<&[f32]>,
    opts: &AnomalyOptions,
) -> Result<AnomalyScores> {
    let cfg = f.model().config.clone();
    let schedule = f.model().schedule.clone();
    let (dx, m_count, k) = (cfg.feature_dim(), cfg.n_modalities(), cfg.levels);
    ensure!(
        x.len() == batch * steps * dx,
        "x has {} values, expected B·T·D = {}",
        x.len(),
        batch * steps * dx
    );
    opts.validate(k)?;
    if let Some(n) = noise {
        ensure!(
            n.len() == x.len(),
            "noise has {} values, expected {}",
            n.len(),
            x.len()
        );
        ensure!(
            opts.samples == 1,
            "given noise is one sample; --samples must be 1 with it"
        );
    }
    let spans = cfg.spans();
    let mut score = vec![0.0f64; batch * steps * m_count];
    let mut rng = Rng::new(opts.seed);
    let norm = 1.0 / (opts.levels.len() * opts.samples) as f64;
    for _ in 0..opts.samples {
        let drawn;
        let eps = match noise {
            Some(n) => n,
            None => {
                drawn = rng.normals(x.len());
                &drawn[..]
            }
        };
        match opts.scoring {
            Scoring::Sweep | Scoring::Isolated => sweep(
                f,
                x,
                eps,
                batch,
                steps,
                &opts.levels,
                opts.scoring == Scoring::Isolated,
                &schedule,
                &spans,
                &mut score,
                norm,
            )?,
            Scoring::Global => global(
                f,
                x,
                eps,
                batch,
                steps,
                &opts.levels,
                &schedule,
                &spans,
                &mut score,
                norm,
            )?,
        }
    }
    let score: Vec<f32> = score.iter().map(|&v| v as f32).collect();
    let argmax = localise(&score, steps, m_count);
    Ok(AnomalyScores {
        batch,
        steps,
        modalities: m_count,
        score,
        argmax,
    })
}

/// ‖ε − ε̂‖² over one entry's features.
fn entry_error(
    p: crate::config::Prediction,
    c: LevelCoeffs,
    xn: &[f32],
    o: &[f32],
    eps: &[f32],
) -> f64 {
    xn.iter()
        .zip(o)
        .zip(eps)
        .map(|((&xv, &ov), &e)| {
            let d = (e - eps_hat(p, c, xv, ov)) as f64;
            d * d
        })
        .sum()
}

#[allow(clippy::too_many_arguments)]
fn sweep(
    f: &mut dyn Forward,
    x: &[f32],
    eps: &[f32],
    batch: usize,
    steps: usize,
    levels: &[usize],
    isolate: bool,
    schedule: &Schedule,
    spans: &[std::ops::Range<usize>],
    score: &mut [f64],
    norm: f64,
) -> Result<()> {
    let prediction = f.model().config.prediction();
    let m_count = spans.len();
    let dx = spans.last().map_or(0, |s| s.end);
    let window = steps * dx;
    let top = schedule.abar.len() - 1;
    let hidden = LevelCoeffs::new(schedule.abar[top]);
    // Every corruption (b, level, t, m), in that order.
    let jobs: Vec<(usize, usize, usize, usize)> = (0..batch)
        .flat_map(|b| {
            levels.iter().flat_map(move |&i| {
                (0..steps).flat_map(move |t| (0..m_count).map(move |m| (b, i, t, m)))
            })
        })
        .collect();
    for chunk in jobs.chunks(SWEEP_CHUNK) {
        let n = chunk.len();
        let mut xin = vec![0.0f32; n * window];
        let mut lv = vec![0u32; n * steps * m_count];
        for (w, &(b, i, t, m)) in chunk.iter().enumerate() {
            let c = LevelCoeffs::new(schedule.abar[i]);
            let dst = &mut xin[w * window..(w + 1) * window];
            dst.copy_from_slice(&x[b * window..(b + 1) * window]);
            let base = b * window + t * dx;
            for (mi, span) in spans.iter().enumerate() {
                let (ci, level) = match (mi == m, isolate) {
                    (true, _) => (c, i),
                    (false, true) => (hidden, top),
                    (false, false) => continue,
                };
                for j in span.clone() {
                    dst[t * dx + j] = ci.sqrt_a * x[base + j] + ci.sqrt_1ma * eps[base + j];
                }
                lv[w * steps * m_count + t * m_count + mi] = level as u32;
            }
        }
        let mut out = vec![0.0f32; n * window];
        f.forward(&xin, &lv, n, steps, &mut out)?;
        for (w, &(b, i, t, m)) in chunk.iter().enumerate() {
            let c = LevelCoeffs::new(schedule.abar[i]);
            let at = w * window + t * dx;
            let r = spans[m].clone();
            let e = &eps[b * window + t * dx..][r.clone()];
            let err = entry_error(
                prediction,
                c,
                &xin[at..][r.clone()],
                &out[at..][r.clone()],
                e,
            );
            score[(b * steps + t) * m_count + m] +=
                kl_weight(schedule, i) * err / r.len() as f64 * norm;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn global(
    f: &mut dyn Forward,
    x: &[f32],
    eps: &[f32],
    batch: usize,
    steps: usize,
    levels: &[usize],
    schedule: &Schedule,
    spans: &[std::ops::Range<usize>],
    score: &mut [f64],
    norm: f64,
) -> Result<()> {
    let prediction = f.model().config.prediction();
    let m_count = spans.len();
    let dx = spans.last().map_or(0, |s| s.end);
    let n = batch * levels.len();
    let per = batch * steps * dx;
    let mut xin = vec![0.0f32; n * steps * dx];
    let mut lv = vec![0u32; n * steps * m_count];
    for (li, &i) in levels.iter().enumerate() {
        let c = LevelCoeffs::new(schedule.abar[i]);
        for (j, v) in xin[li * per..(li + 1) * per].iter_mut().enumerate() {
            *v = c.sqrt_a * x[j] + c.sqrt_1ma * eps[j];
        }
        lv[li * batch * steps * m_count..(li + 1) * batch * steps * m_count].fill(i as u32);
    }
    let mut out = vec![0.0f32; xin.len()];
    f.forward(&xin, &lv, n, steps, &mut out)?;
    for (li, &i) in levels.iter().enumerate() {
        let c = LevelCoeffs::new(schedule.abar[i]);
        let wgt = kl_weight(schedule, i);
        for bt in 0..batch * steps {
            for (m, r) in spans.iter().enumerate() {
                let at = li * per + bt * dx;
                let e = &eps[bt * dx..][r.clone()];
                let err = entry_error(
                    prediction,
                    c,
                    &xin[at..][r.clone()],
                    &out[at..][r.clone()],
                    e,
                );
                score[bt * m_count + m] += wgt * err / r.len() as f64 * norm;
            }
        }
    }
    Ok(())
}
