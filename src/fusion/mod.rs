//! Multisensory fusion (SPEC §9; §2 of "Multimodal Representation Learning
//! for Multisensory Video Simulation"): with a `fusion` block in the
//! config, the senses of the actor are not fed to the token raw. Each sense
//! goes through its expert encoder and projection, is anchored channel-wise
//! to the clean context of the anchor modality (eq. 1), the senses present
//! at a step are fused channel-wise (eq. 2) and the result is set against the
//! previous context by the relaxed hyperplane interaction (eq. 4). The token
//! then carries `[y'_t, emb(L_t^senses)]` in the senses' place.
//!
//! `docs/fusion.md` has the math, the config keys and the ablation switches.
//!
//! The block is typed in `config`, its tensors are placed by `model`, its
//! CPU forward and backward are `cpu::fusion` (re-exported here); this
//! module keeps what training and planning do with it.

pub use crate::config::{Fuse, Fusion, FusionConfig, Interaction};
pub use crate::cpu::fusion::{backward, forward, ops, Cache};
pub use crate::model::FusionSlots;

use crate::error::Result;
use crate::level::Blocks;
use crate::model::Layout;
use crate::rng::Rng;

/// Training: drops each sense of each window with probability `drop`
/// (level K at every step, so it is fed as a discard) and makes the others
/// clean conditions (level 0), the two ways the sampler feeds a sense.
/// Randomness: one uniform per (window, sense), windows in order, senses in
/// `senses` order.
pub fn drop_senses(rng: &mut Rng, fusion: &Fusion, k: usize, steps: usize, levels: &mut [u32]) {
    let mc = fusion.is_sense.len();
    for win in levels.chunks_exact_mut(steps * mc) {
        for &m in &fusion.senses {
            let lv = if rng.uniform() < fusion.spec.drop {
                k as u32
            } else {
                0
            };
            for row in win.chunks_exact_mut(mc) {
                row[m] = lv;
            }
        }
    }
}

/// `level::check_fused_senses` for the fusion of a model's layout.
pub fn check_blocks(layout: &Layout, cfg: &crate::config::Config, blocks: &Blocks) -> Result<()> {
    crate::level::check_fused_senses(layout.fusion.as_ref().map(|s| &s.fusion), cfg, blocks)
}
