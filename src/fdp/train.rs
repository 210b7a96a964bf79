//! Training the residual of an FDP model with the base frozen (SPEC §8): the
//! composed training forward keeps every activation, and the backward runs
//! the base head and blocks for their input gradients only (no base
//! parameter gradient is formed), the `Z_i` and the residual trunk with
//! their parameter gradients. `FdpTrainer` mirrors `train::Trainer`: the
//! same batches, levels, objective (the ordinary loss of the prediction type
//! on the composed output, every modality), optimiser, EMA and save/resume.

use super::{apply_base_view, Fdp};
use crate::config::Config;
use crate::cpu::simd;
use crate::model::{BlockSlots, Linear, Norm};
use crate::train::kernels;
use crate::train::net::{block_forward, BlockActs, TrunkActs};
use crate::train::objective::mse_loss;
use crate::train::ops::{self, AttnShape};

/// Backward scratch of one trunk width.
struct Back {
    dhn: Vec<f32>,
    datt: Vec<f32>,
    dwide: Vec<f32>,
    dscores: Vec<f32>,
}

impl Back {
    fn new(c: &Config, batch: usize, steps: usize) -> Back {
        let rows = batch * steps;
        let d = c.d_model;
        Back {
            dhn: vec![0.0; rows * d],
            datt: vec![0.0; rows * d],
            dwide: vec![0.0; rows * c.mlp_hidden().max(3 * d)],
            dscores: vec![0.0; batch * c.n_heads * steps * steps],
        }
    }
}

/// Activations and backward scratch of the composed model for one
/// (batch, steps) shape.
pub struct Workspace {
    pub batch: usize,
    pub steps: usize,
    xb: Vec<f32>,
    lb: Vec<u32>,
    base: TrunkActs,
    res: TrunkActs,
    /// `Z_i(r_{i+1})` of the block being run.
    z: Vec<f32>,
    hn_f: Vec<f32>,
    mean_f: Vec<f32>,
    rstd_f: Vec<f32>,
    /// Composed head output `o: [B·T, D]` of the last forward.
    pub out: Vec<f32>,
    dh: Vec<f32>,
    dr: Vec<f32>,
    dz: Vec<f32>,
    de: Vec<f32>,
    back_b: Back,
    back_r: Back,
    /// Where the frozen LayerNorms' parameter gradients go and are dropped.
    dwb: Vec<f32>,
}

impl Workspace {
    pub fn new(model: &Fdp, batch: usize, steps: usize) -> Workspace {
        let (bc, rc) = (&model.base.config, &model.residual_config);
        let rows = batch * steps;
        let (d, dr) = (bc.d_model, rc.d_model);
        Workspace {
            batch,
            steps,
            xb: vec![0.0; rows * bc.feature_dim()],
            lb: vec![0; rows * bc.n_modalities()],
            base: TrunkActs::new(bc, batch, steps),
            res: TrunkActs::new(rc, batch, steps),
            z: vec![0.0; rows * d],
            hn_f: vec![0.0; rows * d],
            mean_f: vec![0.0; rows],
            rstd_f: vec![0.0; rows],
            out: vec![0.0; rows * bc.feature_dim()],
            dh: vec![0.0; rows * d],
            dr: vec![0.0; rows * dr],
            dz: vec![0.0; rows * dr],
            de: vec![0.0; rows * dr],
            back_b: Back::new(bc, batch, steps),
            back_r: Back::new(rc, batch, steps),
            dwb: vec![0.0; 2 * d.max(dr)],
        }
    }
}

fn attn_shape(c: &Config, ws: &Workspace) -> AttnShape {
    AttnShape {
        batch: ws.batch,
        steps: ws.steps,
        d: c.d_model,
        heads: c.n_heads,
    }
}

/// SPEC §3.2–3: fusion and embedding of one trunk, keeping activations.
#[allow(clippy::too_many_arguments)]
fn embed_forward(
    c: &Config,
    p: &[f32],
    (fc1, fc2, pos): (Linear, Linear, usize),
    table: &[f32],
    x: &[f32],
    levels: &[u32],
    t: &mut TrunkActs,
    steps: usize,
) {
    let d = c.d_model;
    let rows = x.len() / c.feature_dim();
    ops::fusion_forward(table, c.level_embed_dim, &c.spans(), x, levels, &mut t.u);
    ops::linear_forward(p, fc1, &t.u, &mut t.e_pre, rows);
    ops::gelu_forward(&t.e_pre, &mut t.e_act);
    ops::linear_forward(p, fc2, &t.e_act, &mut t.h0, rows);
    ops::pos_forward(&p[pos..pos + c.max_len * d], &mut t.h0, steps, d);
}

/// Linear backward; without `g` (a frozen linear) only `dx = dy W`.
fn lin_back(
    p: &[f32],
    g: Option<&mut [f32]>,
    lin: Linear,
    x: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    rows: usize,
) {
    match g {
        Some(g) => ops::linear_backward(p, g, lin, x, dy, Some(dx), rows),
        None => ops::linear_backward_input(p, lin, dy, dx, rows),
    }
}

/// LayerNorm backward (`dx += …`); without `g` the parameter gradients
/// land in the scratch `dwb` and are dropped (they cost O(rows·d), unlike
/// a linear's weight gradient, so no input-only kernel is worth having).
#[allow(clippy::too_many_arguments)]
fn ln_back(
    p: &[f32],
    g: Option<&mut [f32]>,
    norm: Norm,
    x: &[f32],
    mean: &[f32],
    rstd: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    dwb: &mut [f32],
) {
    match g {
        Some(g) => ops::layer_norm_backward(p, g, norm, x, mean, rstd, dy, dx),
        None => {
            let d = norm.dim;
            kernels::layer_norm_backward(
                x,
                &p[norm.w..norm.w + d],
                mean,
                rstd,
                dy,
                dx,
                &mut dwb[..2 * d],
            );
        }
    }
}

/// Backward of one block in place on the stream gradient `dh` (in: ∂/∂h_out,
/// out: ∂/∂h_in), as `train::net::Net::backward` runs it.
#[allow(clippy::too_many_arguments)]
fn block_backward(
    p: &[f32],
    mut g: Option<&mut [f32]>,
    blk: BlockSlots,
    a: &BlockActs,
    h_in: &[f32],
    dh: &mut [f32],
    bk: &mut Back,
    dwb: &mut [f32],
    s: AttnShape,
    hid: usize,
) {
    let rows = s.batch * s.steps;
    let dm = &mut bk.dwide[..rows * hid];
    lin_back(p, g.as_deref_mut(), blk.fc2, &a.m_act, dh, dm, rows);
    ops::gelu_backward(&a.m_pre, dm);
    lin_back(p, g.as_deref_mut(), blk.fc1, &a.hn2, dm, &mut bk.dhn, rows);
    let (m2, r2) = (&a.mean2, &a.rstd2);
    ln_back(
        p,
        g.as_deref_mut(),
        blk.norm2,
        &a.h_mid,
        m2,
        r2,
        &bk.dhn,
        dh,
        dwb,
    );
    lin_back(
        p,
        g.as_deref_mut(),
        blk.proj,
        &a.att,
        dh,
        &mut bk.datt,
        rows,
    );
    let dqkv = &mut bk.dwide[..rows * 3 * s.d];
    ops::attention_backward(&a.qkv, &a.probs, &bk.datt, dqkv, &mut bk.dscores, s);
    lin_back(
        p,
        g.as_deref_mut(),
        blk.qkv,
        &a.hn1,
        dqkv,
        &mut bk.dhn,
        rows,
    );
    ln_back(p, g, blk.norm1, h_in, &a.mean1, &a.rstd1, &bk.dhn, dh, dwb);
}

/// The composed model's training forward and backward.
pub struct ComposedNet<'a> {
    pub model: &'a Fdp,
    /// `[K+1, E]` level embeddings.
    pub table: &'a [f32],
}

impl ComposedNet<'_> {
    /// The composed head output for `x: [B, T, D]` at `levels: [B, T, M]`
    /// into `ws.out`, keeping activations. Shapes and levels are the
    /// caller's to check.
    pub fn forward(&self, ws: &mut Workspace, x: &[f32], levels: &[u32]) {
        let m = self.model;
        let (bc, rc) = (&m.base.config, &m.residual_config);
        let (bp, rp) = (&m.base.params[..], &m.params[..]);
        let (bl, rl) = (&m.base.layout, &m.layout);
        let rows = ws.batch * ws.steps;
        ws.xb.copy_from_slice(x);
        ws.lb.copy_from_slice(levels);
        apply_base_view(bc, &m.hidden, &mut ws.xb, &mut ws.lb);
        let be = (bl.embed_fc1, bl.embed_fc2, bl.pos);
        let (xb, lb) = (&ws.xb, &ws.lb);
        embed_forward(bc, bp, be, self.table, xb, lb, &mut ws.base, ws.steps);
        let re = (rl.embed_fc1, rl.embed_fc2, rl.pos);
        embed_forward(rc, rp, re, self.table, x, levels, &mut ws.res, ws.steps);
        let (bs, rs) = (attn_shape(bc, ws), attn_shape(rc, ws));
        for i in 0..bl.blocks.len() {
            let (before, rest) = ws.res.blocks.split_at_mut(i);
            let r_in: &[f32] = if i == 0 {
                &ws.res.h0
            } else {
                &before[i - 1].h_out
            };
            block_forward(rp, rl.blocks[i], r_in, &mut rest[0], rs);
            let (before, rest) = ws.base.blocks.split_at_mut(i);
            let h_in: &[f32] = if i == 0 {
                &ws.base.h0
            } else {
                &before[i - 1].h_out
            };
            block_forward(bp, bl.blocks[i], h_in, &mut rest[0], bs);
            // h_{i+1} = BaseBlock_i(h_i) + Z_i(r_{i+1}).
            ops::linear_forward(rp, rl.zero[i], &ws.res.blocks[i].h_out, &mut ws.z, rows);
            simd::add_assign(&mut rest[0].h_out, &ws.z);
        }
        let h_last = &ws.base.blocks.last().expect("n_layers ≥ 1").h_out;
        ops::head_forward(
            bp,
            bl.head_norm,
            bl.head_out,
            h_last,
            &mut ws.hn_f,
            &mut ws.mean_f,
            &mut ws.rstd_f,
            &mut ws.out,
            rows,
        );
    }

    /// Backward of the last `forward` on `ws` for `d_out: [B·T, D]`:
    /// gradients of the residual parameters (trunk and `Z_i`) are
    /// accumulated into `grads` (the residual layout). The base is frozen:
    /// its head and blocks pass gradients to their inputs only, and nothing
    /// runs below block 0 of the base, where no residual parameter acts.
    pub fn backward(&self, ws: &mut Workspace, d_out: &[f32], grads: &mut [f32]) {
        let m = self.model;
        let (bc, rc) = (&m.base.config, &m.residual_config);
        let (bp, rp) = (&m.base.params[..], &m.params[..]);
        let (bl, rl) = (&m.base.layout, &m.layout);
        let (rows, steps) = (ws.batch * ws.steps, ws.steps);
        let (bs, rs) = (attn_shape(bc, ws), attn_shape(rc, ws));
        let Workspace {
            base,
            res,
            mean_f,
            rstd_f,
            dh,
            dr,
            dz,
            de,
            back_b,
            back_r,
            dwb,
            ..
        } = ws;
        let h_last = &base.blocks.last().expect("n_layers ≥ 1").h_out;
        ops::linear_backward_input(bp, bl.head_out, d_out, &mut back_b.dhn, rows);
        dh.fill(0.0);
        let head = bl.head_norm;
        ln_back(bp, None, head, h_last, mean_f, rstd_f, &back_b.dhn, dh, dwb);
        dr.fill(0.0);
        for i in (0..bl.blocks.len()).rev() {
            // Z_i reads r_{i+1} and adds into h_{i+1}: dh is ∂/∂h_{i+1} here.
            let r_next = &res.blocks[i].h_out;
            ops::linear_backward(rp, grads, rl.zero[i], r_next, dh, Some(dz), rows);
            simd::add_assign(dr, dz);
            let r_in: &[f32] = if i == 0 {
                &res.h0
            } else {
                &res.blocks[i - 1].h_out
            };
            let (r_blk, r_hid) = (&res.blocks[i], rc.mlp_hidden());
            let g = Some(&mut grads[..]);
            block_backward(rp, g, rl.blocks[i], r_blk, r_in, dr, back_r, dwb, rs, r_hid);
            if i > 0 {
                let (h_in, b_blk) = (&base.blocks[i - 1].h_out, &base.blocks[i]);
                let b_hid = bc.mlp_hidden();
                block_backward(
                    bp,
                    None,
                    bl.blocks[i],
                    b_blk,
                    h_in,
                    dh,
                    back_b,
                    dwb,
                    bs,
                    b_hid,
                );
            }
        }
        let dw = rc.d_model;
        ops::pos_backward(dr, &mut grads[rl.pos..rl.pos + rc.max_len * dw], steps, dw);
        ops::linear_backward(rp, grads, rl.embed_fc2, &res.e_act, dr, Some(de), rows);
        ops::gelu_backward(&res.e_pre, de);
        ops::linear_backward(rp, grads, rl.embed_fc1, &res.u, de, None, rows);
    }
}

/// The loss of one batch on the composed output and the residual's
/// gradient, accumulated into `grads`: `x` is the noised input at `levels`,
/// `x0` and `noise` the clean data and ε it was made from. `ws` must have
/// been built for this batch shape.
#[allow(clippy::too_many_arguments)]
pub fn loss_and_grad(
    model: &Fdp,
    table: &[f32],
    ws: &mut Workspace,
    x: &[f32],
    levels: &[u32],
    x0: &[f32],
    noise: &[f32],
    d_out: &mut [f32],
    grads: &mut [f32],
) -> f32 {
    let net = ComposedNet { model, table };
    net.forward(ws, x, levels);
    let c = &model.base.config;
    let loss = mse_loss(
        c,
        &model.base.schedule,
        c.prediction(),
        x0,
        noise,
        levels,
        &ws.out,
        d_out,
    );
    net.backward(ws, d_out, grads);
    loss
}
