//! What the head output means (SPEC §3): the prediction type turns the output
//! `o` at level k (ᾱ = a) into the clean estimate x̂0 and the noise estimate ε̂.

use crate::config::Prediction;
use crate::model::Denoiser;

/// Coefficients of one level: sqrt(a) and sqrt(1 − a).
#[derive(Clone, Copy, Debug)]
pub struct LevelCoeffs {
    pub sqrt_a: f32,
    pub sqrt_1ma: f32,
}

impl LevelCoeffs {
    pub fn new(abar: f32) -> Self {
        LevelCoeffs {
            sqrt_a: abar.sqrt(),
            sqrt_1ma: (1.0 - abar).sqrt(),
        }
    }
}

/// x̂0 from the input `x` at the level and the head output `o`.
#[inline]
pub fn x0_hat(p: Prediction, c: LevelCoeffs, x: f32, o: f32) -> f32 {
    match p {
        Prediction::Epsilon => (x - c.sqrt_1ma * o) / c.sqrt_a,
        Prediction::VPrediction => c.sqrt_a * x - c.sqrt_1ma * o,
        Prediction::Sample => o,
    }
}

/// ε̂ from the input `x` at the level and the head output `o`. For `sample`
/// models at level 0 (a = 1) the formula divides by zero; a clean entry holds
/// no noise, so ε̂ is 0 there.
#[inline]
pub fn eps_hat(p: Prediction, c: LevelCoeffs, x: f32, o: f32) -> f32 {
    match p {
        Prediction::Epsilon => o,
        Prediction::VPrediction => c.sqrt_1ma * x + c.sqrt_a * o,
        Prediction::Sample => {
            if c.sqrt_1ma == 0.0 {
                0.0
            } else {
                (x - c.sqrt_a * o) / c.sqrt_1ma
            }
        }
    }
}

/// The training target of the prediction type for clean `x0` and noise `eps`.
#[inline]
pub fn target(p: Prediction, c: LevelCoeffs, x0: f32, eps: f32) -> f32 {
    match p {
        Prediction::Epsilon => eps,
        Prediction::VPrediction => c.sqrt_a * eps - c.sqrt_1ma * x0,
        Prediction::Sample => x0,
    }
}

/// ε̂ `[B, T, D]` of a whole window from the inputs `x`, the head output `out`
/// and the levels `[B, T, M]` it was run at, as `forcing eval` writes it.
pub fn eps_hats(model: &Denoiser, x: &[f32], out: &[f32], levels: &[u32]) -> Vec<f32> {
    let c = &model.config;
    let (dx, m_count) = (c.feature_dim(), c.n_modalities());
    let spans = c.spans();
    let mut eps = vec![0.0f32; x.len()];
    for bt in 0..x.len() / dx {
        for (m, span) in spans.iter().enumerate() {
            let coeffs = LevelCoeffs::new(model.schedule.abar[levels[bt * m_count + m] as usize]);
            for j in span.clone() {
                let i = bt * dx + j;
                eps[i] = eps_hat(c.prediction(), coeffs, x[i], out[i]);
            }
        }
    }
    eps
}
