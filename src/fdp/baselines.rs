//! The baselines of FDP §V as `Forward` wrappers (SPEC §8), so the sampler,
//! the anomaly score and the CLI run them like any model:
//!
//! - `ScoreComposition` (PoCo): `ε̂ = ε̂_base + λ·ε̂_other` of two separately
//!   trained models;
//! - `ModalityGuidance` (classifier-free guidance over modalities, one MDF
//!   model): `ε̂ = ε̂(hidden discarded) + w·(ε̂(all) − ε̂(hidden discarded))`;
//! - `BaseView`: a model that was trained with hidden modalities (`hide`),
//!   fed the base view it was trained on (hidden features 0 at level K).
//!
//! The combinations are made in ε-space whatever the inner models predict:
//! each inner head output `o` becomes `ε̂ = prediction::eps_hat(p, ᾱ(k), x, o)`
//! at the entry's own input and level, the ε̂ are combined, and the wrapper
//! returns the combination as the head output of an equivalent
//! `epsilon`-prediction model (its `model()` is the first inner model's with
//! `prediction` set to `epsilon`). The sampler and the anomaly score then
//! take `ε̂ = o` and `x̂0 = (x − sqrt(1−ᾱ)·ε̂)/sqrt(ᾱ)` from it, so sampling a
//! wrapper follows the `epsilon` defaults (clipping at 5).

use super::{base_view, hidden_mask};
use crate::backend::{Engine, Forward};
use crate::config::{Config, Prediction};
use crate::ensure;
use crate::error::Result;
use crate::model::Denoiser;
use crate::prediction::{eps_hat, LevelCoeffs};
use crate::rng::Rng;

/// `o ← ε̂(x, o)` in place under the prediction type of `model`.
fn to_eps(model: &Denoiser, x: &[f32], levels: &[u32], o: &mut [f32]) {
    let c = &model.config;
    let p = c.prediction();
    if p == Prediction::Epsilon {
        return;
    }
    let (dx, m_count) = (c.feature_dim(), c.n_modalities());
    let spans = c.spans();
    for ((xr, lr), or) in x
        .chunks_exact(dx)
        .zip(levels.chunks_exact(m_count))
        .zip(o.chunks_exact_mut(dx))
    {
        for (span, &k) in spans.iter().zip(lr) {
            let co = LevelCoeffs::new(model.schedule.abar[k as usize]);
            for i in span.clone() {
                or[i] = eps_hat(p, co, xr[i], or[i]);
            }
        }
    }
}

/// `model`'s denoiser as an equivalent `epsilon` model.
fn as_epsilon(model: &Denoiser) -> Denoiser {
    let mut d = model.clone();
    d.config.prediction = Some(Prediction::Epsilon);
    d
}

/// Refuses two models that do not read the same windows.
fn check_compatible(a: &Config, b: &Config) -> Result<()> {
    let names = |c: &Config| {
        c.modalities
            .iter()
            .map(|m| format!("{}:{}", m.name, m.dim))
            .collect::<Vec<_>>()
            .join(",")
    };
    ensure!(
        a.modalities == b.modalities,
        "the two models have different modalities ({} vs {})",
        names(a),
        names(b)
    );
    ensure!(
        a.levels == b.levels,
        "the two models have different numbers of levels ({} vs {})",
        a.levels,
        b.levels
    );
    Ok(())
}

/// PoCo's score composition: `ε̂ = ε̂_base + λ·ε̂_other` (λ = 0.1 in FDP §V).
pub struct ScoreComposition {
    base: Box<dyn Engine>,
    other: Box<dyn Engine>,
    lambda: f32,
    model: Denoiser,
    buf: Vec<f32>,
}

impl ScoreComposition {
    /// `base` is usually a `BaseView` of a base trained with hidden
    /// modalities, `other` a model over all modalities.
    pub fn new(base: Box<dyn Engine>, other: Box<dyn Engine>, lambda: f32) -> Result<Self> {
        ensure!(
            lambda.is_finite(),
            "the composition weight λ must be finite, got {lambda}"
        );
        check_compatible(&base.model().config, &other.model().config)?;
        let model = as_epsilon(base.model());
        Ok(ScoreComposition {
            base,
            other,
            lambda,
            model,
            buf: Vec::new(),
        })
    }
}

impl Forward for ScoreComposition {
    fn model(&self) -> &Denoiser {
        &self.model
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()> {
        // The inner forwards validate shapes and levels before `to_eps`
        // indexes the schedule with them.
        self.base.forward(x, levels, batch, steps, out)?;
        to_eps(self.base.model(), x, levels, out);
        self.buf.resize(out.len(), 0.0);
        self.other.forward(x, levels, batch, steps, &mut self.buf)?;
        to_eps(self.other.model(), x, levels, &mut self.buf);
        for (o, &e) in out.iter_mut().zip(&self.buf) {
            *o += self.lambda * e;
        }
        Ok(())
    }
}

impl Engine for ScoreComposition {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        format!(
            "{} (score composition, λ = {})",
            self.base.device_name(),
            self.lambda
        )
    }
}

/// Modality-level classifier-free guidance from one MDF model:
/// `ε̂ = ε̂_d + w·(ε̂_all − ε̂_d)`, with `ε̂_d` the model's ε̂ when the hidden
/// modalities are discarded. Discarding is the sampler's (SPEC §4): the
/// hidden entries are fed as ε at level K, ε drawn once per batch shape from
/// the wrapper's seed and reused by every call with that shape (so a
/// sampling loop sees one fixed draw, as a discard block does). On the
/// hidden entries themselves the result mixes the ε̂ of two different
/// inputs; they should be conditions or discards, whose outputs the sampler
/// does not use.
pub struct ModalityGuidance {
    inner: Box<dyn Engine>,
    hidden: Vec<bool>,
    w: f32,
    rng: Rng,
    model: Denoiser,
    /// The discard noise of the current shape, `[B, T, D]`.
    noise: Vec<f32>,
    shape: (usize, usize),
    xd: Vec<f32>,
    ld: Vec<u32>,
    buf: Vec<f32>,
}

impl ModalityGuidance {
    pub fn new(inner: Box<dyn Engine>, hidden: &[String], w: f32, seed: u64) -> Result<Self> {
        ensure!(
            w.is_finite(),
            "the guidance weight w must be finite, got {w}"
        );
        let hidden = hidden_mask(&inner.model().config, hidden)?;
        let model = as_epsilon(inner.model());
        Ok(ModalityGuidance {
            inner,
            hidden,
            w,
            rng: Rng::new(seed),
            model,
            noise: Vec::new(),
            shape: (0, 0),
            xd: Vec::new(),
            ld: Vec::new(),
            buf: Vec::new(),
        })
    }

    /// The inputs of the discarded call for `x`, `levels`: hidden entries
    /// replaced by the shape's noise at level K.
    fn discarded(&mut self, x: &[f32], levels: &[u32], batch: usize, steps: usize) {
        if self.shape != (batch, steps) {
            self.noise = self.rng.normals(x.len());
            self.shape = (batch, steps);
        }
        let c = &self.model.config;
        let (dx, m_count, k) = (c.feature_dim(), c.n_modalities(), c.levels as u32);
        self.xd.clear();
        self.xd.extend_from_slice(x);
        self.ld.clear();
        self.ld.extend_from_slice(levels);
        let spans = c.spans();
        for ((xr, lr), nr) in self
            .xd
            .chunks_exact_mut(dx)
            .zip(self.ld.chunks_exact_mut(m_count))
            .zip(self.noise.chunks_exact(dx))
        {
            for ((span, l), &h) in spans.iter().zip(lr.iter_mut()).zip(&self.hidden) {
                if h {
                    xr[span.clone()].copy_from_slice(&nr[span.clone()]);
                    *l = k;
                }
            }
        }
    }
}

impl Forward for ModalityGuidance {
    fn model(&self) -> &Denoiser {
        &self.model
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()> {
        self.inner.forward(x, levels, batch, steps, out)?;
        to_eps(self.inner.model(), x, levels, out);
        self.discarded(x, levels, batch, steps);
        self.buf.resize(out.len(), 0.0);
        self.inner
            .forward(&self.xd, &self.ld, batch, steps, &mut self.buf)?;
        to_eps(self.inner.model(), &self.xd, &self.ld, &mut self.buf);
        for (o, &d) in out.iter_mut().zip(&self.buf) {
            *o = d + self.w * (*o - d);
        }
        Ok(())
    }
}

impl Engine for ModalityGuidance {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        format!(
            "{} (modality guidance, w = {})",
            self.inner.device_name(),
            self.w
        )
    }
}

/// A model fed the base view: hidden modalities' features 0 at level K,
/// as a base trained with `hide` saw them. Outputs are the inner model's,
/// in its own prediction type.
pub struct BaseView {
    inner: Box<dyn Engine>,
    hidden: Vec<bool>,
    xb: Vec<f32>,
    lb: Vec<u32>,
}

impl BaseView {
    pub fn new(inner: Box<dyn Engine>, hidden: &[String]) -> Result<Self> {
        let hidden = hidden_mask(&inner.model().config, hidden)?;
        Ok(BaseView {
            inner,
            hidden,
            xb: Vec::new(),
            lb: Vec::new(),
        })
    }
}

impl Forward for BaseView {
    fn model(&self) -> &Denoiser {
        self.inner.model()
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()> {
        let c = &self.inner.model().config;
        if x.len() != batch * steps * c.feature_dim()
            || levels.len() != batch * steps * c.n_modalities()
        {
            // Let the inner model word the shape error.
            return self.inner.forward(x, levels, batch, steps, out);
        }
        self.xb.resize(x.len(), 0.0);
        self.lb.resize(levels.len(), 0);
        base_view(c, &self.hidden, x, levels, &mut self.xb, &mut self.lb);
        self.inner.forward(&self.xb, &self.lb, batch, steps, out)
    }
}

impl Engine for BaseView {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        self.inner.device_name()
    }
}
