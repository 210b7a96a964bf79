//! Where every parameter of the residual trunk lives in its flat f32 buffer:
//! the embedding and blocks of a denoiser of width `d_r` (SPEC §3 names under
//! `residual.`), no head, then the zero linears `residual.zero.{i}: d_r → d`
//! that feed block `i`'s output into the base stream (SPEC §8).

use crate::config::Config;
use crate::model::layout::Builder;
use crate::model::{BlockSlots, Linear, Norm, TensorSlot};

#[derive(Clone, Debug, PartialEq)]
pub struct ResidualLayout {
    pub embed_fc1: Linear,
    pub embed_fc2: Linear,
    /// `residual.embed.pos`, `[max_len, d_r]`.
    pub pos: usize,
    pub blocks: Vec<BlockSlots>,
    /// `Z_i`, one per block, `[d, d_r]` weights.
    pub zero: Vec<Linear>,
    /// Every tensor in file order.
    pub tensors: Vec<TensorSlot>,
    pub len: usize,
}

impl ResidualLayout {
    /// `residual` is the trunk's own config (the base's with the residual
    /// widths, see `Fdp::residual_config`); `d` is the base's `d_model`.
    pub fn new(residual: &Config, d: usize) -> ResidualLayout {
        let dr = residual.d_model;
        let mut b = Builder::new();
        let embed_fc1 = b.linear("residual.embed.fc1", dr, residual.token_dim());
        let embed_fc2 = b.linear("residual.embed.fc2", dr, dr);
        let pos = b.push("residual.embed.pos".into(), vec![residual.max_len, dr]);
        let blocks = (0..residual.n_layers)
            .map(|i| b.block(&format!("residual.blocks.{i}"), dr, residual.mlp_hidden()))
            .collect();
        let zero = (0..residual.n_layers)
            .map(|i| b.linear(&format!("residual.zero.{i}"), d, dr))
            .collect();
        ResidualLayout {
            embed_fc1,
            embed_fc2,
            pos,
            blocks,
            zero,
            tensors: b.tensors,
            len: b.len,
        }
    }

    /// The trunk's linears (embedding and blocks), without the `Z_i`.
    pub fn trunk_linears(&self) -> Vec<Linear> {
        let mut out = vec![self.embed_fc1, self.embed_fc2];
        for blk in &self.blocks {
            out.extend([blk.qkv, blk.proj, blk.fc1, blk.fc2]);
        }
        out
    }

    /// Every linear, `Z_i` included.
    pub fn linears(&self) -> Vec<Linear> {
        let mut out = self.trunk_linears();
        out.extend(&self.zero);
        out
    }

    pub fn norms(&self) -> Vec<Norm> {
        self.blocks
            .iter()
            .flat_map(|b| [b.norm1, b.norm2])
            .collect()
    }
}
