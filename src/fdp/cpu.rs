//! The composed FDP forward on the CPU (SPEC §8): the base trunk on the base
//! view and the residual trunk on the full input, block by block, with
//! `h_{i+1} = BaseBlock_i(h_i) + Z_i(r_{i+1})`, then the base head. The ops
//! and their order are those of `CpuDenoiser`, so with every `Z_i` zero the
//! output is the base's bit for bit (each `Z_i` then adds exact zeros).

use super::{base_view, Fdp};
use crate::backend::{Engine, Forward};
use crate::config::Config;
use crate::cpu::{ops, simd, team::Team};
use crate::error::Result;
use crate::model::{BlockSlots, Denoiser, Linear};
use std::collections::HashMap;

/// Activations of one trunk width, reused across blocks.
struct Scratch {
    hn: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    mlp: Vec<f32>,
    scores: Vec<f32>,
}

impl Scratch {
    fn new(c: &Config, rows: usize, batch: usize, steps: usize) -> Scratch {
        let d = c.d_model;
        Scratch {
            hn: vec![0.0; rows * d],
            qkv: vec![0.0; rows * 3 * d],
            att: vec![0.0; rows * d],
            mlp: vec![0.0; rows * c.mlp_hidden().max(d)],
            scores: vec![0.0; batch * steps * steps],
        }
    }
}

/// Everything one (batch, steps) shape needs, allocated once per shape.
struct Workspace {
    batch: usize,
    steps: usize,
    /// The base view of the inputs.
    xb: Vec<f32>,
    lb: Vec<u32>,
    /// Fused tokens, first of the base view, then of the full input.
    u: Vec<f32>,
    h: Vec<f32>,
    r: Vec<f32>,
    base: Scratch,
    res: Scratch,
}

/// One trunk's parameters as the CPU ops read them.
struct Trunk<'a> {
    cfg: &'a Config,
    p: &'a [f32],
    wt: &'a HashMap<usize, Vec<f32>>,
    team: Option<&'a Team>,
    embed_fc1: Linear,
    embed_fc2: Linear,
    pos: usize,
    blocks: &'a [BlockSlots],
}

impl Trunk<'_> {
    fn linear(&self, lin: Linear, x: &[f32], y: &mut [f32], rows: usize, residual: bool) {
        ops::linear(
            self.p,
            &self.wt[&lin.w],
            lin,
            x,
            y,
            rows,
            residual,
            self.team,
        );
    }

    /// `h_t = fc2(gelu(fc1(u_t))) + pos[t]`.
    fn embed(&self, u: &[f32], h: &mut [f32], s: &mut Scratch, steps: usize) {
        let d = self.cfg.d_model;
        let rows = h.len() / d;
        let e1 = &mut s.mlp[..rows * d];
        self.linear(self.embed_fc1, u, e1, rows, false);
        ops::gelu(e1);
        self.linear(self.embed_fc2, e1, h, rows, false);
        let pos = &self.p[self.pos..self.pos + steps * d];
        for seq in h.chunks_exact_mut(steps * d) {
            simd::add_assign(seq, pos);
        }
    }

    /// Block `i` in place on the stream `h`.
    fn block(&self, i: usize, h: &mut [f32], s: &mut Scratch, batch: usize, steps: usize) {
        let (d, hidden) = (self.cfg.d_model, self.cfg.mlp_hidden());
        let rows = batch * steps;
        let blk = self.blocks[i];
        ops::layer_norm(self.p, blk.norm1, h, &mut s.hn);
        self.linear(blk.qkv, &s.hn, &mut s.qkv, rows, false);
        ops::attention(
            &s.qkv,
            &mut s.att,
            batch,
            steps,
            d,
            self.cfg.n_heads,
            &mut s.scores,
        );
        self.linear(blk.proj, &s.att, h, rows, true);
        ops::layer_norm(self.p, blk.norm2, h, &mut s.hn);
        let m1 = &mut s.mlp[..rows * hidden];
        self.linear(blk.fc1, &s.hn, m1, rows, false);
        ops::gelu(m1);
        self.linear(blk.fc2, m1, h, rows, true);
    }
}

/// A loaded FDP model ready to run on the CPU. `Forward::model` is the base:
/// its config, statistics, schedule and prediction type are the composed
/// model's.
pub struct CpuFdp {
    model: Fdp,
    /// `[K+1, E]` level embeddings (shared by both trunks: same K and E).
    embedding: Vec<f32>,
    base_wt: HashMap<usize, Vec<f32>>,
    res_wt: HashMap<usize, Vec<f32>>,
    team: Option<Team>,
    ws: Option<Workspace>,
}

impl CpuFdp {
    pub fn new(model: Fdp) -> CpuFdp {
        let c = &model.base.config;
        let embedding = ops::level_embedding_table(c.levels, c.level_embed_dim);
        let base_wt = ops::transposed_weights(&model.base.params, &model.base.layout.linears());
        let res_wt = ops::transposed_weights(&model.params, &model.layout.linears());
        CpuFdp {
            model,
            embedding,
            base_wt,
            res_wt,
            team: Team::new(),
            ws: None,
        }
    }

    pub fn fdp(&self) -> &Fdp {
        &self.model
    }

    pub fn into_model(self) -> Fdp {
        self.model
    }

    fn run(&self, ws: &mut Workspace, x: &[f32], levels: &[u32], out: &mut [f32]) {
        let (m, team) = (&self.model, self.team.as_ref());
        let (bl, rl) = (&m.base.layout, &m.layout);
        let base = Trunk {
            cfg: &m.base.config,
            p: &m.base.params,
            wt: &self.base_wt,
            team,
            embed_fc1: bl.embed_fc1,
            embed_fc2: bl.embed_fc2,
            pos: bl.pos,
            blocks: &bl.blocks,
        };
        let res = Trunk {
            cfg: &m.residual_config,
            p: &m.params,
            wt: &self.res_wt,
            team,
            embed_fc1: rl.embed_fc1,
            embed_fc2: rl.embed_fc2,
            pos: rl.pos,
            blocks: &rl.blocks,
        };
        let c = &m.base.config;
        let (batch, steps) = (ws.batch, ws.steps);
        let rows = batch * steps;
        let (e, spans) = (c.level_embed_dim, c.spans());
        base_view(c, &m.hidden, x, levels, &mut ws.xb, &mut ws.lb);
        crate::train::ops::fusion_forward(&self.embedding, e, &spans, &ws.xb, &ws.lb, &mut ws.u);
        base.embed(&ws.u, &mut ws.h, &mut ws.base, steps);
        crate::train::ops::fusion_forward(&self.embedding, e, &spans, x, levels, &mut ws.u);
        res.embed(&ws.u, &mut ws.r, &mut ws.res, steps);
        for (i, &z) in rl.zero.iter().enumerate() {
            res.block(i, &mut ws.r, &mut ws.res, batch, steps);
            base.block(i, &mut ws.h, &mut ws.base, batch, steps);
            // h += Z_i(r_{i+1}).
            ops::linear(
                &m.params,
                &self.res_wt[&z.w],
                z,
                &ws.r,
                &mut ws.h,
                rows,
                true,
                team,
            );
        }
        ops::layer_norm(&m.base.params, bl.head_norm, &ws.h, &mut ws.base.hn);
        base.linear(bl.head_out, &ws.base.hn, out, rows, false);
    }
}

impl Forward for CpuFdp {
    fn model(&self) -> &Denoiser {
        &self.model.base
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()> {
        let c = &self.model.base.config;
        crate::backend::check_io(c, x, levels, batch, steps, out.len())?;
        let mut ws = match self.ws.take() {
            Some(ws) if ws.batch == batch && ws.steps == steps => ws,
            _ => {
                let rows = batch * steps;
                Workspace {
                    batch,
                    steps,
                    xb: vec![0.0; x.len()],
                    lb: vec![0; levels.len()],
                    u: vec![0.0; rows * c.token_dim()],
                    h: vec![0.0; rows * c.d_model],
                    r: vec![0.0; rows * self.model.residual_config.d_model],
                    base: Scratch::new(c, rows, batch, steps),
                    res: Scratch::new(&self.model.residual_config, rows, batch, steps),
                }
            }
        };
        self.run(&mut ws, x, levels, out);
        self.ws = Some(ws);
        Ok(())
    }
}

impl Engine for CpuFdp {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        format!(
            "cpu (faer, {:?}, {} threads), fdp",
            simd::isa(),
            rayon::current_num_threads()
        )
    }
}
