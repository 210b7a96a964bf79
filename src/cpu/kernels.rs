//! Element-wise training kernels (GELU and LayerNorm, forward with saved
//! statistics and backward), compiled per ISA like the inference kernels in
//! `cpu::simd`, so the training step is not bound by scalar loops.

use crate::cpu::simd::{exp, isa, multiversion, Isa};

const GELU_C: f32 = 0.797_884_6; // sqrt(2/π)
const GELU_K: f32 = 0.044_715;

/// `y = gelu(x)`, out of place so the backward can read `x`: the
/// inference kernel on a copy, so training and inference compute the same
/// values.
pub fn gelu(x: &[f32], y: &mut [f32]) {
    y.copy_from_slice(x);
    crate::cpu::simd::gelu(y);
}

multiversion! {
    /// `dx += dy · gelu'(x)`. With `s = σ(2u)` (so `tanh u = 2s − 1`)
    /// gelu(x) = x·s and gelu'(x) = s + 2x·s(1 − s)·u'(x).
    pub fn gelu_backward(x: &[f32], dy: &[f32], dx: &mut [f32]) {
        for ((o, &g), &v) in dx.iter_mut().zip(dy).zip(x) {
            let u = GELU_C * (v + GELU_K * v * v * v);
            let s = 1.0 / (1.0 + exp(-2.0 * u));
            let du = GELU_C * (1.0 + 3.0 * GELU_K * v * v);
            *o += g * (s + 2.0 * v * s * (1.0 - s) * du);
        }
    }
}

multiversion! {
    /// LayerNorm over rows of width `w.len()` (eps 1e-5, biased variance,
    /// the two passes of the inference kernel), saving each row's mean and
    /// 1/σ for the backward.
    pub fn layer_norm(x: &[f32], w: &[f32], b: &[f32], y: &mut [f32], mean: &mut [f32], rstd: &mut [f32]) {
        let d = w.len();
        for (((xr, yr), mu), rs) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)).zip(mean.iter_mut()).zip(rstd.iter_mut()) {
            let m = xr.iter().sum::<f32>() / d as f32;
            let var = xr.iter().map(|v| (v - m) * (v - m)).sum::<f32>() / d as f32;
            let inv = 1.0 / (var + 1e-5).sqrt();
            for (((o, &v), &g), &bb) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *o = (v - m) * inv * g + bb;
            }
            *mu = m;
            *rs = inv;
        }
    }
}

multiversion! {
    /// LayerNorm backward: `dx += rstd·(ĝ − mean(ĝ) − x̂·mean(ĝ·x̂))` with
    /// `ĝ = dy·w`, and `dw += Σ dy·x̂`, `db += Σ dy` over rows, with
    /// `dwb = [dw | db]` (the layout keeps a norm's weight and bias adjacent).
    pub fn layer_norm_backward(x: &[f32], w: &[f32], mean: &[f32], rstd: &[f32], dy: &[f32], dx: &mut [f32], dwb: &mut [f32]) {
        let d = w.len();
        let inv_d = 1.0 / d as f32;
        let (dw, db) = dwb.split_at_mut(d);
        for ((((xr, dyr), dxr), &mu), &rs) in x.chunks_exact(d).zip(dy.chunks_exact(d)).zip(dx.chunks_exact_mut(d)).zip(mean).zip(rstd) {
            let mut s1 = 0.0f32;
            let mut s2 = 0.0f32;
            for ((&v, &g), &ww) in xr.iter().zip(dyr).zip(w) {
                let xh = (v - mu) * rs;
                let gh = g * ww;
                s1 += gh;
                s2 += gh * xh;
            }
            let (m1, m2) = (s1 * inv_d, s2 * inv_d);
            for (((((&v, &g), &ww), o), gw), gb) in xr.iter().zip(dyr).zip(w).zip(dxr.iter_mut()).zip(dw.iter_mut()).zip(db.iter_mut()) {
                let xh = (v - mu) * rs;
                *o += rs * (g * ww - m1 - xh * m2);
                *gw += g * xh;
                *gb += g;
            }
        }
    }
}

multiversion! {
    /// `acc[i] += Σ_rows y[row, i]` over rows of width `acc.len()`.
    pub fn sum_rows(y: &[f32], acc: &mut [f32]) {
        for row in y.chunks_exact(acc.len()) {
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
    }
}
