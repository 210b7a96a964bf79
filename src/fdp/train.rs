//! Training the residual of an FDP model with the base frozen (SPEC §8): the
//! composed training forward keeps every activation, and the backward runs
//! the base head and blocks for their input gradients only (no base
//! parameter gradient is formed), the `Z_i` and the residual trunk with
//! their parameter gradients. `fdp::trainer` runs it in the shared training
//! loop: the same batches, levels, objective (the ordinary loss of the
//! prediction type on the composed output, every modality), optimiser, EMA
//! and save/resume as the denoiser's.

use super::{apply_base_view, Fdp};
use crate::cpu::trunk::{Back, Dims, Head, HeadActs, TrainActs, Trunk};
use crate::cpu::{grad as ops, simd, tokens};
use crate::train::objective::mse_loss;

/// Activations and backward scratch of the composed model for one
/// (batch, steps) shape.
pub struct Workspace {
    pub batch: usize,
    pub steps: usize,
    /// The base view of the inputs.
    xb: Vec<f32>,
    lb: Vec<u32>,
    base: TrainActs,
    res: TrainActs,
    /// `Z_i(r_{i+1})` of the block being run, `[B·T, d]`.
    z: Vec<f32>,
    head: HeadActs,
    /// Composed head output `o: [B·T, D]` of the last forward.
    pub out: Vec<f32>,
    /// ∂/∂ `r_{i+1}` through `Z_i`, `[B·T, d_r]`.
    dz: Vec<f32>,
    back_b: Back,
    back_r: Back,
}

impl Workspace {
    pub fn new(model: &Fdp, batch: usize, steps: usize) -> Workspace {
        let (bc, rc) = (&model.base.config, &model.residual_config);
        let (bd, rd) = (Dims::new(bc, batch, steps), Dims::new(rc, batch, steps));
        let rows = bd.rows();
        Workspace {
            batch,
            steps,
            xb: vec![0.0; rows * bc.feature_dim()],
            lb: vec![0; rows * bc.n_modalities()],
            base: TrainActs::new(bd, bc.n_layers),
            res: TrainActs::new(rd, rc.n_layers),
            z: vec![0.0; rows * bd.d],
            head: HeadActs::new(bd),
            out: vec![0.0; rows * bc.feature_dim()],
            dz: vec![0.0; rows * rd.d],
            back_b: Back::new(bd),
            back_r: Back::new(rd),
        }
    }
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
        let (bm, rl) = (&m.base, &m.layout);
        let (base, res) = (
            Trunk::of(&bm.config, &bm.params, &bm.layout),
            m.residual_trunk(),
        );
        let (c, rows) = (&bm.config, ws.batch * ws.steps);
        ws.xb.copy_from_slice(x);
        ws.lb.copy_from_slice(levels);
        apply_base_view(c, &m.hidden, &mut ws.xb, &mut ws.lb);
        tokens::assemble(
            &bm.params,
            None,
            c,
            self.table,
            &ws.xb,
            &ws.lb,
            &mut ws.base.u,
        );
        base.embed_forward(&mut ws.base);
        tokens::assemble(&m.params, None, c, self.table, x, levels, &mut ws.res.u);
        res.embed_forward(&mut ws.res);
        for (i, &z) in rl.zero.iter().enumerate() {
            res.block_forward(i, &mut ws.res);
            base.block_forward(i, &mut ws.base);
            // h_{i+1} = BaseBlock_i(h_i) + Z_i(r_{i+1}).
            ops::linear_forward(&m.params, z, &ws.res.blocks[i].h_out, &mut ws.z, rows);
            simd::add_assign(&mut ws.base.blocks[i].h_out, &ws.z);
        }
        let head = Head::of(&bm.layout);
        head.forward(&bm.params, ws.base.h_out(), &mut ws.head, &mut ws.out);
    }

    /// Backward of the last `forward` on `ws` for `d_out: [B·T, D]`:
    /// gradients of the residual parameters (trunk and `Z_i`) are
    /// accumulated into `grads` (the residual layout). The base is frozen:
    /// its head and blocks pass gradients to their inputs only, and nothing
    /// runs below block 0 of the base, where no residual parameter acts.
    pub fn backward(&self, ws: &mut Workspace, d_out: &[f32], grads: &mut [f32]) {
        let m = self.model;
        let (bm, rl) = (&m.base, &m.layout);
        let (base, res) = (
            Trunk::of(&bm.config, &bm.params, &bm.layout),
            m.residual_trunk(),
        );
        let rows = ws.batch * ws.steps;
        let Workspace {
            base: ba,
            res: ra,
            head,
            dz,
            back_b,
            back_r,
            ..
        } = ws;
        back_b.dh.fill(0.0);
        Head::of(&bm.layout).backward(&bm.params, None, ba.h_out(), head, d_out, back_b);
        back_r.dh.fill(0.0);
        for i in (0..rl.zero.len()).rev() {
            // Z_i reads r_{i+1} and adds into h_{i+1}: back_b.dh is
            // ∂/∂h_{i+1} here.
            let r_next = &ra.blocks[i].h_out;
            dz.fill(0.0);
            ops::linear_backward(
                &m.params,
                grads,
                rl.zero[i],
                r_next,
                &back_b.dh,
                Some(dz),
                rows,
            );
            simd::add_assign(&mut back_r.dh, dz);
            res.block_backward(i, ra, Some(&mut *grads), back_r);
            if i > 0 {
                base.block_backward(i, ba, None, back_b);
            }
        }
        res.embed_backward(ra, grads, back_r, None);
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
