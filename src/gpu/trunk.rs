//! One transformer trunk on the device (SPEC §3 steps 2–5): the embedding,
//! the pre-norm blocks and the head, as `matmul.wgsl` dispatches over
//! activation buffers made once per shape. Each LayerNorm is the prologue
//! of the product that reads it, the token assembly is the embedding fc1's,
//! and the attention shares its dispatch with qkv, so a block is four
//! dispatches (docs/gpu.md). A denoiser records one trunk; an FDP model
//! records two, block by block (`net.rs`).

use super::kernels::{ATTENTION, DDIM, EMBED as EMBED_KERNEL};
use super::net::Io;
use super::params::MatmulParams;
use super::{flags as fl, fold, matmul_groups, Cols, Dispatch, Gpu, ParamBlock};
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
/// stream, which the blocks update in place; `qkv` holds a block's
/// `[q | k | v]` rows, the attention output over q.
pub(crate) struct Acts {
    batch: usize,
    steps: usize,
    pub h: wgpu::Buffer,
    qkv: wgpu::Buffer,
    mlp: wgpu::Buffer,
}

impl Acts {
    fn rows(&self) -> usize {
        self.batch * self.steps
    }
}

/// Where the embedding's fc1 gathers its tokens from (SPEC §3 steps 1–2):
/// the plan's window, blocks and level embeddings under a column map.
pub(crate) struct Tokens<'a> {
    pub io: &'a Io<'a>,
    /// The config the column map was made for (an FDP's base).
    pub cfg: &'a Config,
    pub colmap: &'a wgpu::Buffer,
    /// `[B·T, D_in]` holding the columns another kernel writes (a fused
    /// model's senses, `fusion.wgsl`); any buffer when the map has none.
    pub written: &'a wgpu::Buffer,
}

impl Tokens<'_> {
    /// `y (+)= act(u Wᵀ + b)` (`embed`) with the product of `p` (inp = D_in,
    /// x and y whole rows), gathering the tokens `u` as it stages them.
    pub fn product(
        &self,
        g: &Gpu,
        weights: &wgpu::Buffer,
        p: &MatmulParams,
        y: &wgpu::Buffer,
    ) -> Dispatch {
        let io = self.io;
        g.dispatch(
            EMBED_KERNEL,
            &g.params(&p.tokens(self.cfg)),
            &[
                weights,
                self.written,
                y,
                io.step_table,
                io.codes,
                io.cond,
                self.colmap,
                io.table,
                io.x,
            ],
            matmul_groups(p.rows as usize, p.outd as usize),
        )
    }
}

impl Trunk<'_> {
    pub fn acts(&self, g: &Gpu, batch: usize, steps: usize) -> Result<Acts> {
        let c = self.cfg;
        let (rows, d, hidden) = (batch * steps, c.d_model, c.mlp_hidden());
        g.check_size(
            &format!("a batch of {batch} windows"),
            (rows * (3 * d).max(hidden) * 4) as u64,
        )?;
        Ok(Acts {
            batch,
            steps,
            h: g.scratch("h", rows * d),
            qkv: g.scratch("qkv", rows * 3 * d),
            mlp: g.scratch("mlp", rows * hidden.max(d)),
        })
    }

    /// The parameters of `dst (+)= act(src Wᵀ + b)` over whole rows.
    fn params(&self, a: &Acts, lin: Linear, flags: u32) -> MatmulParams {
        MatmulParams::new(
            a.rows(),
            lin,
            flags,
            (self.pos, a.steps),
            Cols::dense(lin.inp),
            Cols::dense(lin.out),
        )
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
        g.product(self.weights, &self.params(a, lin, flags), src, dst)
    }

    /// `h_t = fc2(gelu(fc1(u_t))) + pos[t]`, fc1 gathering the tokens `u`.
    pub fn embed(&self, g: &Gpu, a: &Acts, t: &Tokens) -> [Dispatch; EMBED] {
        let fc1 = self.params(a, self.embed_fc1, fl::BIAS | fl::GELU);
        [
            t.product(g, self.weights, &fc1, &a.mlp),
            self.linear(g, a, self.embed_fc2, fl::BIAS | fl::POS, &a.mlp, &a.h),
        ]
    }

    /// Block `i` on the stream: `h += proj(attn(norm1(h)))`, then
    /// `h += fc2(gelu(fc1(norm2(h))))`.
    pub fn block(&self, g: &Gpu, a: &Acts, i: usize) -> [Dispatch; BLOCK] {
        let blk = self.blocks[i];
        let (rows, d, heads) = (a.rows(), self.cfg.d_model, self.cfg.n_heads);
        let qkv = self
            .params(a, blk.qkv, fl::BIAS)
            .normed(blk.norm1)
            .attention(a.steps, heads);
        // The attention output is the q columns of the qkv rows.
        let att = Cols {
            off: 0,
            stride: 3 * d,
        };
        let fc1 = self
            .params(a, blk.fc1, fl::BIAS | fl::GELU)
            .normed(blk.norm2);
        [
            g.dispatch(
                ATTENTION,
                &g.params(&qkv),
                &[self.weights, &a.h, &a.qkv],
                fold(qkv.attention_groups()),
            ),
            g.matmul(
                self.weights,
                blk.proj,
                fl::BIAS | fl::RESIDUAL,
                rows,
                (0, 1),
                (&a.qkv, att),
                (&a.h, Cols::dense(d)),
            ),
            g.product(self.weights, &fc1, &a.h, &a.mlp),
            self.linear(g, a, blk.fc2, fl::BIAS | fl::RESIDUAL, &a.mlp, &a.h),
        ]
    }

    /// The head `o_t = out(norm(h_t))` on this trunk's stream.
    pub fn head(&self, a: &Acts, norm: Norm, lin: Linear) -> Head {
        Head {
            weights: self.weights.clone(),
            h: a.h.clone(),
            params: self.params(a, lin, fl::BIAS).normed(norm),
        }
    }
}

/// A trunk's head for one shape, `o = out(norm(h))` with the norm as the
/// product's prologue: recorded into the forward's output, and by the
/// sampler with the DDIM step as its epilogue instead.
pub(crate) struct Head {
    weights: wgpu::Buffer,
    h: wgpu::Buffer,
    params: MatmulParams,
}

impl Head {
    /// `o` into `out`.
    pub fn forward(&self, g: &Gpu, out: &wgpu::Buffer) -> Dispatch {
        g.product(&self.weights, &self.params, &self.h, out)
    }

    /// The parameters of `ddim` for `cfg`'s prediction type and `clip`.
    pub fn ddim_params(&self, cfg: &Config, clip: Option<f32>) -> MatmulParams {
        self.params.ddim(cfg, clip)
    }

    /// `o`, then one DDIM step of the target entries of the state `x`
    /// (`[B·T, D]`, in place); the step's record at its dynamic offset in
    /// `step_table`, `codes` the block codes, `featmod` the modality of
    /// each feature, `z` the noise of the steps with σ > 0.
    #[allow(clippy::too_many_arguments)]
    pub fn ddim(
        &self,
        g: &Gpu,
        params: &ParamBlock<MatmulParams>,
        x: &wgpu::Buffer,
        step_table: &wgpu::Buffer,
        codes: &wgpu::Buffer,
        featmod: &wgpu::Buffer,
        z: &wgpu::Buffer,
    ) -> Dispatch {
        let p = &self.params;
        g.dispatch(
            DDIM,
            params,
            &[&self.weights, &self.h, x, step_table, codes, featmod, z],
            matmul_groups(p.rows as usize, p.outd as usize),
        )
    }
}

/// Dispatches of a trunk's embedding (the token assembly is fc1's
/// prologue), of one block, and of the head (which carries the DDIM step
/// when sampling).
pub(crate) const EMBED: usize = 2;
pub(crate) const BLOCK: usize = 4;
pub(crate) const HEAD: usize = 1;
