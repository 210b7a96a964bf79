//! One transformer trunk on the CPU (SPEC §3 steps 3–5): the embedding
//! `h = fc2(gelu(fc1(u))) + pos`, the pre-norm blocks and, apart from them,
//! the head. The denoiser runs one trunk; an FDP model runs two, block by
//! block, the base frozen (SPEC §8). A trunk has an inference forward on
//! weights packed once at load (`infer`), a training forward that keeps every
//! activation (`train`) and its backward (`back`), in which a frozen trunk
//! passes gradients to its inputs and forms no parameter gradient.

mod back;
mod infer;
mod train;

pub use back::Back;
pub use infer::{Infer, InferActs, PackedWeights};
pub use train::{BlockActs, HeadActs, TrainActs};

use super::grad::AttnShape;
use crate::config::Config;
use crate::model::{BlockSlots, Layout, Linear, Norm};

/// Where one trunk's tensors live in its parameter buffer, and its widths.
#[derive(Clone, Copy)]
pub struct Trunk<'a> {
    /// The trunk's widths (d_model, n_heads, mlp_ratio, max_len).
    pub cfg: &'a Config,
    pub p: &'a [f32],
    pub embed_fc1: Linear,
    pub embed_fc2: Linear,
    /// `embed.pos`, `[max_len, d]`.
    pub pos: usize,
    pub blocks: &'a [BlockSlots],
}

impl<'a> Trunk<'a> {
    /// The trunk of a denoiser laid out by `layout`.
    pub fn of(cfg: &'a Config, p: &'a [f32], layout: &'a Layout) -> Trunk<'a> {
        Trunk {
            cfg,
            p,
            embed_fc1: layout.embed_fc1,
            embed_fc2: layout.embed_fc2,
            pos: layout.pos,
            blocks: &layout.blocks,
        }
    }

    /// `embed.pos` for the first `steps` positions, `[steps, d]`.
    fn pos(&self, steps: usize) -> &'a [f32] {
        let d = self.cfg.d_model;
        &self.p[self.pos..self.pos + steps * d]
    }
}

/// The head `o = out(norm(h))` (SPEC §3 step 5).
#[derive(Clone, Copy)]
pub struct Head {
    pub norm: Norm,
    pub out: Linear,
}

impl Head {
    pub fn of(layout: &Layout) -> Head {
        Head {
            norm: layout.head_norm,
            out: layout.head_out,
        }
    }
}

/// The named dims of a trunk's activations: `rows = batch · steps` rows of
/// `d` (the stream), `3d` (q, k, v), `hidden` (the MLP) or `token` (the
/// assembled input) values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub batch: usize,
    pub steps: usize,
    pub d: usize,
    pub heads: usize,
    pub hidden: usize,
    pub token: usize,
}

impl Dims {
    pub fn new(c: &Config, batch: usize, steps: usize) -> Dims {
        Dims {
            batch,
            steps,
            d: c.d_model,
            heads: c.n_heads,
            hidden: c.mlp_hidden(),
            token: c.token_dim(),
        }
    }

    pub fn rows(&self) -> usize {
        self.batch * self.steps
    }

    pub fn attn(&self) -> AttnShape {
        AttnShape {
            batch: self.batch,
            steps: self.steps,
            d: self.d,
            heads: self.heads,
        }
    }
}

/// `n` zeros, for the buffers below.
fn zeros(n: usize) -> Vec<f32> {
    vec![0.0; n]
}
