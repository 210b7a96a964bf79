//! The trunk's training forward, which keeps every activation its backward
//! reads, on the training ops of `cpu::grad` (faer products on the weights
//! as they are, since they change every step).

use super::{zeros, Dims, Head, Trunk};
use crate::cpu::grad as ops;
use crate::cpu::simd::add_assign;

/// Saved activations of one block, `[rows, ·]` each.
pub struct BlockActs {
    /// LayerNorm 1's output `[rows, d]` and its row statistics `[rows]`.
    pub hn1: Vec<f32>,
    pub mean1: Vec<f32>,
    pub rstd1: Vec<f32>,
    /// `[rows, 3d]`.
    pub qkv: Vec<f32>,
    /// Attention probabilities `[batch, heads, steps, steps]`.
    pub probs: Vec<f32>,
    /// `[rows, d]`.
    pub att: Vec<f32>,
    /// The residual stream after the attention half, `[rows, d]`.
    pub h_mid: Vec<f32>,
    pub hn2: Vec<f32>,
    pub mean2: Vec<f32>,
    pub rstd2: Vec<f32>,
    /// MLP pre-activation and GELU output, `[rows, hidden]`.
    pub m_pre: Vec<f32>,
    pub m_act: Vec<f32>,
    /// The residual stream after the block, `[rows, d]` (for the FDP's
    /// base, `Z_i(r_{i+1})` included).
    pub h_out: Vec<f32>,
}

impl BlockActs {
    fn new(dims: Dims) -> BlockActs {
        let (rows, d, hid) = (dims.rows(), dims.d, dims.hidden);
        BlockActs {
            hn1: zeros(rows * d),
            mean1: zeros(rows),
            rstd1: zeros(rows),
            qkv: zeros(rows * 3 * d),
            probs: zeros(dims.attn().probs_len()),
            att: zeros(rows * d),
            h_mid: zeros(rows * d),
            hn2: zeros(rows * d),
            mean2: zeros(rows),
            rstd2: zeros(rows),
            m_pre: zeros(rows * hid),
            m_act: zeros(rows * hid),
            h_out: zeros(rows * d),
        }
    }
}

/// Saved activations of one trunk (tokens, embedding and blocks).
pub struct TrainActs {
    pub dims: Dims,
    /// The tokens `[rows, token]`, the caller's to fill.
    pub u: Vec<f32>,
    /// The embedding's pre-activation and GELU output, `[rows, d]`.
    pub e_pre: Vec<f32>,
    pub e_act: Vec<f32>,
    /// The stream after the embedding (input of block 0), `[rows, d]`.
    pub h0: Vec<f32>,
    pub blocks: Vec<BlockActs>,
}

impl TrainActs {
    /// The buffers of a trunk of `layers` blocks.
    pub fn new(dims: Dims, layers: usize) -> TrainActs {
        let rows = dims.rows();
        TrainActs {
            dims,
            u: zeros(rows * dims.token),
            e_pre: zeros(rows * dims.d),
            e_act: zeros(rows * dims.d),
            h0: zeros(rows * dims.d),
            blocks: (0..layers).map(|_| BlockActs::new(dims)).collect(),
        }
    }

    /// The stream into block `i`.
    pub fn h_in(&self, i: usize) -> &[f32] {
        match i {
            0 => &self.h0,
            _ => &self.blocks[i - 1].h_out,
        }
    }

    /// The stream after the last block.
    pub fn h_out(&self) -> &[f32] {
        self.blocks.last().map_or(&self.h0, |b| &b.h_out)
    }
}

/// The head's saved state: the normalised rows `[rows, d]` and their
/// statistics `[rows]`.
pub struct HeadActs {
    pub hn: Vec<f32>,
    pub mean: Vec<f32>,
    pub rstd: Vec<f32>,
}

impl HeadActs {
    pub fn new(dims: Dims) -> HeadActs {
        let rows = dims.rows();
        HeadActs {
            hn: zeros(rows * dims.d),
            mean: zeros(rows),
            rstd: zeros(rows),
        }
    }
}

impl Trunk<'_> {
    /// `h0 = fc2(gelu(fc1(u))) + pos` from the tokens in `a.u`.
    pub fn embed_forward(&self, a: &mut TrainActs) {
        let (p, rows, steps, d) = (self.p, a.dims.rows(), a.dims.steps, a.dims.d);
        ops::linear_forward(p, self.embed_fc1, &a.u, &mut a.e_pre, rows);
        ops::gelu_forward(&a.e_pre, &mut a.e_act);
        ops::linear_forward(p, self.embed_fc2, &a.e_act, &mut a.h0, rows);
        ops::pos_forward(self.pos(steps), &mut a.h0, steps, d);
    }

    /// Block `i` from the stream into it, keeping its activations.
    pub fn block_forward(&self, i: usize, a: &mut TrainActs) {
        let (p, blk, s) = (self.p, self.blocks[i], a.dims.attn());
        let rows = a.dims.rows();
        let (before, rest) = a.blocks.split_at_mut(i);
        let h_in: &[f32] = if i == 0 { &a.h0 } else { &before[i - 1].h_out };
        let b = &mut rest[0];
        ops::layer_norm_forward(p, blk.norm1, h_in, &mut b.hn1, &mut b.mean1, &mut b.rstd1);
        ops::linear_forward(p, blk.qkv, &b.hn1, &mut b.qkv, rows);
        ops::attention_forward(&b.qkv, &mut b.att, &mut b.probs, s);
        // h_mid = h_in + proj(att): the linear writes proj(att), then the
        // residual is added.
        ops::linear_forward(p, blk.proj, &b.att, &mut b.h_mid, rows);
        add_assign(&mut b.h_mid, h_in);
        ops::layer_norm_forward(
            p,
            blk.norm2,
            &b.h_mid,
            &mut b.hn2,
            &mut b.mean2,
            &mut b.rstd2,
        );
        ops::linear_forward(p, blk.fc1, &b.hn2, &mut b.m_pre, rows);
        ops::gelu_forward(&b.m_pre, &mut b.m_act);
        ops::linear_forward(p, blk.fc2, &b.m_act, &mut b.h_out, rows);
        add_assign(&mut b.h_out, &b.h_mid);
    }

    /// The embedding and every block.
    pub fn forward(&self, a: &mut TrainActs) {
        self.embed_forward(a);
        for i in 0..self.blocks.len() {
            self.block_forward(i, a);
        }
    }
}

impl Head {
    /// `out = self.out(self.norm(h))` with the parameters `p`, keeping `a`.
    pub fn forward(&self, p: &[f32], h: &[f32], a: &mut HeadActs, out: &mut [f32]) {
        let rows = a.mean.len();
        let (hn, mean, rstd) = (&mut a.hn, &mut a.mean, &mut a.rstd);
        ops::head_forward(p, self.norm, self.out, h, hn, mean, rstd, out, rows);
    }
}
