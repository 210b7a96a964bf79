//! The CPU backend: the reference for correctness and the fallback on
//! machines without a GPU. Matmuls go through faer; element-wise kernels are
//! multiversioned for AVX-512 / AVX2.

pub mod fusion;
pub mod gemm;
pub mod grad;
pub mod kernels;
pub mod ops;
pub mod pointnet;
pub mod simd;
pub mod team;

use crate::backend::{Engine, Forward};
use crate::error::Result;
use crate::model::Denoiser;

/// Activations of one batch shape, allocated once and reused by every call
/// with that shape (a 200-step sampling loop allocates nothing per step).
struct Workspace {
    batch: usize,
    steps: usize,
    u: Vec<f32>,
    h: Vec<f32>,
    hn: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    mlp: Vec<f32>,
    scores: Vec<f32>,
    /// The fusion front-end's activations, for a fused model (boxed: the
    /// workspace lives inside `CpuDenoiser`, which should stay small).
    fusion: Option<Box<fusion::Cache>>,
}

impl Workspace {
    fn new(model: &Denoiser, batch: usize, steps: usize) -> Workspace {
        let c = &model.config;
        let rows = batch * steps;
        let d = c.d_model;
        Workspace {
            batch,
            steps,
            u: vec![0.0; rows * c.token_dim()],
            h: vec![0.0; rows * d],
            hn: vec![0.0; rows * d],
            qkv: vec![0.0; rows * 3 * d],
            att: vec![0.0; rows * d],
            mlp: vec![0.0; rows * c.mlp_hidden().max(d)],
            scores: vec![0.0; batch * steps * steps],
            fusion: model
                .layout
                .fusion
                .as_ref()
                .map(|f| Box::new(fusion::Cache::new(f, c, batch, steps))),
        }
    }
}

/// A loaded model ready to run on the CPU.
pub struct CpuDenoiser {
    net: Weights,
    /// Two threads for the short products of small batches.
    team: Option<team::Team>,
    /// One workspace per part of the last batch shape (`forward`).
    ws: Vec<Workspace>,
}

/// The model and its weights in the forms the forward reads, shared by the
/// parts of a split batch.
struct Weights {
    model: Denoiser,
    /// `[K+1, E]` level embeddings, so token assembly is a copy.
    embedding: Vec<f32>,
    /// Linear weights transposed to `[inp, out]`, by weight offset.
    wt: std::collections::HashMap<usize, Vec<f32>>,
}

impl CpuDenoiser {
    pub fn new(model: Denoiser) -> CpuDenoiser {
        let embedding =
            ops::level_embedding_table(model.config.levels, model.config.level_embed_dim);
        let wt = ops::transposed_weights(&model.params, &model.layout.linears());
        CpuDenoiser {
            net: Weights {
                model,
                embedding,
                wt,
            },
            team: team::Team::new(),
            ws: Vec::new(),
        }
    }

    pub fn into_model(self) -> Denoiser {
        self.net.model
    }
}

impl Weights {
    /// `u_t = concat_m [x_{t,m}, emb(L_{t,m})]` for every row, or the fused
    /// token of SPEC §9 when the model has a fusion front-end.
    fn assemble(&self, x: &[f32], levels: &[u32], ws: &mut Workspace) {
        let m = &self.model;
        if let (Some(slots), Some(cache)) = (&m.layout.fusion, ws.fusion.as_mut()) {
            fusion::forward(
                &m.params,
                slots,
                &m.config,
                &self.embedding,
                x,
                levels,
                cache,
                &mut ws.u,
            );
            return;
        }
        let u = &mut ws.u;
        let c = &self.model.config;
        let (dx, m_count, e) = (c.feature_dim(), c.n_modalities(), c.level_embed_dim);
        let spans = c.spans();
        let din = c.token_dim();
        for ((xr, lr), ur) in x
            .chunks_exact(dx)
            .zip(levels.chunks_exact(m_count))
            .zip(u.chunks_exact_mut(din))
        {
            let mut at = 0;
            for (span, &lvl) in spans.iter().zip(lr) {
                let n = span.len();
                ur[at..at + n].copy_from_slice(&xr[span.clone()]);
                at += n;
                let k = lvl as usize;
                ur[at..at + e].copy_from_slice(&self.embedding[k * e..(k + 1) * e]);
                at += e;
            }
        }
    }
}

impl Forward for CpuDenoiser {
    fn model(&self) -> &Denoiser {
        &self.net.model
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()> {
        use rayon::prelude::*;
        let net = &self.net;
        let c = &net.model.config;
        crate::backend::check_io(c, x, levels, batch, steps, out.len())?;
        // Large batches run as one part per thread, side by side, each part's
        // products on its own thread: on a 2-core EPYC that beats splitting
        // every product (`train::split`). Inside a rayon task the caller has
        // split the work already.
        let count = match rayon::current_thread_index() {
            None => gemm::count_for(batch * steps).min(batch),
            Some(_) => 1,
        };
        let windows = |i: usize| i * batch / count..(i + 1) * batch / count;
        let fits = self.ws.len() == count
            && self
                .ws
                .iter()
                .enumerate()
                .all(|(i, ws)| ws.batch == windows(i).len() && ws.steps == steps);
        if !fits {
            self.ws = (0..count)
                .map(|i| Workspace::new(&net.model, windows(i).len(), steps))
                .collect();
        }
        let mut ws = std::mem::take(&mut self.ws);
        if let [one] = &mut ws[..] {
            net.assemble(x, levels, one);
            net.run(one, out, self.team.as_ref());
        } else {
            let (w, wl) = (steps * c.feature_dim(), steps * c.n_modalities());
            let mut outs = Vec::with_capacity(count);
            let mut rest = out;
            for i in 0..count {
                let (head, tail) = rest.split_at_mut(windows(i).len() * w);
                outs.push(head);
                rest = tail;
            }
            ws.par_iter_mut()
                .zip(outs)
                .enumerate()
                .for_each(|(i, (part, o))| {
                    let r = windows(i);
                    net.assemble(
                        &x[r.start * w..r.end * w],
                        &levels[r.start * wl..r.end * wl],
                        part,
                    );
                    // The team serves one caller at a time: parts go without.
                    net.run(part, o, None);
                });
        }
        self.ws = ws;
        Ok(())
    }
}

impl Weights {
    /// SPEC §3 steps 3–5 on assembled tokens.
    fn run(&self, ws: &mut Workspace, out: &mut [f32], team: Option<&team::Team>) {
        let m = &self.model;
        let (p, l, c) = (&m.params[..], &m.layout, &m.config);
        let (rows, d, steps) = (ws.batch * ws.steps, c.d_model, ws.steps);
        let hidden = c.mlp_hidden();
        let mlp = &mut ws.mlp[..rows * hidden.max(d)];
        let linear = |lin: crate::model::Linear, x: &[f32], y: &mut [f32], residual: bool| {
            ops::linear(p, &self.wt[&lin.w], lin, x, y, rows, residual, team)
        };

        // Embed: h_t = fc2(gelu(fc1(u_t))) + pos[t].
        let e1 = &mut mlp[..rows * d];
        linear(l.embed_fc1, &ws.u, e1, false);
        ops::gelu(e1);
        linear(l.embed_fc2, e1, &mut ws.h, false);
        let pos = &p[l.pos..l.pos + steps * d];
        for seq in ws.h.chunks_exact_mut(steps * d) {
            simd::add_assign(seq, pos);
        }

        for blk in &l.blocks {
            // h = h + proj(attn(norm1(h)))
            ops::layer_norm(p, blk.norm1, &ws.h, &mut ws.hn);
            linear(blk.qkv, &ws.hn, &mut ws.qkv, false);
            ops::attention(
                &ws.qkv,
                &mut ws.att,
                ws.batch,
                steps,
                d,
                c.n_heads,
                &mut ws.scores,
            );
            linear(blk.proj, &ws.att, &mut ws.h, true);
            // h = h + fc2(gelu(fc1(norm2(h))))
            ops::layer_norm(p, blk.norm2, &ws.h, &mut ws.hn);
            let m1 = &mut mlp[..rows * hidden];
            linear(blk.fc1, &ws.hn, m1, false);
            ops::gelu(m1);
            linear(blk.fc2, m1, &mut ws.h, true);
        }

        // Head: o_t = out(norm(h_t)).
        ops::layer_norm(p, l.head_norm, &ws.h, &mut ws.hn);
        linear(l.head_out, &ws.hn, out, false);
    }
}

impl Engine for CpuDenoiser {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        format!(
            "cpu (faer, {:?}, {} threads)",
            simd::isa(),
            rayon::current_num_threads()
        )
    }
}
