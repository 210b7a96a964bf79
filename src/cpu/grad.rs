//! One forward and one backward function per op of the denoiser (llm.c
//! style) on flat row-major buffers; rows = B·T. Parameters are read from a
//! flat buffer through the slots of `model::Layout`, and parameter gradients
//! are *accumulated* into a buffer of the same layout, so one zeroed gradient
//! buffer collects a whole step. Input gradients are accumulated too
//! (`d_in +=`, as llm.c does): the caller zeroes a buffer once and every path
//! into an activation adds its share.

use super::kernels;
use crate::cpu::simd;
use crate::model::{Linear, Norm};
use faer::{Accum, MatMut, MatRef};
use std::ops::Range;

use crate::cpu::gemm::par_for;

/// `y = x Wᵀ + b` for `x: [rows, inp]`, `y: [rows, out]`.
pub fn linear_forward(p: &[f32], lin: Linear, x: &[f32], y: &mut [f32], rows: usize) {
    let (inp, out) = (lin.inp, lin.out);
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(y.len(), rows * out);
    simd::fill_rows(y, &p[lin.b..lin.b + out]);
    // W is [out, inp] row-major, which is Wᵀ [inp, out] column-major: the
    // weights change every step, so pre-transposing them would not pay.
    let w = MatRef::from_column_major_slice(&p[lin.w..lin.w + out * inp], inp, out);
    let x = MatRef::from_row_major_slice(x, rows, inp);
    let y = MatMut::from_row_major_slice_mut(y, rows, out);
    faer::linalg::matmul::matmul(y, Accum::Add, x, w, 1.0f32, par_for(rows * inp * out));
}

/// Backward of `y = x Wᵀ + b`: `dW += dyᵀ x`, `db += Σ_rows dy` and, when
/// asked, `dx += dy W`.
pub fn linear_backward(
    p: &[f32],
    g: &mut [f32],
    lin: Linear,
    x: &[f32],
    dy: &[f32],
    dx: Option<&mut [f32]>,
    rows: usize,
) {
    let (inp, out) = (lin.inp, lin.out);
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(dy.len(), rows * out);
    let par = par_for(rows * inp * out);
    let dy_m = MatRef::from_row_major_slice(dy, rows, out);
    if let Some(dx) = dx {
        linear_backward_input(p, lin, dy, dx, rows);
    }
    let x_m = MatRef::from_row_major_slice(x, rows, inp);
    let dw = MatMut::from_row_major_slice_mut(&mut g[lin.w..lin.w + out * inp], out, inp);
    faer::linalg::matmul::matmul(dw, Accum::Add, dy_m.transpose(), x_m, 1.0f32, par);
    kernels::sum_rows(dy, &mut g[lin.b..lin.b + out]);
}

/// The input gradient of `y = x Wᵀ + b` alone, `dx += dy W`, for a frozen
/// linear whose parameters get no gradient.
pub fn linear_backward_input(p: &[f32], lin: Linear, dy: &[f32], dx: &mut [f32], rows: usize) {
    let (inp, out) = (lin.inp, lin.out);
    debug_assert_eq!(dy.len(), rows * out);
    debug_assert_eq!(dx.len(), rows * inp);
    let dy = MatRef::from_row_major_slice(dy, rows, out);
    let w = MatRef::from_row_major_slice(&p[lin.w..lin.w + out * inp], out, inp);
    let dx = MatMut::from_row_major_slice_mut(dx, rows, inp);
    faer::linalg::matmul::matmul(dx, Accum::Add, dy, w, 1.0f32, par_for(rows * inp * out));
}

/// LayerNorm (eps 1e-5, affine) over rows of width `norm.dim`, saving the
/// per-row mean and 1/σ.
pub fn layer_norm_forward(
    p: &[f32],
    norm: Norm,
    x: &[f32],
    y: &mut [f32],
    mean: &mut [f32],
    rstd: &mut [f32],
) {
    let d = norm.dim;
    kernels::layer_norm(
        x,
        &p[norm.w..norm.w + d],
        &p[norm.b..norm.b + d],
        y,
        mean,
        rstd,
    );
}

/// LayerNorm backward: `dx += …`, `dw += …`, `db += …`.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_backward(
    p: &[f32],
    g: &mut [f32],
    norm: Norm,
    x: &[f32],
    mean: &[f32],
    rstd: &[f32],
    dy: &[f32],
    dx: &mut [f32],
) {
    let d = norm.dim;
    // The layout puts a norm's bias right after its weight.
    debug_assert_eq!(norm.b, norm.w + d);
    kernels::layer_norm_backward(
        x,
        &p[norm.w..norm.w + d],
        mean,
        rstd,
        dy,
        dx,
        &mut g[norm.w..norm.w + 2 * d],
    );
}

/// tanh-GELU, `y = gelu(x)`.
pub fn gelu_forward(x: &[f32], y: &mut [f32]) {
    kernels::gelu(x, y);
}

/// GELU backward: `dx += dy · gelu'(x)` (`x` the forward input).
pub fn gelu_backward(x: &[f32], dy: &[f32], dx: &mut [f32]) {
    kernels::gelu_backward(x, dy, dx);
}

/// Shapes of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttnShape {
    pub batch: usize,
    pub steps: usize,
    pub d: usize,
    pub heads: usize,
}

impl AttnShape {
    /// Values of the saved probabilities, `[B, H, T, T]`.
    pub fn probs_len(&self) -> usize {
        self.batch * self.heads * self.steps * self.steps
    }
}

/// Batches at least this large split over threads (one sequence each).
const PAR_MIN_BATCH: usize = 8;

thread_local! {
    /// Each thread's scratch for one head's keys or values transposed
    /// (`simd::attend_scratch_len`).
    static TRANSPOSED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `out = softmax(q kᵀ / sqrt(d_head)) v` per head over `qkv: [B·T, 3d]`
/// (`[q | k | v]`, heads as contiguous `d_head` slices), saving the
/// probabilities `probs: [B, H, T, T]`. Training and inference share this
/// forward: training keeps the probabilities for the backward, inference
/// overwrites them block after block.
pub fn attention_forward(qkv: &[f32], out: &mut [f32], probs: &mut [f32], s: AttnShape) {
    let (t, d, heads) = (s.steps, s.d, s.heads);
    let run = |seq: &[f32], out: &mut [f32], pr: &mut [f32]| {
        TRANSPOSED.with_borrow_mut(|kt| {
            kt.resize(simd::attend_scratch_len(t, d, heads), 0.0);
            simd::attend(seq, out, pr, kt, t, d, heads);
        })
    };
    let per_p = heads * t * t;
    if s.batch >= PAR_MIN_BATCH && rayon::current_num_threads() > 1 {
        use rayon::prelude::*;
        out.par_chunks_mut(t * d)
            .zip(probs.par_chunks_mut(per_p))
            .zip(qkv.par_chunks(t * 3 * d))
            .for_each(|((o, pr), seq)| run(seq, o, pr));
    } else {
        for ((o, pr), seq) in out
            .chunks_mut(t * d)
            .zip(probs.chunks_mut(per_p))
            .zip(qkv.chunks(t * 3 * d))
        {
            run(seq, o, pr);
        }
    }
}

/// Attention backward: `dqkv += ∂/∂[q|k|v]` from `dout` and the saved
/// probabilities (`simd::attend_backward`, one sequence at a time).
/// `scratch` holds `probs.len()` values.
pub fn attention_backward(
    qkv: &[f32],
    probs: &[f32],
    dout: &[f32],
    dqkv: &mut [f32],
    scratch: &mut [f32],
    s: AttnShape,
) {
    let (t, d, heads) = (s.steps, s.d, s.heads);
    let run = |seq: &[f32], dob: &[f32], pb: &[f32], dseq: &mut [f32], ds: &mut [f32]| {
        TRANSPOSED.with_borrow_mut(|vt| {
            vt.resize(simd::attend_scratch_len(t, d, heads), 0.0);
            simd::attend_backward(seq, dob, pb, dseq, ds, vt, (t, d, heads));
        })
    };
    let per_p = heads * t * t;
    if s.batch >= PAR_MIN_BATCH && rayon::current_num_threads() > 1 {
        use rayon::prelude::*;
        dqkv.par_chunks_mut(t * 3 * d)
            .zip(scratch.par_chunks_mut(per_p))
            .zip(qkv.par_chunks(t * 3 * d))
            .zip(dout.par_chunks(t * d))
            .zip(probs.par_chunks(per_p))
            .for_each(|((((dq, ds), seq), dob), pb)| run(seq, dob, pb, dq, ds));
    } else {
        for ((((dq, ds), seq), dob), pb) in dqkv
            .chunks_mut(t * 3 * d)
            .zip(scratch.chunks_mut(per_p))
            .zip(qkv.chunks(t * 3 * d))
            .zip(dout.chunks(t * d))
            .zip(probs.chunks(per_p))
        {
            run(seq, dob, pb, dq, ds);
        }
    }
}

/// Level embedding and token fusion (SPEC §3.1–2): `u_t = concat_m [x_{t,m},
/// emb(L_{t,m})]` with `table: [K+1, E]` from `cpu::ops::level_embedding_table`.
/// No learnable parameters: the embedding is a fixed function of the level.
pub fn fusion_forward(
    table: &[f32],
    e: usize,
    spans: &[Range<usize>],
    x: &[f32],
    levels: &[u32],
    u: &mut [f32],
) {
    let dx: usize = spans.iter().map(|s| s.len()).sum();
    let m_count = spans.len();
    let din = dx + m_count * e;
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
            ur[at..at + e].copy_from_slice(&table[k * e..(k + 1) * e]);
            at += e;
        }
    }
}

/// Fusion backward: the `x` part of each token gradient is added to `dx`;
/// the level part has nothing to flow into (integer levels).
pub fn fusion_backward(e: usize, spans: &[Range<usize>], du: &[f32], dx: &mut [f32]) {
    let dxw: usize = spans.iter().map(|s| s.len()).sum();
    let din = dxw + spans.len() * e;
    for (ur, xr) in du.chunks_exact(din).zip(dx.chunks_exact_mut(dxw)) {
        let mut at = 0;
        for span in spans {
            let n = span.len();
            simd::add_assign(&mut xr[span.clone()], &ur[at..at + n]);
            at += n + e;
        }
    }
}

/// Learned positional embedding: `h[b, t] += pos[t]` over `h: [B, T, d]`.
pub fn pos_forward(pos: &[f32], h: &mut [f32], steps: usize, d: usize) {
    for seq in h.chunks_exact_mut(steps * d) {
        simd::add_assign(seq, &pos[..steps * d]);
    }
}

/// Positional backward: `dpos[t] += Σ_b dh[b, t]` (the stream gradient
/// passes through unchanged).
pub fn pos_backward(dh: &[f32], dpos: &mut [f32], steps: usize, d: usize) {
    kernels::sum_rows(dh, &mut dpos[..steps * d]);
}

/// Saved state of the head for its backward.
pub struct HeadCache<'a> {
    pub hn: &'a [f32],
    pub mean: &'a [f32],
    pub rstd: &'a [f32],
}

/// Head: `o = out(norm(h))`, saving the normalised rows in `hn`.
#[allow(clippy::too_many_arguments)]
pub fn head_forward(
    p: &[f32],
    norm: Norm,
    out: Linear,
    h: &[f32],
    hn: &mut [f32],
    mean: &mut [f32],
    rstd: &mut [f32],
    o: &mut [f32],
    rows: usize,
) {
    layer_norm_forward(p, norm, h, hn, mean, rstd);
    linear_forward(p, out, hn, o, rows);
}

/// Head backward: parameter gradients accumulated, `dh += ∂/∂h`; `dhn` is
/// `[rows, d]` of scratch (zeroed here).
#[allow(clippy::too_many_arguments)]
pub fn head_backward(
    p: &[f32],
    g: &mut [f32],
    norm: Norm,
    out: Linear,
    h: &[f32],
    cache: HeadCache<'_>,
    d_o: &[f32],
    dhn: &mut [f32],
    dh: &mut [f32],
    rows: usize,
) {
    dhn.fill(0.0);
    linear_backward(p, g, out, cache.hn, d_o, Some(dhn), rows);
    layer_norm_backward(p, g, norm, h, cache.mean, cache.rstd, dhn, dh);
}
