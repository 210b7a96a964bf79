//! The tokenizer's operations on flat row-major buffers, one forward and one
//! hand-written backward per op (llm.c style): linear through faer's gemm,
//! ReLU, LeakyReLU, max-pool over points and ConcatSquashLinear. Parameters
//! are read from `params` and their gradients accumulated (`+=`) into `grad`
//! at the same offsets; input gradients are accumulated too, so a value that
//! feeds two ops (the decoder context) sums both contributions.

use super::layout::{Csl, Lin};
use crate::cpu::simd;
use faer::{Accum, MatMut, MatRef};

/// LeakyReLU's negative slope between decoder layers (PyTorch's default,
/// Luo & Hu's `F.leaky_relu`).
pub const LEAKY_SLOPE: f32 = 0.01;

use crate::cpu::gemm::par_for;

/// `y = x Wᵀ + b` for `x: [rows, inp]`, `y: [rows, out]` (overwritten).
pub fn linear(params: &[f32], l: Lin, x: &[f32], y: &mut [f32], rows: usize) {
    let (inp, out) = (l.inp, l.out);
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(y.len(), rows * out);
    let accum = match l.b {
        Some(b) => {
            simd::fill_rows(y, &params[b..b + out]);
            Accum::Add
        }
        None => Accum::Replace,
    };
    // W is [out, inp] row-major, which is Wᵀ [inp, out] column-major.
    let w = MatRef::from_column_major_slice(&params[l.w..l.w + out * inp], inp, out);
    let x = MatRef::from_row_major_slice(x, rows, inp);
    let y = MatMut::from_row_major_slice_mut(y, rows, out);
    faer::linalg::matmul::matmul(y, accum, x, w, 1.0f32, par_for(rows * inp * out));
}

/// Backward of [`linear`]: `dW += dyᵀ x`, `db += Σ_rows dy` into `grad`, and
/// `dx += dy W` when `dx` is given.
pub fn linear_backward(
    params: &[f32],
    l: Lin,
    x: &[f32],
    dy: &[f32],
    rows: usize,
    grad: &mut [f32],
    dx: Option<&mut [f32]>,
) {
    let (inp, out) = (l.inp, l.out);
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(dy.len(), rows * out);
    let par = par_for(rows * inp * out);
    let dyr = MatRef::from_row_major_slice(dy, rows, out);
    if let Some(dx) = dx {
        debug_assert_eq!(dx.len(), rows * inp);
        let w = MatRef::from_row_major_slice(&params[l.w..l.w + out * inp], out, inp);
        let dx = MatMut::from_row_major_slice_mut(dx, rows, inp);
        faer::linalg::matmul::matmul(dx, Accum::Add, dyr, w, 1.0f32, par);
    }
    // dW [out, inp] row-major is dWᵀ = xᵀ dy [inp, out] column-major.
    let dw = MatMut::from_column_major_slice_mut(&mut grad[l.w..l.w + out * inp], inp, out);
    let xt = MatRef::from_row_major_slice(x, rows, inp).transpose();
    faer::linalg::matmul::matmul(dw, Accum::Add, xt, dyr, 1.0f32, par);
    if let Some(b) = l.b {
        let db = &mut grad[b..b + out];
        for row in dy.chunks_exact(out) {
            simd::add_assign(db, row);
        }
    }
}

/// In-place ReLU.
pub fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Backward of [`relu`] from its output `y`: `dy` is zeroed where `y ≤ 0`.
pub fn relu_backward(y: &[f32], dy: &mut [f32]) {
    for (d, &v) in dy.iter_mut().zip(y) {
        if v <= 0.0 {
            *d = 0.0;
        }
    }
}

/// In-place LeakyReLU with slope [`LEAKY_SLOPE`].
pub fn leaky_relu(x: &mut [f32]) {
    for v in x {
        if *v < 0.0 {
            *v *= LEAKY_SLOPE;
        }
    }
}

/// Backward of [`leaky_relu`] from its output `y`: a positive slope keeps the
/// sign, so the output tells which side the input was on.
pub fn leaky_relu_backward(y: &[f32], dy: &mut [f32]) {
    for (d, &v) in dy.iter_mut().zip(y) {
        if v < 0.0 {
            *d *= LEAKY_SLOPE;
        }
    }
}

/// Max over the `n` points of each cloud: `x: [batch, n, c]` → `y: [batch, c]`,
/// with `arg[b, c]` the point that won (the first one on ties, as
/// `torch.max`'s gradient routes to one element).
pub fn max_pool(x: &[f32], batch: usize, n: usize, c: usize, y: &mut [f32], arg: &mut [u32]) {
    debug_assert_eq!(x.len(), batch * n * c);
    for b in 0..batch {
        let yb = &mut y[b * c..(b + 1) * c];
        let ab = &mut arg[b * c..(b + 1) * c];
        yb.copy_from_slice(&x[b * n * c..b * n * c + c]);
        ab.fill(0);
        for p in 1..n {
            let row = &x[(b * n + p) * c..(b * n + p + 1) * c];
            for ((m, a), &v) in yb.iter_mut().zip(ab.iter_mut()).zip(row) {
                if v > *m {
                    *m = v;
                    *a = p as u32;
                }
            }
        }
    }
}

/// Backward of `max_pool(linear(x))`, the end of the per-point MLP: the pool
/// passes each cloud's gradient to one point per channel, so instead of a
/// dense `[batch·n, out]` gradient that is almost all zeros and two full
/// gemms, only the winning rows are touched: for channel `c` of cloud `b`
/// won by point `p`, `db[c] += g`, `dW[c, :] += g · x[b, p, :]` and
/// `dx[b, p, :] += g · W[c, :]`, with `g = dy[b, c]`. That is the same
/// gradient in `batch·out·inp` instead of `2·batch·n·out·inp` multiply-adds.
#[allow(clippy::too_many_arguments)]
pub fn linear_max_pool_backward(
    params: &[f32],
    l: Lin,
    x: &[f32],
    arg: &[u32],
    dy: &[f32],
    batch: usize,
    n: usize,
    grad: &mut [f32],
    mut dx: Option<&mut [f32]>,
) {
    let (inp, out) = (l.inp, l.out);
    debug_assert_eq!(x.len(), batch * n * inp);
    debug_assert_eq!(dy.len(), batch * out);
    for b in 0..batch {
        for c in 0..out {
            let g = dy[b * out + c];
            let row = b * n + arg[b * out + c] as usize;
            if let Some(bo) = l.b {
                grad[bo + c] += g;
            }
            let xr = &x[row * inp..(row + 1) * inp];
            for (dw, &xv) in grad[l.w + c * inp..l.w + (c + 1) * inp].iter_mut().zip(xr) {
                *dw += g * xv;
            }
            if let Some(dx) = dx.as_deref_mut() {
                let w = &params[l.w + c * inp..l.w + (c + 1) * inp];
                for (d, &wv) in dx[row * inp..(row + 1) * inp].iter_mut().zip(w) {
                    *d += g * wv;
                }
            }
        }
    }
}

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// What the backward of [`concat_squash`] needs from its forward.
pub struct CslSaved {
    /// `lin(x)`, `[batch·n, out]`.
    pub l: Vec<f32>,
    /// `sigmoid(gate(ctx))`, `[batch, out]`.
    pub gate: Vec<f32>,
}

/// `y = lin(x) · sigmoid(gate(ctx)) + hyper(ctx)` for points `x: [batch, n, inp]`
/// and one context row per cloud, `ctx: [batch, ctx_dim]`, broadcast over its
/// points; `y: [batch, n, out]` is overwritten.
pub fn concat_squash(
    params: &[f32],
    c: Csl,
    x: &[f32],
    ctx: &[f32],
    batch: usize,
    n: usize,
    y: &mut [f32],
) -> CslSaved {
    let out = c.lin.out;
    let mut l = vec![0.0; batch * n * out];
    linear(params, c.lin, x, &mut l, batch * n);
    let mut gate = vec![0.0; batch * out];
    linear(params, c.gate, ctx, &mut gate, batch);
    for g in gate.iter_mut() {
        *g = sigmoid(*g);
    }
    let mut hyper = vec![0.0; batch * out];
    linear(params, c.hyper, ctx, &mut hyper, batch);
    for b in 0..batch {
        let g = &gate[b * out..(b + 1) * out];
        let h = &hyper[b * out..(b + 1) * out];
        let rows = b * n * out..(b + 1) * n * out;
        for (yr, lr) in y[rows.clone()]
            .chunks_exact_mut(out)
            .zip(l[rows].chunks_exact(out))
        {
            for (((yv, &lv), &gv), &hv) in yr.iter_mut().zip(lr).zip(g).zip(h) {
                *yv = lv * gv + hv;
            }
        }
    }
    CslSaved { l, gate }
}

/// Backward of [`concat_squash`]: parameter gradients into `grad`, `dx +=`
/// when given, and `dctx +=` (both the gate and the hyper path).
#[allow(clippy::too_many_arguments)]
pub fn concat_squash_backward(
    params: &[f32],
    c: Csl,
    x: &[f32],
    ctx: &[f32],
    saved: &CslSaved,
    dy: &[f32],
    batch: usize,
    n: usize,
    grad: &mut [f32],
    dx: Option<&mut [f32]>,
    dctx: &mut [f32],
) {
    let out = c.lin.out;
    let mut dl = vec![0.0; batch * n * out];
    // Per cloud: d gate_pre = Σ_points dy·l · g(1−g), d hyper = Σ_points dy.
    let mut dgate = vec![0.0; batch * out];
    let mut dhyper = vec![0.0; batch * out];
    for b in 0..batch {
        let g = &saved.gate[b * out..(b + 1) * out];
        let dg = &mut dgate[b * out..(b + 1) * out];
        let dh = &mut dhyper[b * out..(b + 1) * out];
        let rows = b * n * out..(b + 1) * n * out;
        for ((dlr, dyr), lr) in dl[rows.clone()]
            .chunks_exact_mut(out)
            .zip(dy[rows.clone()].chunks_exact(out))
            .zip(saved.l[rows].chunks_exact(out))
        {
            for o in 0..out {
                dlr[o] = dyr[o] * g[o];
                dg[o] += dyr[o] * lr[o];
                dh[o] += dyr[o];
            }
        }
        for (d, &gv) in dg.iter_mut().zip(g) {
            *d *= gv * (1.0 - gv);
        }
    }
    linear_backward(params, c.lin, x, &dl, batch * n, grad, dx);
    linear_backward(params, c.gate, ctx, &dgate, batch, grad, Some(&mut *dctx));
    linear_backward(params, c.hyper, ctx, &dhyper, batch, grad, Some(dctx));
}
