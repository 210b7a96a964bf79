//! The training forward of the whole denoiser (SPEC §3), which keeps every
//! activation the backward needs, and the backward that fills a flat gradient
//! buffer laid out like the parameters: tokens (`cpu::tokens`), one trunk
//! and its head (`cpu::trunk`). All buffers live in a `Workspace` sized once
//! per (batch, steps), so a training step allocates nothing.

use crate::config::Config;
use crate::cpu::tokens;
use crate::cpu::trunk::{Back, Dims, Head, HeadActs, TrainActs, Trunk};
use crate::model::{Denoiser, Layout};

/// Activations and backward scratch for one (batch, steps) shape.
pub struct Workspace {
    pub batch: usize,
    pub steps: usize,
    trunk: TrainActs,
    head: HeadActs,
    /// Head output `o: [B·T, D]` of the last forward.
    pub out: Vec<f32>,
    back: Back,
    /// ∂/∂ the tokens `[B·T, D_in]`.
    du: Vec<f32>,
    /// The fusion front-end's activations, for a fused config (SPEC §9).
    fusion: Option<crate::fusion::Cache>,
}

impl Workspace {
    pub fn new(c: &Config, batch: usize, steps: usize) -> Workspace {
        let dims = Dims::new(c, batch, steps);
        Workspace {
            batch,
            steps,
            head: HeadActs::new(dims),
            out: vec![0.0; dims.rows() * c.feature_dim()],
            back: Back::new(dims),
            du: vec![0.0; dims.rows() * dims.token],
            fusion: Layout::denoiser(c)
                .fusion
                .map(|f| crate::fusion::Cache::new(&f, c, batch, steps)),
            trunk: TrainActs::new(dims, c.n_layers),
        }
    }

    /// The fusion front-end's state after a forward of a fused model.
    pub fn fusion(&self) -> Option<&crate::fusion::Cache> {
        self.fusion.as_ref()
    }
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

    fn trunk(&self) -> Trunk<'a> {
        Trunk::of(self.config, self.params, self.layout)
    }

    /// The head output for `x: [B, T, D]` at `levels: [B, T, M]` into
    /// `ws.out`, keeping activations. Shapes and levels are the caller's to
    /// check (the trainer validates its data once, not every step).
    pub fn forward(&self, ws: &mut Workspace, x: &[f32], levels: &[u32]) {
        let (c, l, p) = (self.config, self.layout, self.params);
        let t = &mut ws.trunk;
        let fused = l.fusion.as_ref().zip(ws.fusion.as_mut());
        tokens::assemble(p, fused, c, self.table, x, levels, &mut t.u);
        self.trunk().forward(t);
        Head::of(l).forward(p, t.h_out(), &mut ws.head, &mut ws.out);
    }

    /// Backward of the last `forward` on `ws` for the output gradient
    /// `d_out: [B·T, D]`: parameter gradients are accumulated into `grads`
    /// (same layout as the parameters); with `dx` the input gradient
    /// `∂/∂x: [B, T, D]` is added to it too.
    pub fn backward(
        &self,
        ws: &mut Workspace,
        d_out: &[f32],
        grads: &mut [f32],
        dx: Option<&mut [f32]>,
    ) {
        let (c, l, p) = (self.config, self.layout, self.params);
        let Workspace {
            trunk,
            head,
            back,
            du,
            fusion,
            ..
        } = ws;
        back.dh.fill(0.0);
        Head::of(l).backward(p, Some(&mut *grads), trunk.h_out(), head, d_out, back);
        let fused = l.fusion.as_ref().zip(fusion.as_ref());
        if fused.is_none() && dx.is_none() {
            // Nothing upstream of the tokens learns and no dx is asked for:
            // skip the token gradient's matmul.
            self.trunk().backward(trunk, grads, back, None);
            return;
        }
        du.fill(0.0);
        self.trunk().backward(trunk, grads, back, Some(du));
        tokens::assemble_backward(p, fused, c, du, grads, dx);
    }
}
