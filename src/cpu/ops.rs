//! The denoiser's operations on flat row-major buffers, one function per op
//! (llm.c style): linear through faer's gemm, LayerNorm, GELU, attention and
//! the level embedding. Shapes are passed explicitly; rows = B·T.

use super::gemm::{Packed, Precision};
use super::simd;
use crate::error::Result;
use crate::model::{Linear, Norm};
use std::collections::HashMap;

/// `y (+)= x Wᵀ + b` for `x: [rows, inp]`, `y: [rows, out]`, with `w` the
/// weight packed once at load, so no kernel packs it per call (packing was
/// 45% of the forward at B·T = 10 rows). With `residual` the product is
/// added to what `y` holds.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    params: &[f32],
    w: &Packed,
    lin: Linear,
    x: &[f32],
    y: &mut [f32],
    rows: usize,
    residual: bool,
    team: Option<&super::team::Team>,
) {
    let (inp, out) = (lin.inp, lin.out);
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(y.len(), rows * out);
    debug_assert_eq!((w.inp(), w.out()), (inp, out));
    let bias = &params[lin.b..lin.b + out];
    if residual {
        simd::add_rows(y, bias);
    } else {
        simd::fill_rows(y, bias);
    }
    super::gemm::gemm_add(x, w, y, rows, team);
}

/// Every linear's weight in `precision`, packed for this CPU's kernels and
/// keyed by weight offset.
pub fn packed_weights(
    params: &[f32],
    linears: &[Linear],
    precision: Precision,
) -> Result<HashMap<usize, Packed>> {
    linears
        .iter()
        .map(|l| {
            let w = &params[l.w..l.w + l.out * l.inp];
            Ok((l.w, Packed::with(precision, w, l.inp, l.out)?))
        })
        .collect()
}

/// Element-wise work above this many values is split across the thread
/// pool (at B = 60 a GELU pass is 300k values; at B = 1 it is 5k).
const PAR_MIN_VALUES: usize = 1 << 16;

/// Rows of `width` per parallel chunk, so every chunk holds whole rows.
fn chunk_rows(len: usize, width: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    (len / width).div_ceil(threads).max(1) * width
}

pub fn layer_norm(params: &[f32], norm: Norm, x: &[f32], y: &mut [f32]) {
    let d = norm.dim;
    let (w, b) = (&params[norm.w..norm.w + d], &params[norm.b..norm.b + d]);
    if x.len() >= PAR_MIN_VALUES && rayon::current_num_threads() > 1 {
        use rayon::prelude::*;
        let chunk = chunk_rows(x.len(), d);
        x.par_chunks(chunk)
            .zip(y.par_chunks_mut(chunk))
            .for_each(|(xc, yc)| simd::layer_norm(xc, w, b, yc));
    } else {
        simd::layer_norm(x, w, b, y);
    }
}

pub fn gelu(x: &mut [f32]) {
    if x.len() >= PAR_MIN_VALUES && rayon::current_num_threads() > 1 {
        use rayon::prelude::*;
        let chunk = x.len().div_ceil(rayon::current_num_threads());
        x.par_chunks_mut(chunk).for_each(simd::gelu);
    } else {
        simd::gelu(x);
    }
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
