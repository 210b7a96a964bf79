//! The model config (SPEC §1, §3, §6): modalities in order, transformer sizes,
//! the number of noise levels and the prediction type. It travels as JSON in a
//! checkpoint's `forcing.config`. Keys it does not know are refused by name,
//! at every level (a typo such as `"predicton"` must not train the wrong
//! model); the extension blocks forcing writes itself (`fusion`, `fdp`,
//! `sampling`) are checked by their own strict readers.

mod fusion;

pub use fusion::{Fuse, Fusion, FusionConfig, Interaction};

use crate::error::Result;
use crate::{bail, ensure};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::ops::Range;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Sensed at run time.
    Observation,
    /// Only in training data.
    Privileged,
    /// Commanded.
    Action,
    /// Task signal.
    Reward,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The network predicts the noise ε (the MDF paper's choice).
    #[default]
    Epsilon,
    /// The network predicts v = sqrt(a)·ε − sqrt(1−a)·x0.
    VPrediction,
    /// The network predicts x0.
    Sample,
}

impl Prediction {
    pub fn name(self) -> &'static str {
        match self {
            Prediction::Epsilon => "epsilon",
            Prediction::VPrediction => "v_prediction",
            Prediction::Sample => "sample",
        }
    }
}

/// A point cloud's workspace box, `[[x, y, z] min, [x, y, z] max]`, in the
/// cloud's own (recorded) frame (`data::frame::crop`).
pub type Bounds = [[f32; 3]; 2];

/// The coordinates of the origin a `relative_to` cloud is taken relative
/// to. `xy` keeps the recorded heights: on a tabletop, what is on the table
/// and what is above it stay apart by height in every cloud, which a
/// per-point encoder can only tell when the height is not relative to a
/// moving hand.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RelativeAxes {
    #[default]
    Xyz,
    Xy,
}

impl RelativeAxes {
    /// How many of the origin's leading values (x y z) are subtracted.
    pub fn count(self) -> usize {
        match self {
            RelativeAxes::Xyz => 3,
            RelativeAxes::Xy => 2,
        }
    }

    /// As the dataset TOML and the model config spell it.
    pub fn name(self) -> &'static str {
        match self {
            RelativeAxes::Xyz => "xyz",
            RelativeAxes::Xy => "xy",
        }
    }

    pub fn is_xyz(&self) -> bool {
        *self == RelativeAxes::Xyz
    }
}

/// Whether `b` is a box: finite corners, min ≤ max on every axis.
pub fn valid_bounds(b: &Bounds) -> bool {
    (0..3).all(|a| b[0][a].is_finite() && b[1][a].is_finite() && b[0][a] <= b[1][a])
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Modality {
    pub name: String,
    pub dim: usize,
    pub role: Role,
    /// A point cloud whose points are taken relative to a position: the
    /// first three features (x y z) of the named modality at the same step,
    /// before the tokenizer sees them (docs/data.md, "relative_to").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relative_to: Option<String>,
    /// Which of that position's coordinates are subtracted (docs/data.md,
    /// "relative_axes"): all three, or x and y only, so heights stay in the
    /// recorded frame.
    #[serde(default, skip_serializing_if = "RelativeAxes::is_xyz")]
    pub relative_axes: RelativeAxes,
    /// A point cloud cropped to this box (`[[x, y, z] min, [x, y, z] max]`,
    /// the recorded frame, before `relative_to`) and resampled to its point
    /// count (docs/data.md, "bounds").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bounds: Option<Bounds>,
    /// A camera modality's frame layout: its features are a C × H × W
    /// frame (docs/data.md, "Camera frames"). `forcing train` records it
    /// from the dataset, so predictions are written as images and the
    /// insertion task's camera renders at the model's size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<ImageShape>,
}

/// A frame's layout: `channels` (1 or 3) planes of `height` rows of `width`
/// values, depth in metres or intensity in [0, 1].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageShape {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub depth: bool,
}

/// Serialised by hand (below) so the keys keep the order every file has had.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct Config {
    pub modalities: Vec<Modality>,
    pub d_model: usize,
    pub n_layers: usize,
    pub n_heads: usize,
    #[serde(serialize_with = "whole_as_integer")]
    pub mlp_ratio: f64,
    pub level_embed_dim: usize,
    pub max_len: usize,
    /// K: the number of noise levels above clean.
    #[serde(default = "default_levels")]
    pub levels: usize,
    #[serde(default)]
    pub prediction: Option<Prediction>,
    /// The fusion front-end (SPEC §9), checked against the modalities by
    /// `validate`.
    #[serde(default, deserialize_with = "fusion_block")]
    pub fusion: Option<FusionConfig>,
    /// The other extension blocks (`EXTENSION_KEYS`); `validate` refuses
    /// any other key.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Reads `"fusion"` with its errors prefixed by the key, as every other
/// config error names where it is.
fn fusion_block<'de, D: Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<FusionConfig>, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    serde_json::from_value(v)
        .map(Some)
        .map_err(|e| serde::de::Error::custom(format!("fusion: {e}")))
}

impl Serialize for Config {
    /// The core keys in field order, then the extension blocks by name
    /// (`fdp`, `fusion`, `sampling`), each block's keys by name: the bytes
    /// a config had when every block was untyped JSON.
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Wire<'a> {
            modalities: &'a [Modality],
            d_model: usize,
            n_layers: usize,
            n_heads: usize,
            #[serde(serialize_with = "whole_as_integer")]
            mlp_ratio: f64,
            level_embed_dim: usize,
            max_len: usize,
            levels: usize,
            #[serde(skip_serializing_if = "Option::is_none")]
            prediction: Option<Prediction>,
            #[serde(flatten)]
            blocks: std::collections::BTreeMap<&'a str, Block<'a>>,
        }
        #[derive(Serialize)]
        #[serde(untagged)]
        enum Block<'a> {
            Json(&'a serde_json::Value),
            Fusion(&'a FusionConfig),
        }
        let mut blocks: std::collections::BTreeMap<_, _> = self
            .extra
            .iter()
            .map(|(k, v)| (k.as_str(), Block::Json(v)))
            .collect();
        if let Some(f) = &self.fusion {
            blocks.insert("fusion", Block::Fusion(f));
        }
        Wire {
            modalities: &self.modalities,
            d_model: self.d_model,
            n_layers: self.n_layers,
            n_heads: self.n_heads,
            mlp_ratio: self.mlp_ratio,
            level_embed_dim: self.level_embed_dim,
            max_len: self.max_len,
            levels: self.levels,
            prediction: self.prediction,
            blocks,
        }
        .serialize(s)
    }
}

/// The largest K a config may ask for (the schedule holds K + 1 values).
pub const MAX_LEVELS: usize = 1 << 16;

/// The most parameters a config may ask for: 2^30 f32 values, 4 GiB.
pub const MAX_PARAMS: usize = 1 << 30;

/// The config keys beside the core ones: a fusion front-end (SPEC §9), an
/// FDP residual (SPEC §8, only in `fdp/1` files), a recorded sampler and
/// the rate of the data the model was trained on.
pub const EXTENSION_KEYS: [&str; 4] = [FDP_KEY, "fusion", SAMPLING_KEY, RATE_KEY];

/// The config key under which `forcing train` records its dataset's
/// `rate_hz`: the control rate one window step stands for, from which the
/// runtime times its plans (`RuntimeOptions::execute_for`).
pub const RATE_KEY: &str = "rate_hz";

/// The config key that holds an FDP residual's config inside an `fdp/1`
/// file's config (`fdp::FdpConfig`).
pub const FDP_KEY: &str = "fdp";

/// Writes a whole number as a JSON integer (`4`, not `4.0`), so readers that
/// pass a width ratio to an integer API (PyTorch's `nn.Linear`) take it.
pub(crate) fn whole_as_integer<S: serde::Serializer>(
    v: &f64,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    if v.fract() == 0.0 && v.abs() < 9.0e15 {
        s.serialize_i64(*v as i64)
    } else {
        s.serialize_f64(*v)
    }
}

fn default_levels() -> usize {
    1000
}

/// The config key under which `forcing task dppo` records the sampler a
/// model was tuned with: `{"eta": η, "min_sigma": σ}`. Other readers of the
/// checkpoint keep and ignore it (SPEC §6).
pub const SAMPLING_KEY: &str = "sampling";

/// How a model is meant to plan: η and the floor under σ of its DDIM steps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sampling {
    pub eta: f32,
    pub min_sigma: f32,
}

impl Config {
    /// The sampler recorded under `SAMPLING_KEY`, if any.
    pub fn sampling(&self) -> Result<Option<Sampling>> {
        let Some(v) = self.extra.get(SAMPLING_KEY) else {
            return Ok(None);
        };
        match serde_json::from_value::<Sampling>(v.clone()) {
            Ok(s)
                if s.eta.is_finite()
                    && s.eta >= 0.0
                    && s.min_sigma.is_finite()
                    && s.min_sigma >= 0.0 =>
            {
                Ok(Some(s))
            }
            _ => bail!(
                "bad config: '{SAMPLING_KEY}' is {v}, not {{\"eta\": η ≥ 0, \"min_sigma\": σ ≥ 0}}"
            ),
        }
    }

    /// The control rate recorded under `RATE_KEY`, if any: a positive
    /// number of steps per second, at most 1e9 as a dataset's `rate_hz`.
    pub fn rate_hz(&self) -> Result<Option<f64>> {
        let Some(v) = self.extra.get(RATE_KEY) else {
            return Ok(None);
        };
        match v.as_f64() {
            Some(r) if r > 0.0 && r <= 1e9 => Ok(Some(r)),
            _ => bail!("bad config: '{RATE_KEY}' is {v}, not a rate in (0, 1e9] Hz"),
        }
    }

    pub fn set_rate_hz(&mut self, rate_hz: f64) {
        self.extra.insert(RATE_KEY.to_string(), rate_hz.into());
    }

    pub fn set_sampling(&mut self, s: Sampling) {
        let v = serde_json::to_value(s).expect("sampling serialises");
        self.extra.insert(SAMPLING_KEY.to_string(), v);
    }

    /// Parses and validates a config from JSON text.
    pub fn from_json(text: &str) -> Result<Config> {
        let cfg: Config = match serde_json::from_str(text) {
            Ok(c) => c,
            Err(e) => bail!("bad config: {e}"),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        if let Some(key) = self
            .extra
            .keys()
            .find(|k| !EXTENSION_KEYS.contains(&k.as_str()))
        {
            bail!(
                "bad config: unknown key '{key}' (known: modalities, d_model, n_layers, n_heads, mlp_ratio, level_embed_dim, max_len, levels, prediction, {})",
                EXTENSION_KEYS.join(", ")
            );
        }
        ensure!(
            !self.extra.contains_key("fusion"),
            "bad config: a fusion block in `extra` is not read; it belongs in `Config::fusion`"
        );
        ensure!(!self.modalities.is_empty(), "bad config: no modalities");
        self.sampling()?;
        self.rate_hz()?;
        for (i, m) in self.modalities.iter().enumerate() {
            ensure!(
                !m.name.is_empty(),
                "bad config: modality {i} has an empty name"
            );
            ensure!(m.dim > 0, "bad config: modality '{}' has dim 0", m.name);
            ensure!(
                !self.modalities[..i].iter().any(|o| o.name == m.name),
                "bad config: modality '{}' appears twice",
                m.name
            );
        }
        for m in &self.modalities {
            if let Some(s) = m.image {
                ensure!(
                    (s.channels == 1 || s.channels == 3 && !s.depth)
                        && s.channels
                            .checked_mul(s.width)
                            .and_then(|n| n.checked_mul(s.height))
                            == Some(m.dim),
                    "bad config: modality '{}' has dim {} but an image of {} × {} × {}{}",
                    m.name,
                    m.dim,
                    s.channels,
                    s.height,
                    s.width,
                    if s.depth { " (depth)" } else { "" }
                );
            }
            if let Some(b) = &m.bounds {
                ensure!(
                    valid_bounds(b),
                    "bad config: modality '{}' has bounds {b:?}, not a box (finite, min ≤ max per axis)",
                    m.name
                );
            }
            ensure!(
                m.relative_to.is_some() || m.relative_axes.is_xyz(),
                "bad config: modality '{}' has relative_axes but no relative_to",
                m.name
            );
            if let Some(r) = &m.relative_to {
                let Some(origin) = self.modalities.iter().find(|o| &o.name == r) else {
                    bail!(
                        "bad config: modality '{}' is relative_to '{r}', which is not a modality",
                        m.name
                    );
                };
                ensure!(
                    origin.relative_to.is_none() && origin.dim >= 3,
                    "bad config: modality '{}' is relative_to '{r}', which is not a position (x y z first)",
                    m.name
                );
            }
        }
        ensure!(self.d_model > 0, "bad config: d_model must be positive");
        ensure!(self.n_layers > 0, "bad config: n_layers must be positive");
        ensure!(self.n_heads > 0, "bad config: n_heads must be positive");
        ensure!(
            self.d_model.is_multiple_of(self.n_heads),
            "bad config: d_model {} is not divisible by n_heads {}",
            self.d_model,
            self.n_heads
        );
        let hidden = self.mlp_ratio * self.d_model as f64;
        ensure!(
            self.mlp_ratio > 0.0 && hidden.fract() == 0.0,
            "bad config: mlp_ratio {} times d_model {} is not a positive whole number",
            self.mlp_ratio,
            self.d_model
        );
        ensure!(
            self.level_embed_dim > 0 && self.level_embed_dim.is_multiple_of(2),
            "bad config: level_embed_dim must be even and positive, got {}",
            self.level_embed_dim
        );
        ensure!(self.max_len > 0, "bad config: max_len must be positive");
        ensure!(
            self.levels >= 2,
            "bad config: levels (K) must be at least 2"
        );
        ensure!(
            self.levels <= MAX_LEVELS,
            "bad config: levels (K = {}) exceeds {MAX_LEVELS}",
            self.levels
        );
        // Sizes are checked before anything is allocated for them: a typo
        // such as `"d_model": 1000000` is refused, not an abort. The count
        // is a float so that no product can overflow.
        let (d, h) = (self.d_model as f64, self.mlp_ratio * self.d_model as f64);
        let d_in = (self.feature_dim() + self.n_modalities() * self.level_embed_dim) as f64;
        let params = d * (d_in + d + self.max_len as f64)
            + self.n_layers as f64 * (4.0 * d * d + 2.0 * d * h)
            + self.feature_dim() as f64 * d
            + self.levels as f64 * self.level_embed_dim as f64;
        if params > MAX_PARAMS as f64 {
            bail!(
                "bad config: about {params:.3e} parameters, more than the {MAX_PARAMS} forcing allocates"
            );
        }
        Fusion::resolve(self)?;
        Ok(())
    }

    pub fn prediction(&self) -> Prediction {
        self.prediction.unwrap_or_default()
    }

    /// M, the number of modalities.
    pub fn n_modalities(&self) -> usize {
        self.modalities.len()
    }

    /// D = Σ d_m, features per timestep.
    pub fn feature_dim(&self) -> usize {
        self.modalities.iter().map(|m| m.dim).sum()
    }

    /// D_in = Σ (d_m + E), the fused token width; with a `fusion` block the
    /// senses' share is replaced (SPEC §9). A malformed block, which
    /// `validate` refuses, counts as none.
    pub fn token_dim(&self) -> usize {
        match Fusion::resolve(self) {
            Ok(Some(f)) => f.token_dim(self),
            _ => self.feature_dim() + self.n_modalities() * self.level_embed_dim,
        }
    }

    pub fn d_head(&self) -> usize {
        self.d_model / self.n_heads
    }

    pub fn mlp_hidden(&self) -> usize {
        (self.mlp_ratio * self.d_model as f64) as usize
    }

    /// Feature range `offset_m .. offset_m + d_m` of modality `m`.
    pub fn span(&self, m: usize) -> Range<usize> {
        let start: usize = self.modalities[..m].iter().map(|m| m.dim).sum();
        start..start + self.modalities[m].dim
    }

    pub fn spans(&self) -> Vec<Range<usize>> {
        (0..self.n_modalities()).map(|m| self.span(m)).collect()
    }

    pub fn modality_index(&self, name: &str) -> Result<usize> {
        match self.modalities.iter().position(|m| m.name == name) {
            Some(i) => Ok(i),
            None => {
                let names: Vec<&str> = self.modalities.iter().map(|m| m.name.as_str()).collect();
                bail!(
                    "unknown modality '{name}' (the model has {})",
                    names.join(", ")
                )
            }
        }
    }
}
