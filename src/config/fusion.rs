//! The `fusion` block of a model config (SPEC §9) and its ablation
//! switches, typed in `Config::fusion` and resolved against the modalities.

use super::Config;
use crate::error::Result;
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};

/// How the anchored sense features of one step become one feature.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fuse {
    /// Channel-wise softmax weights over the senses present (eq. 2).
    #[default]
    Softmax,
    /// The mean over the senses present.
    Mean,
    /// The channel-wise maximum over the senses present.
    Max,
    /// The senses side by side in `senses` order, an absent one as zeros
    /// (not permutation invariant: the paper's counter-example).
    Concat,
}

/// How the fused feature `y` is set against the anchor context `c_{t−1}`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interaction {
    /// Eq. 4: project only when `⟨y, c_{t−1}⟩ < 0`.
    #[default]
    Relaxed,
    /// Eq. 3: always project onto the hyperplane normal to `c_{t−1}`.
    Hard,
    /// No interaction: the token takes `y` itself.
    #[serde(rename = "none")]
    Off,
}

/// `"fusion": {...}` as written in the config JSON (its keys by name, as
/// the block was written when it was untyped JSON).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionConfig {
    /// The modalities fused into one feature, by name.
    pub senses: Vec<String>,
    /// The exteroceptive modality that anchors them (not a sense).
    pub anchor: String,
    /// h, the width of the expert and decoder hidden layers.
    pub hidden: usize,
    /// z, the expert latent.
    pub latent: usize,
    /// a, the shared dimension of the projections and the anchor.
    pub dim: usize,
    #[serde(default)]
    pub fuse: Fuse,
    #[serde(default)]
    pub interaction: Interaction,
    /// (λ1, λ2, λ3) of `λ1·L_diffusion + λ2·L_SSL + λ3·L_NORM`.
    #[serde(default = "default_lambda")]
    pub lambda: [f32; 3],
    /// Training only: the probability that a sense is dropped (fed as a
    /// discard, level K) for a whole window.
    #[serde(default = "default_drop")]
    pub drop: f64,
}

impl Serialize for FusionConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct ByName<'a> {
            anchor: &'a str,
            dim: usize,
            drop: f64,
            fuse: Fuse,
            hidden: usize,
            interaction: Interaction,
            lambda: [f32; 3],
            latent: usize,
            senses: &'a [String],
        }
        ByName {
            anchor: &self.anchor,
            dim: self.dim,
            drop: self.drop,
            fuse: self.fuse,
            hidden: self.hidden,
            interaction: self.interaction,
            lambda: self.lambda,
            latent: self.latent,
            senses: &self.senses,
        }
        .serialize(s)
    }
}

fn default_lambda() -> [f32; 3] {
    [10.0, 1.0, 0.1]
}

fn default_drop() -> f64 {
    0.25
}

/// A validated fusion block resolved against the modalities of its config.
#[derive(Clone, Debug, PartialEq)]
pub struct Fusion {
    pub spec: FusionConfig,
    /// Modality index of each sense, in `spec.senses` order.
    pub senses: Vec<usize>,
    /// Modality index of the anchor.
    pub anchor: usize,
    /// Per modality: is it a sense?
    pub is_sense: Vec<bool>,
}

impl Fusion {
    /// The fusion of a config: `None` without a `fusion` key, an error
    /// naming the problem when the block is malformed.
    pub fn resolve(cfg: &Config) -> Result<Option<Fusion>> {
        let Some(spec) = cfg.fusion.clone() else {
            return Ok(None);
        };
        ensure!(!spec.senses.is_empty(), "bad config: fusion: no senses");
        for (what, v) in [
            ("hidden", spec.hidden),
            ("latent", spec.latent),
            ("dim", spec.dim),
        ] {
            ensure!(v > 0, "bad config: fusion: {what} must be positive");
        }
        for (i, l) in spec.lambda.iter().enumerate() {
            ensure!(
                l.is_finite() && *l >= 0.0,
                "bad config: fusion: lambda[{i}] must be a finite number ≥ 0, got {l}"
            );
        }
        ensure!(
            (0.0..1.0).contains(&spec.drop),
            "bad config: fusion: drop must be in [0, 1), got {}",
            spec.drop
        );
        let index = |name: &str| -> Result<usize> {
            match cfg.modalities.iter().position(|m| m.name == name) {
                Some(i) => Ok(i),
                None => bail!("bad config: fusion: '{name}' is not a modality"),
            }
        };
        let mut is_sense = vec![false; cfg.modalities.len()];
        let mut senses = Vec::with_capacity(spec.senses.len());
        for name in &spec.senses {
            let i = index(name)?;
            ensure!(
                !is_sense[i],
                "bad config: fusion: sense '{name}' appears twice"
            );
            is_sense[i] = true;
            senses.push(i);
        }
        let anchor = index(&spec.anchor)?;
        ensure!(
            !is_sense[anchor],
            "bad config: fusion: the anchor '{}' cannot also be a sense",
            spec.anchor
        );
        Ok(Some(Fusion {
            spec,
            senses,
            anchor,
            is_sense,
        }))
    }

    /// a, the width of `c_t`, of each `z_{t,m}` and of one interaction block.
    pub fn dim(&self) -> usize {
        self.spec.dim
    }

    /// How many a-wide blocks the fused feature has: one, or one per sense
    /// when concatenating (each block then meets `c_{t−1}` on its own).
    pub fn blocks(&self) -> usize {
        match self.spec.fuse {
            Fuse::Concat => self.senses.len(),
            _ => 1,
        }
    }

    /// The width of `y'_t` in the token.
    pub fn width(&self) -> usize {
        self.blocks() * self.dim()
    }

    /// D_in with fusion: `[x, emb(L)]` per non-sense modality, then `[y', emb]`.
    pub fn token_dim(&self, cfg: &Config) -> usize {
        let e = cfg.level_embed_dim;
        let plain: usize = cfg
            .modalities
            .iter()
            .zip(&self.is_sense)
            .filter(|(_, s)| !**s)
            .map(|(m, _)| m.dim + e)
            .sum();
        plain + self.width() + e
    }
}
