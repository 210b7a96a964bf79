//! Training the residual of an FDP model with the base frozen (SPEC §8): the
//! composed training forward keeps every activation, and the backward runs
//! the base head and blocks for their input gradients only (no base
//! parameter gradient is formed), the `Z_i` and the residual trunk with
//! their parameter gradients. `FdpTrainer` mirrors `train::Trainer`: the
//! same batches, levels, objective (the ordinary loss of the prediction type
//! on the composed output, every modality), optimiser, EMA and save/resume.

use super::format::split_config;
use super::{apply_base_view, Fdp, ResidualConfig};
use crate::checkpoint::{self, tensors_of};
use crate::config::Config;
use crate::cpu::ops::level_embedding_table;
use crate::cpu::simd;
use crate::error::{Error, Result};
use crate::model::{BlockSlots, Linear, Norm};
use crate::rng::Rng;
use crate::tensors::{self, Out, TensorFile};
use crate::train::batch::Batch;
use crate::train::kernels;
use crate::train::objective::mse_loss;
use crate::train::ops::{self, AttnShape};
use crate::train::optim;
use crate::train::trainer::{
    check_windows, meta_json, meta_text, to_json, RngState, KEY_CONFIG, KEY_DATA, KEY_FORMAT,
    KEY_RNG, KEY_STEP, KEY_TRAIN,
};
use crate::train::{StepStats, TrainConfig};
use crate::{bail, ensure};
use std::collections::HashMap;
use std::path::Path;

/// Saved activations of one block (as in `train::net`).
struct BlockActs {
    hn1: Vec<f32>,
    mean1: Vec<f32>,
    rstd1: Vec<f32>,
    qkv: Vec<f32>,
    probs: Vec<f32>,
    att: Vec<f32>,
    h_mid: Vec<f32>,
    hn2: Vec<f32>,
    mean2: Vec<f32>,
    rstd2: Vec<f32>,
    m_pre: Vec<f32>,
    m_act: Vec<f32>,
    /// The stream after the block; for the base, `Z_i(r_{i+1})` included.
    h_out: Vec<f32>,
}

/// Saved activations of one trunk.
struct TrunkActs {
    u: Vec<f32>,
    e_pre: Vec<f32>,
    e_act: Vec<f32>,
    h0: Vec<f32>,
    blocks: Vec<BlockActs>,
}

impl TrunkActs {
    fn new(c: &Config, batch: usize, steps: usize) -> TrunkActs {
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

/// One pre-norm block, the op order of `train::net`.
fn block_forward(p: &[f32], blk: BlockSlots, h_in: &[f32], a: &mut BlockActs, s: AttnShape) {
    let rows = s.batch * s.steps;
    ops::layer_norm_forward(p, blk.norm1, h_in, &mut a.hn1, &mut a.mean1, &mut a.rstd1);
    ops::linear_forward(p, blk.qkv, &a.hn1, &mut a.qkv, rows);
    ops::attention_forward(&a.qkv, &mut a.att, &mut a.probs, s);
    ops::linear_forward(p, blk.proj, &a.att, &mut a.h_mid, rows);
    simd::add_assign(&mut a.h_mid, h_in);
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
    simd::add_assign(&mut a.h_out, &a.h_mid);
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

pub const STATE_FORMAT: &str = "fdp-train-state/1";

/// Residual training of an FDP model: the base stays bit for bit as given.
pub struct FdpTrainer {
    cfg: TrainConfig,
    model: Fdp,
    ema: Vec<f32>,
    adam_m: Vec<f32>,
    adam_v: Vec<f32>,
    grads: Vec<f32>,
    decay: Vec<bool>,
    table: Vec<f32>,
    windows: Vec<f32>,
    shape: [usize; 3],
    step: u64,
    rng: Rng,
    ws: Workspace,
    batch: Batch,
    d_out: Vec<f32>,
}

impl FdpTrainer {
    /// A fresh residual (`Fdp::init` from `cfg.seed`, so every `Z_i` is zero
    /// and the composed model starts as `base`) over the frozen `base`,
    /// trained on `windows: [N, T, D]` normalised with `base.stats`.
    /// `cfg.hide` must be empty or name the same modalities as `hidden`.
    pub fn new(
        base: crate::model::Denoiser,
        hidden: &[String],
        residual: ResidualConfig,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<FdpTrainer> {
        let model = Fdp::init(base, hidden, residual, cfg.seed)?;
        Self::from_model(model, windows, shape, cfg)
    }

    /// Continues training the residual of an existing model from its
    /// weights (fresh optimiser state; the EMA starts equal to them).
    pub fn from_model(
        model: Fdp,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<FdpTrainer> {
        let ema = model.params.clone();
        let zeros = vec![0.0; model.params.len()];
        let rng = Rng::new(cfg.seed);
        let state = (ema, zeros.clone(), zeros, 0, rng);
        Self::assemble(model, windows, shape, cfg, state)
    }

    fn assemble(
        model: Fdp,
        windows: Vec<f32>,
        shape: [usize; 3],
        mut cfg: TrainConfig,
        (ema, adam_m, adam_v, step, rng): (Vec<f32>, Vec<f32>, Vec<f32>, u64, Rng),
    ) -> Result<FdpTrainer> {
        cfg.validate()?;
        let mut want = model.fdp.hidden.clone();
        let mut got = cfg.hide.clone();
        want.sort();
        got.sort();
        ensure!(
            got.is_empty() || got == want,
            "hide ({}) differs from the FDP's hidden modalities ({})",
            cfg.hide.join(","),
            model.fdp.hidden.join(",")
        );
        cfg.hide = model.fdp.hidden.clone();
        let c = &model.base.config;
        check_windows(c, &windows, shape)?;
        let [_, t, d] = shape;
        let rows = cfg.batch * t;
        let ws = Workspace::new(&model, cfg.batch, t);
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        let mut decay = vec![false; model.layout.len];
        for lin in model.layout.linears() {
            decay[lin.w..lin.w + lin.out * lin.inp].fill(true);
        }
        let len = model.params.len();
        let m_count = c.n_modalities();
        Ok(FdpTrainer {
            grads: vec![0.0; len],
            decay,
            table,
            windows,
            shape,
            step,
            rng,
            ws,
            batch: Batch::new(rows, d, m_count),
            d_out: vec![0.0; rows * d],
            cfg,
            model,
            ema,
            adam_m,
            adam_v,
        })
    }

    /// One optimiser step of the residual (randomness: `Batch::draw`; a
    /// fused base is refused at load, so no senses are dropped).
    pub fn step(&mut self) -> Result<StepStats> {
        let base = &self.model.base;
        let b = &mut self.batch;
        b.draw(
            &mut self.rng,
            &self.windows,
            self.shape,
            &self.cfg,
            &base.config,
            &base.schedule,
            None,
        )?;
        self.grads.fill(0.0);
        let loss = loss_and_grad(
            &self.model,
            &self.table,
            &mut self.ws,
            &b.x,
            &b.levels,
            &b.x0,
            &b.noise,
            &mut self.d_out,
            &mut self.grads,
        );
        optim::finish(
            &self.cfg,
            &mut self.step,
            loss,
            optim::OptState {
                params: &mut self.model.params,
                grads: &mut self.grads,
                adam_m: &mut self.adam_m,
                adam_v: &mut self.adam_v,
                ema: &mut self.ema,
                decay: &self.decay,
            },
        )
    }

    /// `steps` more steps, calling `progress` after each.
    pub fn train(&mut self, steps: u64, mut progress: impl FnMut(&StepStats)) -> Result<()> {
        for _ in 0..steps {
            let s = self.step()?;
            progress(&s);
        }
        Ok(())
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The model with the current (raw) residual weights.
    pub fn model(&self) -> &Fdp {
        &self.model
    }

    /// The model with the EMA of the residual weights, what `eval` and
    /// `sample` should use.
    pub fn ema_model(&self) -> Fdp {
        Fdp {
            params: self.ema.clone(),
            ..self.model.clone()
        }
    }

    /// Saves the whole state atomically: the base (`base.*`, as in
    /// `fdp/1`), the residual's weights, EMA and Adam moments, the step, the
    /// RNG and the training config.
    pub fn save(&self, path: &Path) -> Result<()> {
        let len = self.model.params.len();
        let mut list = tensors_of(&self.model.base, "base.");
        list.extend([
            (
                "params".to_string(),
                vec![len],
                Out::F32(&self.model.params),
            ),
            ("ema".to_string(), vec![len], Out::F32(&self.ema)),
            ("adam.m".to_string(), vec![len], Out::F32(&self.adam_m)),
            ("adam.v".to_string(), vec![len], Out::F32(&self.adam_v)),
        ]);
        let meta = HashMap::from([
            (KEY_FORMAT.to_string(), STATE_FORMAT.to_string()),
            (KEY_CONFIG.to_string(), self.model.config().to_json()),
            (KEY_TRAIN.to_string(), to_json(&self.cfg)),
            (KEY_STEP.to_string(), self.step.to_string()),
            (KEY_RNG.to_string(), to_json(&RngState::of(&self.rng))),
            (KEY_DATA.to_string(), to_json(&self.shape)),
        ]);
        tensors::write(path, &list, Some(meta))
    }

    /// Continues a run saved by `save` on the same windows, bit for bit.
    pub fn resume(path: &Path, windows: Vec<f32>, shape: [usize; 3]) -> Result<FdpTrainer> {
        let mut file = TensorFile::read(path)?;
        let p = file.path.clone();
        let format = meta_text(&file, KEY_FORMAT)?;
        ensure!(
            format == STATE_FORMAT,
            "{p}: format '{format}' is not an FDP training state ({STATE_FORMAT})"
        );
        let (config, fdp) = split_config(&file)?;
        let (_, _, layout) =
            Fdp::check(&config, &fdp).map_err(|e| Error::Msg(format!("{p}: {e}")))?;
        let cfg: TrainConfig = meta_json(&file, KEY_TRAIN)?;
        let rng: RngState = meta_json(&file, KEY_RNG)?;
        let saved: [usize; 3] = meta_json(&file, KEY_DATA)?;
        ensure!(
            saved == shape,
            "{p}: the run was trained on windows of shape {saved:?}, these are {shape:?}"
        );
        let step: u64 = meta_json(&file, KEY_STEP)?;
        let base = checkpoint::take_denoiser(&mut file, config, "base.")?;
        let len = layout.len;
        let mut take =
            |name: &str| -> Result<Vec<f32>> { Ok(file.take_f32(name, &[Some(len)])?.1) };
        let (params, ema, adam_m, adam_v) = (
            take("params")?,
            take("ema")?,
            take("adam.m")?,
            take("adam.v")?,
        );
        if let Some(extra) = file.remaining().first() {
            bail!("{p}: unexpected tensor '{extra}' in an FDP training state");
        }
        let model = Fdp::from_parts(base, fdp, params)?;
        Self::assemble(
            model,
            windows,
            shape,
            cfg,
            (ema, adam_m, adam_v, step, rng.rng()),
        )
    }
}
