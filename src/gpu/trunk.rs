//! One transformer trunk on the device (SPEC §3 steps 3–5): the embedding,
//! the pre-norm blocks and the head, as `matmul` / `layernorm` /
//! `attention` dispatches over activation buffers made once per shape. A
//! denoiser records one trunk; an FDP model records two, block by block
//! (`net.rs`).

use super::kernels::{ATTENTION, LAYERNORM};
use super::params::{AttentionParams, LayerNormParams};
use super::{epilogue as ep, fold, Cols, Dispatch, Gpu, ParamBlock};
use crate::config::Config;
use crate::error::Result;
use crate::model::{BlockSlots, Linear, Norm};

/// Where one trunk's tensors live in its weight buffer.
pub(crate) struct Trunk<'a> {
    pub weights: &'a wgpu::Buffer,
    /// The trunk's widths (d_model, n_heads, mlp_ratio).
    pub cfg: &'a Config,
    pub embed_fc1: Linear,
    pub embed_fc2: Linear,
    /// `embed.pos`, `[max_len, d]`.
    pub pos: usize,
    pub blocks: &'a [BlockSlots],
}

/// A trunk's activations for one (batch, steps) shape. `h` is the residual
/// stream, which the blocks update in place.
pub(crate) struct Acts {
    batch: usize,
    steps: usize,
    pub h: wgpu::Buffer,
    pub hn: wgpu::Buffer,
    qkv: wgpu::Buffer,
    att: wgpu::Buffer,
    mlp: wgpu::Buffer,
    attention: ParamBlock<AttentionParams>,
}

impl Trunk<'_> {
    pub fn acts(&self, g: &Gpu, batch: usize, steps: usize) -> Result<Acts> {
        let c = self.cfg;
        let (rows, d, hidden) = (batch * steps, c.d_model, c.mlp_hidden());
        g.check_size(
            &format!("a batch of {batch} windows"),
            (rows * (3 * d).max(hidden) * 4) as u64,
        )?;
        let attention = g.params(&AttentionParams::new(batch, steps, d, c.n_heads));
        Ok(Acts {
            batch,
            steps,
            h: g.scratch("h", rows * d),
            hn: g.scratch("hn", rows * d),
            qkv: g.scratch("qkv", rows * 3 * d),
            att: g.scratch("att", rows * d),
            mlp: g.scratch("mlp", rows * hidden.max(d)),
            attention,
        })
    }

    /// `dst (+)= act(src Wᵀ + b)` over whole rows.
    pub fn linear(
        &self,
        g: &Gpu,
        a: &Acts,
        lin: Linear,
        flags: u32,
        src: &wgpu::Buffer,
        dst: &wgpu::Buffer,
    ) -> Dispatch {
        g.matmul(
            self.weights,
            lin,
            flags,
            a.batch * a.steps,
            (self.pos, a.steps),
            (src, Cols::dense(lin.inp)),
            (dst, Cols::dense(lin.out)),
        )
    }

    fn norm(&self, g: &Gpu, a: &Acts, n: Norm, src: &wgpu::Buffer) -> Dispatch {
        let rows = a.batch * a.steps;
        let p = g.params(&LayerNormParams::new(rows, n));
        g.dispatch(LAYERNORM, &p, &[self.weights, src, &a.hn], fold(rows))
    }

    /// `h_t = fc2(gelu(fc1(u_t))) + pos[t]`.
    pub fn embed(&self, g: &Gpu, a: &Acts, u: &wgpu::Buffer) -> [Dispatch; 2] {
        [
            self.linear(g, a, self.embed_fc1, ep::BIAS | ep::GELU, u, &a.mlp),
            self.linear(g, a, self.embed_fc2, ep::BIAS | ep::POS, &a.mlp, &a.h),
        ]
    }

    /// Block `i` on the stream: `h += proj(attn(norm1(h)))`, then
    /// `h += fc2(gelu(fc1(norm2(h))))`.
    pub fn block(&self, g: &Gpu, a: &Acts, i: usize) -> [Dispatch; 7] {
        let blk = self.blocks[i];
        [
            self.norm(g, a, blk.norm1, &a.h),
            self.linear(g, a, blk.qkv, ep::BIAS, &a.hn, &a.qkv),
            g.dispatch(
                ATTENTION,
                &a.attention,
                &[&a.qkv, &a.att],
                fold(a.batch * self.cfg.n_heads),
            ),
            self.linear(g, a, blk.proj, ep::BIAS | ep::RESIDUAL, &a.att, &a.h),
            self.norm(g, a, blk.norm2, &a.h),
            self.linear(g, a, blk.fc1, ep::BIAS | ep::GELU, &a.hn, &a.mlp),
            self.linear(g, a, blk.fc2, ep::BIAS | ep::RESIDUAL, &a.mlp, &a.h),
        ]
    }

    /// `o_t = out(norm(h_t))` into `out`.
    pub fn head(
        &self,
        g: &Gpu,
        a: &Acts,
        norm: Norm,
        lin: Linear,
        out: &wgpu::Buffer,
    ) -> [Dispatch; 2] {
        [
            self.norm(g, a, norm, &a.h),
            self.linear(g, a, lin, ep::BIAS, &a.hn, out),
        ]
    }
}

/// Dispatches of a trunk's embedding, of one block, and of the head.
pub(crate) const EMBED: usize = 2;
pub(crate) const BLOCK: usize = 7;
pub(crate) const HEAD: usize = 2;
