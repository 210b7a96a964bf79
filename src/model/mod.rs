//! The MDF denoiser (SPEC §3): a config, its flat parameters, the per-modality
//! normalisation statistics and the schedule it was trained with.

pub mod base_view;
mod fusion_slots;
pub(crate) mod init;
pub mod layout;

pub use fusion_slots::FusionSlots;
pub use layout::{BlockSlots, Layout, Linear, Norm, TensorSlot};

use crate::config::Config;
use crate::error::Result;
use crate::schedule::Schedule;

/// Per-feature normalisation, `(raw − mean) / std`, modality spans
/// concatenated in config order (`stats.{modality}.mean/std` in a file).
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Stats {
    pub fn identity(d: usize) -> Stats {
        Stats {
            mean: vec![0.0; d],
            std: vec![1.0; d],
        }
    }

    /// Raw units to model units, in place over `[.., D]` rows.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.mean.len();
        for row in x.chunks_exact_mut(d) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
    }

    /// Model units to raw units, in place over `[.., D]` rows.
    pub fn denormalize(&self, x: &mut [f32]) {
        let d = self.mean.len();
        for row in x.chunks_exact_mut(d) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = *v * s + m;
            }
        }
    }
}

#[derive(Clone, Debug)]
pub struct Denoiser {
    pub config: Config,
    pub layout: Layout,
    pub params: Vec<f32>,
    pub stats: Stats,
    pub schedule: Schedule,
}

impl Denoiser {
    /// Assembles a model from validated parts.
    pub fn from_parts(config: Config, params: Vec<f32>, stats: Stats) -> Result<Denoiser> {
        config.validate()?;
        let layout = Layout::denoiser(&config);
        crate::ensure!(
            params.len() == layout.len,
            "parameter buffer has {} values, the config needs {}",
            params.len(),
            layout.len
        );
        let schedule = Schedule::cosine(config.levels);
        Ok(Denoiser {
            config,
            layout,
            params,
            stats,
            schedule,
        })
    }

    /// Random weights, as a freshly built PyTorch twin would have them
    /// (`init`), statistics mean 0 and std 1.
    pub fn init(config: Config, seed: u64) -> Result<Denoiser> {
        config.validate()?;
        let layout = Layout::denoiser(&config);
        let params = init::init_params(
            &init::Roles {
                tensors: &layout.tensors,
                len: layout.len,
                linears: &layout.linears(),
                norms: &layout.norms(),
                pos: layout.pos,
            },
            seed,
        );
        let stats = Stats::identity(config.feature_dim());
        Denoiser::from_parts(config, params, stats)
    }

    pub fn param_count(&self) -> usize {
        self.layout.len
    }

    pub fn tensor(&self, slot: &TensorSlot) -> &[f32] {
        &self.params[slot.range()]
    }
}
