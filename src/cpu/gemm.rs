//! `y += x · Wt` for the short, wide products of the denoiser (rows = B·T,
//! often 10), with Wt `[inp, out]` row-major. On AVX-512 a register-tiled
//! kernel streams each weight panel once per tile of rows, with no packing:
//! at 10 rows faer's general kernels spend their time on edge tiles
//! (measured 0.36 ms vs the 0.22 ms target for the *small* forward).
//! Taller products, and CPUs without AVX-512, go to faer.

use super::simd::{isa, Isa};
use super::team::Team;
use faer::{Accum, MatMut, MatRef, Par};

/// Columns per panel: four AVX-512 registers.
const PANEL: usize = 64;
/// Rows per register tile: 6 × 4 accumulators + 4 weights + 1 broadcast
/// fit the 32 vector registers.
const TILE: usize = 6;
/// Below this many multiply-adds a product stays on one thread.
const PAR_MIN_MACS: usize = 1 << 21;
/// The parallelism for a faer product of `macs` multiply-adds: one thread
/// below `PAR_MIN_MACS`, where splitting costs more than it saves.
pub fn par_for(macs: usize) -> Par {
    if macs >= PAR_MIN_MACS && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// Above this many rows faer's packed kernels are as fast or faster.
const SHORT_ROWS: usize = 48;

/// With a `team`, short products share their column panels between its two
/// threads.
pub fn gemm_add(
    x: &[f32],
    wt: &[f32],
    y: &mut [f32],
    rows: usize,
    inp: usize,
    out: usize,
    team: Option<&Team>,
) {
    debug_assert_eq!(x.len(), rows * inp);
    debug_assert_eq!(wt.len(), inp * out);
    debug_assert_eq!(y.len(), rows * out);
    let parallel = rows * inp * out >= PAR_MIN_MACS && rayon::current_num_threads() > 1;
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 && rows <= SHORT_ROWS {
        let panels = out.div_ceil(PANEL);
        let y_ptr = SendPtr(y.as_mut_ptr());
        let run = |p: usize| {
            let y_ptr = &y_ptr;
            // SAFETY: AVX-512 is present (checked by `isa`); every panel
            // writes only its own columns of y, and all indices stay inside
            // the slices whose lengths are asserted above.
            unsafe { avx512::panel(x, wt, y_ptr.0, rows, inp, out, p * PANEL) }
        };
        if let (Some(team), true) = (team, panels > 1) {
            team.run(panels, &run);
        } else if parallel {
            use rayon::prelude::*;
            (0..panels).into_par_iter().for_each(run);
        } else {
            (0..panels).for_each(run);
        }
        return;
    }
    let w = MatRef::from_row_major_slice(wt, inp, out);
    let x = MatRef::from_row_major_slice(x, rows, inp);
    let y = MatMut::from_row_major_slice_mut(y, rows, out);
    faer::linalg::matmul::matmul(y, Accum::Add, x, w, 1.0f32, par_for(rows * inp * out));
}

struct SendPtr(*mut f32);
// SAFETY: panels write disjoint columns; see `gemm_add`.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{PANEL, TILE};
    use std::arch::x86_64::*;

    /// Columns `c0 .. c0 + 64` (masked at the right edge) for all rows.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn panel(
        x: &[f32],
        wt: &[f32],
        y: *mut f32,
        rows: usize,
        inp: usize,
        out: usize,
        c0: usize,
    ) {
        let width = (out - c0).min(PANEL);
        let mut masks = [0u16; 4];
        for (v, m) in masks.iter_mut().enumerate() {
            let lanes = width.saturating_sub(16 * v).min(16);
            *m = if lanes == 16 {
                u16::MAX
            } else {
                (1u16 << lanes) - 1
            };
        }
        let mut r0 = 0;
        while r0 < rows {
            let rt = (rows - r0).min(TILE);
            match rt {
                6 => tile::<6>(x, wt, y, inp, out, c0, r0, &masks),
                5 => tile::<5>(x, wt, y, inp, out, c0, r0, &masks),
                4 => tile::<4>(x, wt, y, inp, out, c0, r0, &masks),
                3 => tile::<3>(x, wt, y, inp, out, c0, r0, &masks),
                2 => tile::<2>(x, wt, y, inp, out, c0, r0, &masks),
                _ => tile::<1>(x, wt, y, inp, out, c0, r0, &masks),
            }
            r0 += rt;
        }
    }

    /// R rows × 64 columns held in registers across the whole k loop.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize>(
        x: &[f32],
        wt: &[f32],
        y: *mut f32,
        inp: usize,
        out: usize,
        c0: usize,
        r0: usize,
        masks: &[u16; 4],
    ) {
        let mut acc = [[_mm512_setzero_ps(); 4]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            for (v, av) in a.iter_mut().enumerate() {
                *av = _mm512_maskz_loadu_ps(masks[v], y.add((r0 + r) * out + c0 + 16 * v));
            }
        }
        let xp = x.as_ptr().add(r0 * inp);
        let wp = wt.as_ptr().add(c0);
        for k in 0..inp {
            let wk = wp.add(k * out);
            let w = [
                _mm512_maskz_loadu_ps(masks[0], wk),
                _mm512_maskz_loadu_ps(masks[1], wk.add(16)),
                _mm512_maskz_loadu_ps(masks[2], wk.add(32)),
                _mm512_maskz_loadu_ps(masks[3], wk.add(48)),
            ];
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*xp.add(r * inp + k));
                for v in 0..4 {
                    a[v] = _mm512_fmadd_ps(xb, w[v], a[v]);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (v, av) in a.iter().enumerate() {
                _mm512_mask_storeu_ps(y.add((r0 + r) * out + c0 + 16 * v), masks[v], *av);
            }
        }
    }
}
