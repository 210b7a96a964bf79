//! The composed FDP forward on the CPU (SPEC §8): the base trunk on the base
//! view and the residual trunk on the full input, block by block, with
//! `h_{i+1} = BaseBlock_i(h_i) + Z_i(r_{i+1})`, then the base head. Both
//! trunks run as `CpuDenoiser`'s does (`cpu::trunk`), so with every `Z_i`
//! zero the output is the base's bit for bit (each `Z_i` then adds exact
//! zeros).

use super::{base_view, Fdp};
use crate::backend::{Engine, Forward};
use crate::cpu::trunk::{Dims, Head, Infer, InferActs, PackedWeights, Trunk};
use crate::cpu::{ops, simd, team::Team, tokens, Precision};
use crate::error::Result;
use crate::model::Denoiser;

/// Everything one (batch, steps) shape needs, allocated once per shape.
struct Workspace {
    /// The base view of the inputs.
    xb: Vec<f32>,
    lb: Vec<u32>,
    /// Tokens `[B·T, D_in]`, first of the base view, then of the full input.
    u: Vec<f32>,
    base: InferActs,
    res: InferActs,
}

/// A loaded FDP model ready to run on the CPU. `Forward::model` is the base:
/// its config, statistics, schedule and prediction type are the composed
/// model's.
pub struct CpuFdp {
    model: Fdp,
    /// `[K+1, E]` level embeddings (shared by both trunks: same K and E).
    embedding: Vec<f32>,
    base_w: PackedWeights,
    res_w: PackedWeights,
    precision: Precision,
    team: Option<Team>,
    ws: Option<Workspace>,
}

impl CpuFdp {
    /// The model with f32 weights, as the checkpoint holds them.
    pub fn new(model: Fdp) -> CpuFdp {
        CpuFdp::with_precision(model, Precision::F32).expect("f32 weights pack on every CPU")
    }

    /// Both trunks with their linear weights held in `precision`
    /// (`CpuDenoiser::with_precision`).
    pub fn with_precision(model: Fdp, precision: Precision) -> Result<CpuFdp> {
        let c = &model.base.config;
        let embedding = ops::level_embedding_table(c.levels, c.level_embed_dim);
        let base_w =
            ops::packed_weights(&model.base.params, &model.base.layout.linears(), precision)?;
        let res_w = ops::packed_weights(&model.params, &model.layout.linears(), precision)?;
        Ok(CpuFdp {
            model,
            embedding,
            base_w,
            res_w,
            precision,
            team: Team::new(),
            ws: None,
        })
    }

    pub fn fdp(&self) -> &Fdp {
        &self.model
    }

    pub fn into_model(self) -> Fdp {
        self.model
    }

    fn run(&self, ws: &mut Workspace, x: &[f32], levels: &[u32], out: &mut [f32]) {
        let (m, team) = (&self.model, self.team.as_ref());
        let bm = &m.base;
        let base = Infer {
            trunk: Trunk::of(&bm.config, &bm.params, &bm.layout),
            w: &self.base_w,
            team,
        };
        let res = Infer {
            trunk: m.residual_trunk(),
            w: &self.res_w,
            team,
        };
        let (c, table) = (&bm.config, &self.embedding);
        let rows = ws.base.dims.rows();
        base_view(c, &m.hidden, x, levels, &mut ws.xb, &mut ws.lb);
        tokens::assemble(&bm.params, None, c, table, &ws.xb, &ws.lb, &mut ws.u);
        base.embed(&ws.u, &mut ws.base);
        tokens::assemble(&m.params, None, c, table, x, levels, &mut ws.u);
        res.embed(&ws.u, &mut ws.res);
        for (i, &z) in m.layout.zero.iter().enumerate() {
            res.block(i, &mut ws.res);
            base.block(i, &mut ws.base);
            // h += Z_i(r_{i+1}).
            res.linear(z, &ws.res.h, &mut ws.base.h, rows, true);
        }
        base.head(Head::of(&bm.layout), &mut ws.base, out);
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
        let dims = Dims::new(c, batch, steps);
        let mut ws = match self.ws.take() {
            Some(ws) if ws.base.dims == dims => ws,
            _ => Workspace {
                xb: vec![0.0; x.len()],
                lb: vec![0; levels.len()],
                u: vec![0.0; dims.rows() * dims.token],
                base: InferActs::new(dims),
                res: InferActs::new(Dims::new(&self.model.residual_config, batch, steps)),
            },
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
            "cpu (faer, {:?}, {} threads{}), fdp",
            simd::isa(),
            rayon::current_num_threads(),
            crate::cpu::precision_note(self.precision)
        )
    }
}
