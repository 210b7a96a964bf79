//! The denoiser's operations on flat row-major buffers, one function per op
//! (llm.c style): linear through faer's gemm, LayerNorm, GELU, attention and
//! the level embedding. Shapes are passed explicitly; rows = B·T.

use super::simd;
use crate::model::{Linear, Norm};
use faer::{Accum, MatMut, MatRef, Par};

/// Below this many multiply-adds a matmul stays on one thread: splitting it
/// costs more than it saves.
const PAR_MIN_MACS: usize = 1 << 21;

fn par_for(macs: usize) -> Par {
    if macs >= PAR_MIN_MACS && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// `y (+)= x Wᵀ + b` for `x: [rows, inp]`, `y: [rows, out]`. With
/// `residual` the product is added to what `y` holds (a fused residual add).
pub fn linear(params: &[f32], lin: Linear, x: &[f32], y: &mut [f32], rows: usize, residual: bool) {
    let (inp, out) = (lin.inp, lin.out);
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(y.len(), rows * out);
    let bias = &params[lin.b..lin.b + out];
    if residual {
        simd::add_rows(y, bias);
    } else {
        simd::fill_rows(y, bias);
    }
    // W is [out, inp] row-major, which is Wᵀ [inp, out] column-major.
    let w = MatRef::from_column_major_slice(&params[lin.w..lin.w + out * inp], inp, out);
    let x = MatRef::from_row_major_slice(x, rows, inp);
    let y = MatMut::from_row_major_slice_mut(y, rows, out);
    faer::linalg::matmul::matmul(y, Accum::Add, x, w, 1.0f32, par_for(rows * inp * out));
}

pub fn layer_norm(params: &[f32], norm: Norm, x: &[f32], y: &mut [f32]) {
    let d = norm.dim;
    simd::layer_norm(
        x,
        &params[norm.w..norm.w + d],
        &params[norm.b..norm.b + d],
        y,
    );
}

pub fn gelu(x: &mut [f32]) {
    simd::gelu(x);
}

/// Bidirectional multi-head attention over `qkv: [B·T, 3d]` (`[q | k | v]`,
/// heads as contiguous slices of `d_head`) into `out: [B·T, d]`. `scores`
/// holds T·T values of scratch per batch element.
pub fn attention(
    qkv: &[f32],
    out: &mut [f32],
    batch: usize,
    steps: usize,
    d: usize,
    heads: usize,
    scores: &mut [f32],
) {
    let dh = d / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let per_seq = steps * 3 * d;
    let run = |b: usize, out: &mut [f32], s: &mut [f32]| {
        let seq = &qkv[b * per_seq..(b + 1) * per_seq];
        for h in 0..heads {
            for i in 0..steps {
                let q = &seq[i * 3 * d + h * dh..][..dh];
                let row = &mut s[i * steps..(i + 1) * steps];
                for (j, sj) in row.iter_mut().enumerate() {
                    let k = &seq[j * 3 * d + d + h * dh..][..dh];
                    *sj = dot(q, k) * scale;
                }
                simd::softmax(row);
                let o = &mut out[i * d + h * dh..][..dh];
                o.fill(0.0);
                for (j, &p) in row.iter().enumerate() {
                    let v = &seq[j * 3 * d + 2 * d + h * dh..][..dh];
                    for (a, &vv) in o.iter_mut().zip(v) {
                        *a += p * vv;
                    }
                }
            }
        }
    };
    let tt = steps * steps;
    if batch >= 8 && rayon::current_num_threads() > 1 {
        use rayon::prelude::*;
        out.par_chunks_mut(steps * d)
            .zip(scores.par_chunks_mut(tt))
            .enumerate()
            .for_each(|(b, (o, s))| run(b, o, s));
    } else {
        for (b, o) in out.chunks_mut(steps * d).enumerate() {
            run(b, o, &mut scores[..tt]);
        }
    }
}

#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Four partial sums let the compiler keep independent FMA chains.
    let mut acc = [0.0f32; 4];
    let chunks = a.len() / 4;
    for c in 0..chunks {
        for l in 0..4 {
            acc[l] += a[4 * c + l] * b[4 * c + l];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for i in 4 * chunks..a.len() {
        s += a[i] * b[i];
    }
    s
}

/// The sinusoidal level embedding of every level 0..=K, `[K+1, E]`:
/// `emb(k)[i] = sin(k·f_i)`, `emb(k)[E/2+i] = cos(k·f_i)`,
/// `f_i = exp(−ln(10000)·i/(E/2))`. The frequencies and the products k·f_i
/// are rounded to f32 exactly where diffusers' `get_timestep_embedding` rounds
/// them: at level 1000 one f32 ulp of the argument moves sin by 6e-5, far
/// more than the 1e-6 parity the golden files ask for.
pub fn level_embedding_table(k_levels: usize, e: usize) -> Vec<f32> {
    let half = e / 2;
    let c = -(10000f64.ln()) as f32;
    let freqs: Vec<f32> = (0..half)
        .map(|i| (((c * i as f32) / half as f32) as f64).exp() as f32)
        .collect();
    let mut table = vec![0.0f32; (k_levels + 1) * e];
    for (k, row) in table.chunks_exact_mut(e).enumerate() {
        for (i, &f) in freqs.iter().enumerate() {
            let arg = (k as f32 * f) as f64;
            row[i] = arg.sin() as f32;
            row[half + i] = arg.cos() as f32;
        }
    }
    table
}
