//! The trunk's inference forward: every linear on weights packed once at
//! load (`ops::linear`), the element-wise kernels of `cpu::simd`, and
//! activations that are overwritten block after block.

use super::{zeros, Dims, Head, Trunk};
use crate::cpu::{gemm::Packed, grad, ops, simd, team::Team};
use crate::model::Linear;
use std::collections::HashMap;

/// Every linear's weight packed for this CPU's kernels, keyed by weight
/// offset (`ops::packed_weights`).
pub type PackedWeights = HashMap<usize, Packed>;

/// One trunk's activations for one (batch, steps) shape, reused by every
/// block and every call with that shape.
pub struct InferActs {
    pub dims: Dims,
    /// The residual stream `[rows, d]`, which the blocks update in place.
    pub h: Vec<f32>,
    /// A LayerNorm's output `[rows, d]`.
    pub hn: Vec<f32>,
    /// `[rows, 3d]`: q, k and v.
    qkv: Vec<f32>,
    /// `[rows, d]`: the attention output.
    att: Vec<f32>,
    /// `[rows, max(hidden, d)]`: the MLP's and the embedding's hidden rows.
    mlp: Vec<f32>,
    /// `[batch, heads, steps, steps]`: the attention probabilities.
    probs: Vec<f32>,
}

impl InferActs {
    pub fn new(dims: Dims) -> InferActs {
        let Dims { d, hidden, .. } = dims;
        let rows = dims.rows();
        InferActs {
            dims,
            h: zeros(rows * d),
            hn: zeros(rows * d),
            qkv: zeros(rows * 3 * d),
            att: zeros(rows * d),
            mlp: zeros(rows * hidden.max(d)),
            probs: zeros(dims.attn().probs_len()),
        }
    }
}

/// A trunk ready for inference: its packed weights and the team that
/// shares the short products of small batches (none inside a split batch,
/// whose parts run side by side).
pub struct Infer<'a> {
    pub trunk: Trunk<'a>,
    pub w: &'a PackedWeights,
    pub team: Option<&'a Team>,
}

impl Infer<'_> {
    /// `y (+)= x Wᵀ + b` over `rows` rows, added to `y` with `residual`.
    pub fn linear(&self, lin: Linear, x: &[f32], y: &mut [f32], rows: usize, residual: bool) {
        let p = self.trunk.p;
        ops::linear(p, &self.w[&lin.w], lin, x, y, rows, residual, self.team);
    }

    /// `h_t = fc2(gelu(fc1(u_t))) + pos[t]` from the tokens `u: [rows, token]`.
    pub fn embed(&self, u: &[f32], a: &mut InferActs) {
        let t = &self.trunk;
        let Dims { steps, d, .. } = a.dims;
        let rows = a.dims.rows();
        let e1 = &mut a.mlp[..rows * d];
        self.linear(t.embed_fc1, u, e1, rows, false);
        ops::gelu(e1);
        self.linear(t.embed_fc2, e1, &mut a.h, rows, false);
        let pos = t.pos(steps);
        for seq in a.h.chunks_exact_mut(steps * d) {
            simd::add_assign(seq, pos);
        }
    }

    /// Block `i` on the stream `a.h` in place:
    /// `h += proj(attn(norm1(h)))`, then `h += fc2(gelu(fc1(norm2(h))))`.
    pub fn block(&self, i: usize, a: &mut InferActs) {
        let (p, blk) = (self.trunk.p, self.trunk.blocks[i]);
        let hidden = a.dims.hidden;
        let rows = a.dims.rows();
        ops::layer_norm(p, blk.norm1, &a.h, &mut a.hn);
        self.linear(blk.qkv, &a.hn, &mut a.qkv, rows, false);
        grad::attention_forward(&a.qkv, &mut a.att, &mut a.probs, a.dims.attn());
        self.linear(blk.proj, &a.att, &mut a.h, rows, true);
        ops::layer_norm(p, blk.norm2, &a.h, &mut a.hn);
        let m1 = &mut a.mlp[..rows * hidden];
        self.linear(blk.fc1, &a.hn, m1, rows, false);
        ops::gelu(m1);
        self.linear(blk.fc2, m1, &mut a.h, rows, true);
    }

    /// The embedding and every block.
    pub fn forward(&self, u: &[f32], a: &mut InferActs) {
        self.embed(u, a);
        for i in 0..self.trunk.blocks.len() {
            self.block(i, a);
        }
    }

    /// The head on the stream `a.h`: `out = head.out(head.norm(h))`, with
    /// this trunk's parameters and packed weights.
    pub fn head(&self, head: Head, a: &mut InferActs, out: &mut [f32]) {
        let rows = a.dims.rows();
        ops::layer_norm(self.trunk.p, head.norm, &a.h, &mut a.hn);
        self.linear(head.out, &a.hn, out, rows, false);
    }
}
