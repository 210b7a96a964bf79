//! Factorized Diffusion Policies (SPEC §8; Patil et al., "Factorizing
//! Diffusion Policies for Observation Modality Prioritization"): a frozen
//! base denoiser that sees only the prioritised modalities, and a residual trunk over all
//! modalities that corrects the base block by block through zero-initialised
//! linears `Z_i`. At initialisation the composed model is the base.
//!
//! - `layout`: the residual's flat parameter layout;
//! - `format`: the `fdp/1` file, and `load_any` for either model format;
//! - `cpu`: the composed forward (`CpuFdp`: `Forward` + `Engine`);
//! - `train`: the composed training forward/backward;
//! - `trainer`: `FdpTrainer`, the residual's run of the shared training loop;
//! - `baselines`: score composition (PoCo) and modality-level guidance.

pub mod baselines;
pub mod cpu;
pub mod format;
pub mod layout;
pub mod train;
pub mod trainer;

pub use crate::model::base_view::{apply_base_view, base_view, hidden_mask};
pub use baselines::{BaseView, ModalityGuidance, ScoreComposition};
pub use cpu::CpuFdp;
pub use format::{load_any, AnyModel};
pub use layout::ResidualLayout;
pub use trainer::FdpTrainer;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::Denoiser;
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};

/// The config key that holds `FdpConfig` inside an `fdp/1` file's config.
pub use crate::config::FDP_KEY as CONFIG_KEY;

/// The residual trunk's own widths; it shares the base's `n_layers`,
/// `level_embed_dim` and `max_len`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResidualConfig {
    pub d_model: usize,
    pub n_heads: usize,
    #[serde(serialize_with = "crate::config::whole_as_integer")]
    pub mlp_ratio: f64,
}

/// `"fdp": {"hidden": [...], "residual": {...}}` of SPEC §8.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FdpConfig {
    /// The de-prioritised modalities, which the base never sees.
    pub hidden: Vec<String>,
    pub residual: ResidualConfig,
}

/// A composed model: the frozen base, the residual trunk and the `Z_i`.
#[derive(Clone, Debug)]
pub struct Fdp {
    pub base: Denoiser,
    pub fdp: FdpConfig,
    /// Per modality of the base config: hidden from the base or not.
    pub hidden: Vec<bool>,
    /// The residual trunk as a denoiser config: the base's with the
    /// residual's `d_model`, `n_heads` and `mlp_ratio`.
    pub residual_config: Config,
    pub layout: ResidualLayout,
    pub params: Vec<f32>,
}

impl Fdp {
    /// Assembles a model from validated parts (`params` in `layout` order).
    pub fn from_parts(base: Denoiser, fdp: FdpConfig, params: Vec<f32>) -> Result<Fdp> {
        let (hidden, residual_config, layout) = Self::check(&base.config, &fdp)?;
        ensure!(
            params.len() == layout.len,
            "residual parameter buffer has {} values, the config needs {}",
            params.len(),
            layout.len
        );
        Ok(Fdp {
            base,
            fdp,
            hidden,
            residual_config,
            layout,
            params,
        })
    }

    /// Validates `fdp` against the base config: the hidden mask, the
    /// residual's config and its layout. A fused base (SPEC §9) is refused:
    /// the composed forward feeds both trunks the plain token of SPEC §3.
    pub(crate) fn check(
        base: &Config,
        fdp: &FdpConfig,
    ) -> Result<(Vec<bool>, Config, ResidualLayout)> {
        ensure!(
            base.fusion.is_none(),
            "bad config: fdp: a base with a fusion block is not supported"
        );
        let hidden = hidden_mask(base, &fdp.hidden)
            .map_err(|e| Error::Msg(format!("bad config: fdp.hidden: {e}")))?;
        let r = &fdp.residual;
        let cfg = Config {
            d_model: r.d_model,
            n_heads: r.n_heads,
            mlp_ratio: r.mlp_ratio,
            extra: Default::default(),
            ..base.clone()
        };
        if let Err(e) = cfg.validate() {
            bail!("fdp.residual: {e}");
        }
        let layout = ResidualLayout::new(&cfg, base.d_model);
        Ok((hidden, cfg, layout))
    }

    /// A fresh residual over `base` hiding `hidden`: the trunk initialised as
    /// `Denoiser::init` does (nn.Linear's uniform ±1/sqrt(fan_in), LayerNorm
    /// 1 and 0, positions N(0, 0.02²), drawn tensor by tensor in file order
    /// from `seed`) and every `Z_i` zero, so the composed model is the base.
    pub fn init(
        base: Denoiser,
        hidden: &[String],
        residual: ResidualConfig,
        seed: u64,
    ) -> Result<Fdp> {
        let fdp = FdpConfig {
            hidden: hidden.to_vec(),
            residual,
        };
        let (_, _, layout) = Self::check(&base.config, &fdp)?;
        // The Z_i are left out of the linears, so they stay zero.
        let params = crate::model::init::init_params(
            &crate::model::init::Roles {
                tensors: &layout.tensors,
                len: layout.len,
                linears: &layout.trunk_linears(),
                norms: &layout.norms(),
                pos: layout.pos,
            },
            seed,
        );
        Fdp::from_parts(base, fdp, params)
    }

    /// The residual trunk (embedding and blocks, the `Z_i` apart) over the
    /// residual parameters.
    pub fn residual_trunk(&self) -> crate::cpu::trunk::Trunk<'_> {
        let l = &self.layout;
        crate::cpu::trunk::Trunk {
            cfg: &self.residual_config,
            p: &self.params,
            embed_fc1: l.embed_fc1,
            embed_fc2: l.embed_fc2,
            pos: l.pos,
            blocks: &l.blocks,
        }
    }

    /// The `fdp/1` config: the base's plus the `fdp` key.
    pub fn config(&self) -> Config {
        let mut cfg = self.base.config.clone();
        cfg.extra.insert(
            CONFIG_KEY.to_string(),
            serde_json::to_value(&self.fdp).expect("fdp config serialises"),
        );
        cfg
    }

    /// Residual parameters (trunk and `Z_i`).
    pub fn residual_param_count(&self) -> usize {
        self.layout.len
    }
}
