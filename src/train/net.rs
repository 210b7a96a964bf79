//! The training forward of the whole denoiser (SPEC §3), which keeps every
//! activation the backward needs, and the backward that fills a flat gradient
//! buffer laid out like the parameters. All buffers live in a `Workspace`
//! sized once per (batch, steps), so a training step allocates nothing.

use super::ops::{self, AttnShape, HeadCache};
use crate::config::Config;
use crate::cpu::simd::add_assign;
use crate::model::{BlockSlots, Denoiser, Layout};

/// Saved activations of one block.
pub(crate) struct BlockActs {
    /// LayerNorm 1 output and its row statistics.
    pub hn1: Vec<f32>,
    pub mean1: Vec<f32>,
    pub rstd1: Vec<f32>,
    pub qkv: Vec<f32>,
    pub probs: Vec<f32>,
    pub att: Vec<f32>,
    /// The residual stream after the attention half.
    pub h_mid: Vec<f32>,
    pub hn2: Vec<f32>,
    pub mean2: Vec<f32>,
    pub rstd2: Vec<f32>,
    /// MLP pre-activation and GELU output.
    pub m_pre: Vec<f32>,
    pub m_act: Vec<f32>,
    /// The residual stream after the block (for the FDP's base,
    /// `Z_i(r_{i+1})` included).
    pub h_out: Vec<f32>,
}

/// Saved activations of one trunk (embedding and blocks), the same for the
/// denoiser and for either trunk of an FDP model.
pub(crate) struct TrunkActs {
    pub u: Vec<f32>,
    pub e_pre: Vec<f32>,
    pub e_act: Vec<f32>,
    /// The stream after the embedding (input of block 0).
    pub h0: Vec<f32>,
    pub blocks: Vec<BlockActs>,
}

impl TrunkActs {
    pub fn new(c: &Config, batch: usize, steps: usize) -> TrunkActs {
        let rows = batch * steps;
        let (d, hid) = (c.d_model, c.mlp_hidden());
        let probs = batch * c.n_heads * steps * steps;
        let z = |n: usize| vec![0.0f32; n];
        let blocks = (0..c.n_layers)
            .map(|_| BlockActs {
                hn1: z(rows * d),
                mean1: z(rows),
                rstd1: z(rows),
                qkv: z(rows * 3 * d),
                probs: z(probs),
                att: z(rows * d),
                h_mid: z(rows * d),
                hn2: z(rows * d),
                mean2: z(rows),
                rstd2: z(rows),
                m_pre: z(rows * hid),
                m_act: z(rows * hid),
                h_out: z(rows * d),
            })
            .collect();
        TrunkActs {
            u: z(rows * c.token_dim()),
            e_pre: z(rows * d),
            e_act: z(rows * d),
            h0: z(rows * d),
            blocks,
        }
    }
}

/// Activations and backward scratch for one (batch, steps) shape.
pub struct Workspace {
    pub batch: usize,
    pub steps: usize,
    trunk: TrunkActs,
    hn_f: Vec<f32>,
    mean_f: Vec<f32>,
    rstd_f: Vec<f32>,
    /// Head output `o: [B·T, D]` of the last forward.
    pub out: Vec<f32>,
    // Backward scratch.
    dh: Vec<f32>,
    dhn: Vec<f32>,
    datt: Vec<f32>,
    dwide: Vec<f32>,
    dscores: Vec<f32>,
    de: Vec<f32>,
    du: Vec<f32>,
    /// The fusion front-end's activations, for a fused config (SPEC §9).
    fusion: Option<crate::fusion::Cache>,
}

impl Workspace {
    pub fn new(c: &Config, batch: usize, steps: usize) -> Workspace {
        let rows = batch * steps;
        let d = c.d_model;
        let hid = c.mlp_hidden();
        let z = |n: usize| vec![0.0f32; n];
        Workspace {
            batch,
            steps,
            trunk: TrunkActs::new(c, batch, steps),
            hn_f: z(rows * d),
            mean_f: z(rows),
            rstd_f: z(rows),
            out: z(rows * c.feature_dim()),
            dh: z(rows * d),
            dhn: z(rows * d),
            datt: z(rows * d),
            dwide: z(rows * hid.max(3 * d)),
            dscores: z(batch * c.n_heads * steps * steps),
            de: z(rows * d),
            du: z(rows * c.token_dim()),
            fusion: crate::model::Layout::denoiser(c)
                .fusion
                .map(|f| crate::fusion::Cache::new(&f, c, batch, steps)),
        }
    }

    /// The fusion front-end's state after a forward of a fused model.
    pub fn fusion(&self) -> Option<&crate::fusion::Cache> {
        self.fusion.as_ref()
    }
}

/// One pre-norm block's training forward from `h_in`, keeping its
/// activations in `a`; the FDP's trunks run their blocks through it too.
pub(crate) fn block_forward(
    p: &[f32],
    blk: BlockSlots,
    h_in: &[f32],
    a: &mut BlockActs,
    s: AttnShape,
) {
    let rows = s.batch * s.steps;
    ops::layer_norm_forward(p, blk.norm1, h_in, &mut a.hn1, &mut a.mean1, &mut a.rstd1);
    ops::linear_forward(p, blk.qkv, &a.hn1, &mut a.qkv, rows);
    ops::attention_forward(&a.qkv, &mut a.att, &mut a.probs, s);
    // h_mid = h_in + proj(att): the linear writes proj(att), then the
    // residual is added.
    ops::linear_forward(p, blk.proj, &a.att, &mut a.h_mid, rows);
    add_assign(&mut a.h_mid, h_in);
    ops::layer_norm_forward(
        p,
        blk.norm2,
        &a.h_mid,
        &mut a.hn2,
        &mut a.mean2,
        &mut a.rstd2,
    );
    ops::linear_forward(p, blk.fc1, &a.hn2, &mut a.m_pre, rows);
    ops::gelu_forward(&a.m_pre, &mut a.m_act);
    ops::linear_forward(p, blk.fc2, &a.m_act, &mut a.h_out, rows);
    add_assign(&mut a.h_out, &a.h_mid);
}

/// Everything the training forward reads besides the activations.
pub struct Net<'a> {
    pub config: &'a Config,
    pub layout: &'a Layout,
    pub params: &'a [f32],
    /// `[K+1, E]` level embeddings.
    pub table: &'a [f32],
}

impl<'a> Net<'a> {
    pub fn of(model: &'a Denoiser, table: &'a [f32]) -> Net<'a> {
        Net {
            config: &model.config,
            layout: &model.layout,
            params: &model.params,
            table,
        }
    }

    fn attn_shape(&self, ws: &Workspace) -> AttnShape {
        AttnShape {
            batch: ws.batch,
            steps: ws.steps,
            d: self.config.d_model,
            heads: self.config.n_heads,
        }
    }

    /// The head output for `x: [B, T, D]` at `levels: [B, T, M]` into
    /// `ws.out`, keeping activations. Shapes and levels are the caller's to
    /// check (the trainer validates its data once, not every step).
    pub fn forward(&self, ws: &mut Workspace, x: &[f32], levels: &[u32]) {
        let (c, l, p) = (self.config, self.layout, self.params);
        let (rows, steps) = (ws.batch * ws.steps, ws.steps);
        let d = c.d_model;
        let shape = self.attn_shape(ws);
        let t = &mut ws.trunk;
        match (&l.fusion, ws.fusion.as_mut()) {
            (Some(slots), Some(cache)) => {
                crate::fusion::forward(p, slots, c, self.table, x, levels, cache, &mut t.u)
            }
            _ => ops::fusion_forward(
                self.table,
                c.level_embed_dim,
                &c.spans(),
                x,
                levels,
                &mut t.u,
            ),
        }
        ops::linear_forward(p, l.embed_fc1, &t.u, &mut t.e_pre, rows);
        ops::gelu_forward(&t.e_pre, &mut t.e_act);
        ops::linear_forward(p, l.embed_fc2, &t.e_act, &mut t.h0, rows);
        ops::pos_forward(&p[l.pos..l.pos + c.max_len * d], &mut t.h0, steps, d);
        for (i, &blk) in l.blocks.iter().enumerate() {
            let (before, rest) = t.blocks.split_at_mut(i);
            let h_in: &[f32] = if i == 0 { &t.h0 } else { &before[i - 1].h_out };
            block_forward(p, blk, h_in, &mut rest[0], shape);
        }
        let h_last: &[f32] = t.blocks.last().map_or(&t.h0, |b| b.h_out.as_slice());
        ops::head_forward(
            p,
            l.head_norm,
            l.head_out,
            h_last,
            &mut ws.hn_f,
            &mut ws.mean_f,
            &mut ws.rstd_f,
            &mut ws.out,
            rows,
        );
    }

    /// Backward of the last `forward` on `ws` for the output gradient
    /// `d_out: [B·T, D]`: parameter gradients are accumulated into `grads`
    /// (same layout as the parameters); with `dx` the input gradient
    /// `∂/∂x: [B, T, D]` is written too.
    pub fn backward(
        &self,
        ws: &mut Workspace,
        d_out: &[f32],
        grads: &mut [f32],
        dx: Option<&mut [f32]>,
    ) {
        let (c, l, p) = (self.config, self.layout, self.params);
        let rows = ws.batch * ws.steps;
        let d = c.d_model;
        let hid = c.mlp_hidden();
        let shape = self.attn_shape(ws);
        let Workspace {
            trunk,
            dh,
            dhn,
            datt,
            dwide,
            dscores,
            de,
            du,
            fusion,
            ..
        } = ws;
        let (h0, blocks) = (&trunk.h0, &trunk.blocks);
        dh.fill(0.0);
        let h_last: &[f32] = blocks.last().map_or(&h0[..], |b| b.h_out.as_slice());
        let cache = HeadCache {
            hn: &ws.hn_f,
            mean: &ws.mean_f,
            rstd: &ws.rstd_f,
        };
        ops::head_backward(
            p,
            grads,
            l.head_norm,
            l.head_out,
            h_last,
            cache,
            d_out,
            dhn,
            dh,
            rows,
        );
        for i in (0..l.blocks.len()).rev() {
            let blk = l.blocks[i];
            let a = &blocks[i];
            let h_in: &[f32] = if i == 0 {
                &h0[..]
            } else {
                &blocks[i - 1].h_out
            };
            // h_out = h_mid + fc2(gelu(fc1(norm2(h_mid)))): dh reaches h_mid
            // unchanged and through the MLP.
            let dm = &mut dwide[..rows * hid];
            ops::linear_backward(p, grads, blk.fc2, &a.m_act, dh, Some(dm), rows);
            ops::gelu_backward(&a.m_pre, dm);
            ops::linear_backward(p, grads, blk.fc1, &a.hn2, dm, Some(dhn), rows);
            ops::layer_norm_backward(p, grads, blk.norm2, &a.h_mid, &a.mean2, &a.rstd2, dhn, dh);
            // h_mid = h_in + proj(attn(norm1(h_in))).
            ops::linear_backward(p, grads, blk.proj, &a.att, dh, Some(datt), rows);
            let dqkv = &mut dwide[..rows * 3 * d];
            ops::attention_backward(&a.qkv, &a.probs, datt, dqkv, dscores, shape);
            ops::linear_backward(p, grads, blk.qkv, &a.hn1, dqkv, Some(dhn), rows);
            ops::layer_norm_backward(p, grads, blk.norm1, h_in, &a.mean1, &a.rstd1, dhn, dh);
        }
        ops::pos_backward(dh, &mut grads[l.pos..l.pos + c.max_len * d], ws.steps, d);
        ops::linear_backward(p, grads, l.embed_fc2, &trunk.e_act, dh, Some(de), rows);
        ops::gelu_backward(&trunk.e_pre, de);
        if let (Some(slots), Some(cache)) = (&l.fusion, fusion.as_ref()) {
            // The fusion front-end learns: the token gradient is always needed.
            ops::linear_backward(p, grads, l.embed_fc1, &trunk.u, de, Some(du), rows);
            crate::fusion::backward(p, slots, c, cache, du, grads, dx);
            return;
        }
        match dx {
            Some(dx) => {
                ops::linear_backward(p, grads, l.embed_fc1, &trunk.u, de, Some(du), rows);
                ops::fusion_backward(c.level_embed_dim, &c.spans(), du, dx);
            }
            // Nothing upstream of the tokens learns: skip the dx matmul.
            None => ops::linear_backward(p, grads, l.embed_fc1, &trunk.u, de, None, rows),
        }
    }
}
