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
pub mod tokens;
pub mod trunk;

use crate::backend::{Engine, Forward};
use crate::error::Result;
use crate::model::Denoiser;
pub use gemm::Precision;

/// What `device_name` adds for the weights' precision.
pub(crate) fn precision_note(p: Precision) -> &'static str {
    match p {
        Precision::F32 => "",
        Precision::F16 => ", f16 weights",
        Precision::Bf16 => ", bf16 weights and inputs",
    }
}

/// Activations of one batch shape, allocated once and reused by every call
/// with that shape (a 200-step sampling loop allocates nothing per step).
struct Workspace {
    /// The tokens `[B·T, D_in]`.
    u: Vec<f32>,
    trunk: trunk::InferActs,
    /// The fusion front-end's activations, for a fused model (boxed: the
    /// workspace lives inside `CpuDenoiser`, which should stay small).
    fusion: Option<Box<fusion::Cache>>,
}

impl Workspace {
    fn new(model: &Denoiser, batch: usize, steps: usize) -> Workspace {
        let c = &model.config;
        Workspace {
            u: vec![0.0; batch * steps * c.token_dim()],
            trunk: trunk::InferActs::new(trunk::Dims::new(c, batch, steps)),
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
    /// Linear weights packed for this CPU's kernels, by weight offset.
    w: trunk::PackedWeights,
    precision: Precision,
}

impl CpuDenoiser {
    /// The model with f32 weights, as the checkpoint holds them.
    pub fn new(model: Denoiser) -> CpuDenoiser {
        CpuDenoiser::with_precision(model, Precision::F32).expect("f32 weights pack on every CPU")
    }

    /// The model with its linear weights held in `precision` (f16 is
    /// refused on a CPU without F16C, or for weights beyond f16's range).
    pub fn with_precision(model: Denoiser, precision: Precision) -> Result<CpuDenoiser> {
        let embedding =
            ops::level_embedding_table(model.config.levels, model.config.level_embed_dim);
        let w = ops::packed_weights(&model.params, &model.layout.linears(), precision)?;
        Ok(CpuDenoiser {
            net: Weights {
                model,
                embedding,
                w,
                precision,
            },
            team: team::Team::new(),
            ws: Vec::new(),
        })
    }

    pub fn into_model(self) -> Denoiser {
        self.net.model
    }
}

impl Weights {
    /// The tokens of `x` at `levels` into `ws.u` (`tokens::assemble`).
    fn assemble(&self, x: &[f32], levels: &[u32], ws: &mut Workspace) {
        let m = &self.model;
        let fused = m.layout.fusion.as_ref().zip(ws.fusion.as_deref_mut());
        tokens::assemble(
            &m.params,
            fused,
            &m.config,
            &self.embedding,
            x,
            levels,
            &mut ws.u,
        );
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
                .all(|(i, ws)| ws.trunk.dims == trunk::Dims::new(c, windows(i).len(), steps));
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
        let net = trunk::Infer {
            trunk: trunk::Trunk::of(&m.config, &m.params, &m.layout),
            w: &self.w,
            team,
        };
        net.forward(&ws.u, &mut ws.trunk);
        net.head(trunk::Head::of(&m.layout), &mut ws.trunk, out);
    }
}

impl Engine for CpuDenoiser {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        format!(
            "cpu (faer, {:?}, {} threads{})",
            simd::isa(),
            rayon::current_num_threads(),
            precision_note(self.net.precision)
        )
    }
}
