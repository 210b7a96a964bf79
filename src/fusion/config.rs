//! The `fusion` block of a model config (SPEC §9), its ablation switches,
//! and where its tensors live in the flat parameter buffer.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::Linear;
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

/// `"fusion": {...}` as written in the config JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
        let Some(value) = cfg.extra.get("fusion") else {
            return Ok(None);
        };
        let spec: FusionConfig = serde_json::from_value(value.clone())
            .map_err(|e| Error::Msg(format!("bad config: fusion: {e}")))?;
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

/// The `fusion.*` tensors of one model inside its flat buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct FusionSlots {
    pub fusion: Fusion,
    /// `fusion.expert.{m}.{0..3}` per sense, in `senses` order.
    pub experts: Vec<[Linear; 4]>,
    /// `fusion.decoder.{m}.{0..2}` per sense.
    pub decoders: Vec<[Linear; 3]>,
    /// `fusion.proj.{m}`: z → a.
    pub proj: Vec<Linear>,
    /// `fusion.anchor`: d_anchor → a.
    pub anchor: Linear,
}

impl FusionSlots {
    /// Adds the tensors through `linear(name, out, inp)`, which places a
    /// `{name}.weight` and `{name}.bias` pair in the buffer.
    pub fn build(
        fusion: Fusion,
        cfg: &Config,
        prefix: &str,
        linear: &mut dyn FnMut(&str, usize, usize) -> Linear,
    ) -> FusionSlots {
        let (h, z, a) = (fusion.spec.hidden, fusion.spec.latent, fusion.spec.dim);
        let mut experts = Vec::new();
        let mut decoders = Vec::new();
        let mut proj = Vec::new();
        for &m in &fusion.senses {
            let (name, d) = (&cfg.modalities[m].name, cfg.modalities[m].dim);
            let e = |j: usize| format!("{prefix}fusion.expert.{name}.{j}");
            experts.push([
                linear(&e(0), h, d),
                linear(&e(1), h, h),
                linear(&e(2), h, h),
                linear(&e(3), z, h),
            ]);
            let g = |j: usize| format!("{prefix}fusion.decoder.{name}.{j}");
            decoders.push([
                linear(&g(0), h, z),
                linear(&g(1), h, h),
                linear(&g(2), d, h),
            ]);
            proj.push(linear(&format!("{prefix}fusion.proj.{name}"), a, z));
        }
        let da = cfg.modalities[fusion.anchor].dim;
        let anchor = linear(&format!("{prefix}fusion.anchor"), a, da);
        FusionSlots {
            fusion,
            experts,
            decoders,
            proj,
            anchor,
        }
    }

    pub fn linears(&self) -> Vec<Linear> {
        let mut out = Vec::new();
        for ((e, g), p) in self.experts.iter().zip(&self.decoders).zip(&self.proj) {
            out.extend(e);
            out.extend(g);
            out.push(*p);
        }
        out.push(self.anchor);
        out
    }
}
