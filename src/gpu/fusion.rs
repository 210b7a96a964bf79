//! The fusion front-end (SPEC §9) on the device, for inference. Per sense,
//! the expert `f_m` and the projection `P_m` run through `matmul.wgsl` (the
//! expert's first layer reads the sense's span of `x` in place, the
//! projection writes the sense's slot of `z [R, S, a]`); the anchor
//! projection reads the anchor's span the same way. `fusion.wgsl` then
//! forms c̄, anchors (eq. 1), fuses over the present senses, interacts with
//! `c_{t−1}` and writes the fused tail of the token, which the embedding
//! reads beside the columns it gathers itself (`matmul.wgsl` `embed`). The
//! decoders `g_m` only feed `L_SSL`, a training loss, so they are not run
//! here.

use super::kernels::{ANCHOR, CONTEXT, FUSE};
use super::net::Io;
use super::params::FusionParams;
use super::{flags as fl, fold, Cols, Dispatch, Gpu};
use crate::bail;
use crate::config::Config;
use crate::error::Result;
use crate::fusion::{Fuse, Fusion, FusionSlots, Interaction};

/// The widest `a` the anchoring kernel keeps in workgroup memory, and the
/// widest fused feature (`S·a` for concat) the fuse kernel keeps
/// (`fusion.wgsl`, MAX_A and MAX_W).
const MAX_DIM: usize = 256;
const MAX_WIDTH: usize = 1024;

/// Refuses a fusion block wider than the kernels' workgroup arrays (checked
/// once, when the model is uploaded).
pub(crate) fn check(f: &Fusion) -> Result<()> {
    if f.dim() > MAX_DIM || f.width() > MAX_WIDTH {
        bail!(
            "fusion dim {} (fused width {}): the GPU kernels take dim ≤ {MAX_DIM} and width ≤ {MAX_WIDTH}; use --device cpu",
            f.dim(),
            f.width()
        );
    }
    Ok(())
}

/// Dispatches of the front-end: five matmuls per sense, the anchor
/// projection, and `context`, `anchor`, `fuse`.
pub(crate) fn dispatches(slots: &FusionSlots) -> usize {
    5 * slots.fusion.senses.len() + 4
}

/// Records the front-end for `batch` windows of `steps` of the plan's
/// inputs `io`, writing the fused columns of the tokens `u [B·T, D_in]`;
/// `sense_of` holds the modality index of every sense (`Fusion::senses`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn record(
    g: &Gpu,
    weights: &wgpu::Buffer,
    slots: &FusionSlots,
    cfg: &Config,
    io: &Io,
    sense_of: &wgpu::Buffer,
    batch: usize,
    steps: usize,
    u: &wgpu::Buffer,
) -> Result<Vec<Dispatch>> {
    let f = &slots.fusion;
    let rows = batch * steps;
    let (h, zl, a, s) = (f.spec.hidden, f.spec.latent, f.dim(), f.senses.len());
    let dx = cfg.feature_dim();
    g.check_size(
        &format!("the fusion front-end of {batch} windows"),
        (rows * (s * a).max(h) * 4) as u64,
    )?;
    let e1 = g.scratch("expert a", rows * h);
    let e2 = g.scratch("expert b", rows * h);
    let latent = g.scratch("latent", rows * zl);
    let z = g.scratch("z", rows * s * a);
    let c = g.scratch("c", rows * a);
    let cbar = g.scratch("cbar", batch * a);
    let dense = Cols::dense;
    let lin = |l: crate::model::Linear, flags, x: super::Side, y: super::Side| {
        g.matmul(weights, l, flags, rows, (0, steps), x, y)
    };
    let act = fl::BIAS | fl::GELU;
    let spans = cfg.spans();
    let mut out = Vec::with_capacity(dispatches(slots));
    for (si, &m) in f.senses.iter().enumerate() {
        let ex = &slots.experts[si];
        let span = Cols {
            off: spans[m].start,
            stride: dx,
        };
        out.push(lin(ex[0], act, (io.x, span), (&e1, dense(h))));
        out.push(lin(ex[1], act, (&e1, dense(h)), (&e2, dense(h))));
        out.push(lin(ex[2], act, (&e2, dense(h)), (&e1, dense(h))));
        out.push(lin(ex[3], fl::BIAS, (&e1, dense(h)), (&latent, dense(zl))));
        let slot = Cols {
            off: si * a,
            stride: s * a,
        };
        out.push(lin(
            slots.proj[si],
            fl::BIAS,
            (&latent, dense(zl)),
            (&z, slot),
        ));
    }
    let anchor_span = Cols {
        off: spans[f.anchor].start,
        stride: dx,
    };
    out.push(lin(
        slots.anchor,
        fl::BIAS,
        (io.x, anchor_span),
        (&c, dense(a)),
    ));
    let p = g.params(&params(f, cfg, rows, steps));
    let bufs = [
        io.step_table,
        io.codes,
        io.cond,
        sense_of,
        io.table,
        &c,
        &cbar,
        &z,
        u,
    ];
    out.push(g.dispatch_threads(CONTEXT, &p, &bufs, batch * a));
    out.push(g.dispatch(ANCHOR, &p, &bufs, fold(rows * s)));
    out.push(g.dispatch(FUSE, &p, &bufs, fold(rows)));
    Ok(out)
}

/// The parameter block of `fusion.wgsl`.
fn params(f: &Fusion, cfg: &Config, rows: usize, steps: usize) -> FusionParams {
    let din = f.token_dim(cfg);
    let e = cfg.level_embed_dim;
    let fuse = match f.spec.fuse {
        Fuse::Softmax => 0,
        Fuse::Mean => 1,
        Fuse::Max => 2,
        Fuse::Concat => 3,
    };
    let interaction = match f.spec.interaction {
        Interaction::Relaxed => 0,
        Interaction::Hard => 1,
        Interaction::Off => 2,
    };
    FusionParams {
        rows: rows as u32,
        steps: steps as u32,
        m: cfg.n_modalities() as u32,
        k: cfg.levels as u32,
        senses: f.senses.len() as u32,
        a: f.dim() as u32,
        anchor: f.anchor as u32,
        fuse,
        interaction,
        din: din as u32,
        u_off: (din - f.width() - e) as u32,
        e: e as u32,
    }
}
