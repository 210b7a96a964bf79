//! Each kernel on its own: upload the inputs, keep the caller's initial
//! output contents (poison, or the residual stream), run one dispatch and
//! read the outputs back. The denoiser records the same kernels with the
//! same parameter blocks; these entry points exist so every kernel can be
//! checked against the CPU reference in isolation (`tests/gpu_kernels.rs`).
//! A prologue or epilogue of the product (the token gather, the DDIM step)
//! is read on its own through an identity product, which is exact.

use super::kernels::{KernelRef, Slot, ACCUMULATE, ATTENTION, DDIM, EMBED, KL, MATMUL, NOISE};
use super::net::{column_map, DenoiserNet, Io};
use super::params::{level_table, JobParams, MatmulParams, Mirror, StepCoeffs};
use super::tables::{feature_modality, span_table};
use super::{flags, fold, matmul_groups, Cols, Gpu};
use crate::anomaly::Scoring;
use crate::config::Config;
use crate::error::Result;
use crate::model::{Denoiser, Linear, Norm};
use crate::{bail, ensure};

pub use super::params::Jobs;

/// One binding after the parameter block of a single-dispatch run.
enum Arg<'a> {
    Step(StepCoeffs),
    F32(&'a [f32]),
    U32(&'a [u32]),
    OutF32(&'a mut [f32]),
    OutU32(&'a mut [u32]),
}

fn run<P: Mirror>(
    gpu: &Gpu,
    kernel: KernelRef<P>,
    params: &P,
    args: &mut [Arg],
    groups: (u32, u32),
) -> Result<()> {
    let slots = kernel.def().slots;
    ensure!(
        slots.len() == args.len(),
        "kernel takes {} bindings, got {}",
        slots.len(),
        args.len()
    );
    for (a, s) in args.iter().zip(slots) {
        let ok = match a {
            Arg::Step(_) => *s == Slot::Step,
            Arg::F32(_) | Arg::U32(_) => *s == Slot::Read,
            Arg::OutF32(_) | Arg::OutU32(_) => *s == Slot::Write,
        };
        ensure!(ok, "binding kinds do not match the kernel");
    }
    let params = gpu.params(params);
    let buffers: Vec<wgpu::Buffer> = args
        .iter()
        .map(|a| match a {
            Arg::Step(s) => gpu.uniform("step", s),
            Arg::F32(v) => gpu.upload("in", bytemuck::cast_slice(v)),
            Arg::U32(v) => gpu.upload("in", bytemuck::cast_slice(v)),
            Arg::OutF32(v) => gpu.upload("out", bytemuck::cast_slice(v)),
            Arg::OutU32(v) => gpu.upload("out", bytemuck::cast_slice(v)),
        })
        .collect();
    let refs: Vec<&wgpu::Buffer> = buffers.iter().collect();
    let d = gpu.dispatch(kernel, &params, &refs, groups);
    let mut enc = gpu.encoder();
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        gpu.record(&mut pass, std::slice::from_ref(&d), 0);
    }
    gpu.queue.submit([enc.finish()]);
    for (a, b) in args.iter_mut().zip(&buffers) {
        let bytes = match a {
            Arg::OutF32(v) => v.len() * 4,
            Arg::OutU32(v) => v.len() * 4,
            _ => continue,
        };
        let staging = gpu.staging(bytes as u64);
        let data = gpu.finish_and_read(gpu.encoder(), b, &staging, bytes as u64)?;
        match a {
            Arg::OutF32(v) => v.copy_from_slice(bytemuck::cast_slice(&data)),
            Arg::OutU32(v) => v.copy_from_slice(bytemuck::cast_slice(&data)),
            _ => unreachable!("only outputs are read"),
        }
    }
    Ok(())
}

/// `matmul.wgsl`: `y (+)= act(x Wᵀ + b) (+ pos)` with the `epilogue` flags;
/// `pos` is (offset of `[T, out]` in `params`, T). `y` holds the initial
/// contents (the residual stream, or poison) and receives the result.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    gpu: &Gpu,
    params: &[f32],
    lin: Linear,
    x: &[f32],
    rows: usize,
    flags: u32,
    pos: Option<(usize, usize)>,
    y: &mut [f32],
) -> Result<()> {
    let (xc, yc) = (Cols::dense(lin.inp), Cols::dense(lin.out));
    linear_cols(gpu, params, lin, (x, xc), rows, flags, pos, (y, yc))
}

/// `linear` on column ranges of wider rows: row r of the product reads
/// `x[xc.off + r·xc.stride ..][..inp]` and writes `y[yc.off + r·yc.stride ..][..out]`;
/// the other values of `y` keep their contents.
#[allow(clippy::too_many_arguments)]
pub fn linear_cols(
    gpu: &Gpu,
    params: &[f32],
    lin: Linear,
    (x, xc): (&[f32], Cols),
    rows: usize,
    flags: u32,
    pos: Option<(usize, usize)>,
    (y, yc): (&mut [f32], Cols),
) -> Result<()> {
    let fits = |c: Cols, width: usize, len: usize| {
        rows == 0 || (c.off + width <= c.stride && c.off + (rows - 1) * c.stride + width <= len)
    };
    ensure!(
        fits(xc, lin.inp, x.len()) && fits(yc, lin.out, y.len()),
        "linear: x or y has the wrong size"
    );
    let p = MatmulParams::new(rows, lin, flags, pos.unwrap_or((0, 1)), xc, yc);
    run(
        gpu,
        MATMUL,
        &p,
        &mut [Arg::F32(params), Arg::F32(x), Arg::OutF32(y)],
        matmul_groups(rows, lin.out),
    )
}

/// `matmul.wgsl` with the NORM prologue: `y (+)= act(norm(x) Wᵀ + b)` over
/// whole rows (`norm.dim` is `lin.inp`), the other flags as `linear`.
#[allow(clippy::too_many_arguments)]
pub fn normed_linear(
    gpu: &Gpu,
    params: &[f32],
    norm: Norm,
    lin: Linear,
    x: &[f32],
    rows: usize,
    flags: u32,
    y: &mut [f32],
) -> Result<()> {
    ensure!(
        norm.dim == lin.inp && x.len() == rows * lin.inp && y.len() == rows * lin.out,
        "normed_linear: x, y or the norm has the wrong size"
    );
    let p = MatmulParams::new(
        rows,
        lin,
        flags,
        (0, 1),
        Cols::dense(lin.inp),
        Cols::dense(lin.out),
    )
    .normed(norm);
    run(
        gpu,
        MATMUL,
        &p,
        &mut [Arg::F32(params), Arg::F32(x), Arg::OutF32(y)],
        matmul_groups(rows, lin.out),
    )
}

/// `matmul.wgsl` `attention`: `qkv = norm(h) Wᵀ + b` for `lin` (`d → 3d`)
/// over `h [B·T, d]`, then the attention of `heads` heads. `qkv [B·T, 3d]`
/// receives k and v in their columns and the attention output in the q
/// columns.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    gpu: &Gpu,
    params: &[f32],
    norm: Norm,
    lin: Linear,
    h: &[f32],
    batch: usize,
    steps: usize,
    heads: usize,
    qkv: &mut [f32],
) -> Result<()> {
    ensure!(
        steps <= super::MAX_STEPS,
        "attention: at most {} steps",
        super::MAX_STEPS
    );
    let (rows, d) = (batch * steps, lin.inp);
    ensure!(
        steps >= 1
            && heads >= 1
            && d.is_multiple_of(heads)
            && lin.out == 3 * d
            && norm.dim == d
            && h.len() == rows * d
            && qkv.len() == rows * 3 * d,
        "attention: bad shapes"
    );
    let p = MatmulParams::new(
        rows,
        lin,
        flags::BIAS,
        (0, 1),
        Cols::dense(d),
        Cols::dense(3 * d),
    )
    .normed(norm)
    .attention(steps, heads);
    run(
        gpu,
        ATTENTION,
        &p,
        &mut [Arg::F32(params), Arg::F32(h), Arg::OutF32(qkv)],
        fold(p.attention_groups()),
    )
}

/// `W = I` of `n × n` and a zero bias, as a flat buffer and its `Linear`:
/// a product that passes its input through exactly (each output is one
/// `fma` with 1 and zeros), so the prologues and epilogues of
/// `matmul.wgsl` can be read on their own.
fn identity(n: usize) -> (Vec<f32>, Linear) {
    let mut w = vec![0.0; n * n + n];
    for i in 0..n {
        w[i * n + i] = 1.0;
    }
    let lin = Linear {
        w: 0,
        b: n * n,
        out: n,
        inp: n,
    };
    (w, lin)
}

/// Refuses windows, blocks or levels the token gather cannot take.
fn check_tokens(
    cfg: &Config,
    table: &[f32],
    x: &[f32],
    codes: &[u32],
    cond: &[u32],
    target_level: u32,
) -> Result<usize> {
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let rows = x.len() / dx;
    ensure!(
        x.len() == rows * dx && codes.len() == rows * m && cond.len() == rows * m,
        "tokens: bad shapes"
    );
    ensure!(
        table.len() == (cfg.levels + 1) * cfg.level_embed_dim,
        "tokens: the table is not [K+1, E]"
    );
    if codes.iter().any(|&c| c > 2)
        || cond
            .iter()
            .chain([&target_level])
            .any(|&l| l as usize > cfg.levels)
    {
        bail!("tokens: a block code or level is out of range");
    }
    Ok(rows)
}

/// `matmul.wgsl` `embed`: `y = act(u Wᵀ + b)` for `lin` (`D_in → out`)
/// over the tokens `u [rows, D_in]` of `x [rows, D]`, gathered with the
/// levels given by block `codes` (condition levels `cond`, targets at
/// `target_level`, discards at K) and the embedding `table [K+1, E]`.
#[allow(clippy::too_many_arguments)]
pub fn embed(
    gpu: &Gpu,
    cfg: &Config,
    params: &[f32],
    lin: Linear,
    flags: u32,
    table: &[f32],
    x: &[f32],
    codes: &[u32],
    cond: &[u32],
    target_level: u32,
    y: &mut [f32],
) -> Result<()> {
    let rows = check_tokens(cfg, table, x, codes, cond, target_level)?;
    let din = cfg.token_dim();
    ensure!(
        lin.inp == din && y.len() == rows * lin.out,
        "embed: the product is not D_in → out over the rows"
    );
    let p = MatmulParams::new(
        rows,
        lin,
        flags,
        (0, 1),
        Cols::dense(din),
        Cols::dense(lin.out),
    )
    .tokens(cfg);
    let colmap: Vec<u32> = column_map(cfg, &vec![false; cfg.n_modalities()]).concat();
    let mut args = [
        Arg::F32(params),
        Arg::F32(&[0.0; 4]),
        Arg::OutF32(y),
        Arg::Step(StepCoeffs::at_level(target_level)),
        Arg::U32(codes),
        Arg::U32(cond),
        Arg::U32(&colmap),
        Arg::F32(table),
        Arg::F32(x),
    ];
    run(gpu, EMBED, &p, &mut args, matmul_groups(rows, lin.out))
}

/// The tokens `u [rows, D_in]` as `embed` gathers them, read out through
/// an identity product (exact).
#[allow(clippy::too_many_arguments)]
pub fn assemble(
    gpu: &Gpu,
    cfg: &Config,
    table: &[f32],
    x: &[f32],
    codes: &[u32],
    cond: &[u32],
    target_level: u32,
    u: &mut [f32],
) -> Result<()> {
    let (eye, lin) = identity(cfg.token_dim());
    embed(
        gpu,
        cfg,
        &eye,
        lin,
        0,
        table,
        x,
        codes,
        cond,
        target_level,
        u,
    )
}

/// `matmul.wgsl` `ddim`: one DDIM step of the target entries of
/// `cur [rows, D]` (in place) given the head output `o` and, when
/// `step.sigma > 0`, `z`; `o` goes through an identity product, so the
/// epilogue sees it exactly.
#[allow(clippy::too_many_arguments)]
pub fn ddim(
    gpu: &Gpu,
    cfg: &Config,
    step: StepCoeffs,
    clip: Option<f32>,
    codes: &[u32],
    o: &[f32],
    z: &[f32],
    cur: &mut [f32],
) -> Result<()> {
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let n = cur.len();
    ensure!(
        n.is_multiple_of(dx) && codes.len() == n / dx * m && o.len() == n,
        "ddim: bad shapes"
    );
    ensure!(
        step.sigma <= 0.0 || z.len() >= step.z_off as usize + n,
        "ddim: z is too short"
    );
    let rows = n / dx;
    let (eye, lin) = identity(dx);
    let p =
        MatmulParams::new(rows, lin, 0, (0, 1), Cols::dense(dx), Cols::dense(dx)).ddim(cfg, clip);
    let fm = feature_modality(cfg);
    let mut args = [
        Arg::F32(&eye),
        Arg::F32(o),
        Arg::OutF32(cur),
        Arg::Step(step),
        Arg::U32(codes),
        Arg::U32(&fm),
        Arg::F32(z),
    ];
    run(gpu, DDIM, &p, &mut args, matmul_groups(rows, dx))
}

/// `noise.wgsl`: the corrupted windows `xn [W, T, D]` and their level
/// matrix `cond [W, T, M]` from clean `x0` and `eps` (`[B, T, D]`).
#[allow(clippy::too_many_arguments)]
pub fn noise(
    gpu: &Gpu,
    cfg: &Config,
    abar: &[f32],
    steps: usize,
    jobs: Jobs,
    levels: &[(u32, f32)],
    x0: &[f32],
    eps: &[f32],
    xn: &mut [f32],
    cond: &mut [u32],
) -> Result<()> {
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    ensure!(
        x0.len() == jobs.batch * steps * dx && eps.len() == x0.len(),
        "noise: bad shapes"
    );
    ensure!(
        xn.len() == jobs.windows * steps * dx && cond.len() == jobs.windows * steps * m,
        "noise: bad output shapes"
    );
    ensure!(
        levels.iter().all(|&(l, _)| (l as usize) < abar.len()),
        "noise: level outside the schedule"
    );
    let p = JobParams::new(cfg, steps, jobs, levels.len());
    let lv = level_table(levels);
    let fm = feature_modality(cfg);
    let groups = gpu.threads(NOISE, xn.len());
    let mut args = [
        Arg::F32(abar),
        Arg::U32(bytemuck::cast_slice(&lv)),
        Arg::U32(&fm),
        Arg::F32(x0),
        Arg::F32(eps),
        Arg::OutF32(xn),
        Arg::OutU32(cond),
    ];
    run(gpu, NOISE, &p, &mut args, groups)
}

/// `kl.wgsl` `kl`: the weighted KL terms of a chunk's jobs into
/// `contrib [|I|, B, T, M]` (other slots keep their contents).
#[allow(clippy::too_many_arguments)]
pub fn kl(
    gpu: &Gpu,
    cfg: &Config,
    abar: &[f32],
    steps: usize,
    jobs: Jobs,
    levels: &[(u32, f32)],
    xn: &[f32],
    o: &[f32],
    eps: &[f32],
    contrib: &mut [f32],
) -> Result<()> {
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    ensure!(
        xn.len() == jobs.windows * steps * dx
            && o.len() == xn.len()
            && eps.len() == jobs.batch * steps * dx,
        "kl: bad shapes"
    );
    ensure!(
        contrib.len() == levels.len() * jobs.batch * steps * m,
        "kl: contrib is not [|I|, B, T, M]"
    );
    let p = JobParams::new(cfg, steps, jobs, levels.len());
    let lv = level_table(levels);
    let sp: Vec<u32> = span_table(cfg).concat();
    let per = if jobs.scoring.is_sweep() {
        1
    } else {
        steps * m
    };
    let groups = gpu.threads(KL, jobs.windows * per);
    let mut score = [0f32; 4];
    let mut args = [
        Arg::F32(abar),
        Arg::U32(bytemuck::cast_slice(&lv)),
        Arg::U32(&sp),
        Arg::F32(xn),
        Arg::F32(o),
        Arg::F32(eps),
        Arg::OutF32(contrib),
        Arg::OutF32(&mut score),
    ];
    run(gpu, KL, &p, &mut args, groups)
}

/// `kl.wgsl` `accumulate`: `score [B, T, M] += Σ_l contrib[l]`.
pub fn accumulate(
    gpu: &Gpu,
    cfg: &Config,
    steps: usize,
    batch: usize,
    n_levels: usize,
    contrib: &[f32],
    score: &mut [f32],
) -> Result<()> {
    let m = cfg.n_modalities();
    ensure!(
        contrib.len() == n_levels * batch * steps * m && score.len() == batch * steps * m,
        "accumulate: bad shapes"
    );
    let jobs = Jobs {
        windows: 0,
        batch,
        scoring: Scoring::Sweep,
        job0: 0,
        jobs: 0,
    };
    let p = JobParams::new(cfg, steps, jobs, n_levels);
    let mut contrib = contrib.to_vec();
    let empty = [0f32; 4];
    let empty_u = [0u32; 4];
    let groups = gpu.threads(ACCUMULATE, score.len());
    let mut args = [
        Arg::F32(&empty),
        Arg::U32(&empty_u),
        Arg::U32(&empty_u),
        Arg::F32(&empty),
        Arg::F32(&empty),
        Arg::F32(&empty),
        Arg::OutF32(&mut contrib),
        Arg::OutF32(score),
    ];
    run(gpu, ACCUMULATE, &p, &mut args, groups)
}

/// The tokens `u [B·T, D_in]` of `model` for `x [B, T, D]` at `levels`
/// (every entry a condition at its level): for a fused model the fusion
/// front-end, recorded exactly as the engine records it, then the gather of
/// the embedding's fc1 (`embed`), read out through an identity product.
/// `u` holds the initial contents (poison) and receives the result.
pub fn tokens(
    gpu: &Gpu,
    model: &Denoiser,
    x: &[f32],
    levels: &[u32],
    batch: usize,
    steps: usize,
    u: &mut [f32],
) -> Result<()> {
    let c = &model.config;
    let (rows, din) = (batch * steps, c.token_dim());
    ensure!(
        x.len() == rows * c.feature_dim()
            && levels.len() == rows * c.n_modalities()
            && u.len() == rows * din,
        "tokens: bad shapes"
    );
    ensure!(
        levels.iter().all(|&l| l as usize <= c.levels),
        "tokens: a level is out of range"
    );
    let net = DenoiserNet::new(gpu, model)?;
    let table = crate::cpu::ops::level_embedding_table(c.levels, c.level_embed_dim);
    let x_buf = gpu.upload("x", bytemuck::cast_slice(x));
    let codes = gpu.upload("codes", bytemuck::cast_slice(&vec![0u32; levels.len()]));
    let cond = gpu.upload("cond", bytemuck::cast_slice(levels));
    let step = gpu.uniform("step", &StepCoeffs::default());
    let table = gpu.upload("table", bytemuck::cast_slice(&table));
    let unused = gpu.scratch("out", 4);
    let u_buf = gpu.upload("u", bytemuck::cast_slice(u));
    let io = Io {
        x: &x_buf,
        codes: &codes,
        cond: &cond,
        step_table: &step,
        out: &unused,
        table: &table,
    };
    let (mut dispatches, written) = net.front(gpu, model, &io, batch, steps)?;
    let (eye, lin) = identity(din);
    let eye = gpu.upload("identity", bytemuck::cast_slice(&eye));
    let p = MatmulParams::new(rows, lin, 0, (0, 1), Cols::dense(din), Cols::dense(din));
    dispatches.push(
        net.tokens(model, &io, &written)
            .product(gpu, &eye, &p, &u_buf),
    );
    let mut enc = gpu.encoder();
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        gpu.record(&mut pass, &dispatches, 0);
    }
    let bytes = (u.len() * 4) as u64;
    let data = gpu.finish_and_read(enc, &u_buf, &gpu.staging(bytes), bytes)?;
    u.copy_from_slice(bytemuck::cast_slice(&data));
    Ok(())
}
