//! `y += x · Wt` for the short, wide products of the denoiser (rows = B·T,
//! often 10), with Wt `[inp, out]` row-major. On AVX-512 and on AVX2 a
//! register-tiled kernel streams each weight panel once per tile of rows,
//! with no packing: at 10 rows faer's general kernels spend their time on
//! edge tiles (measured 0.36 ms vs the 0.22 ms target for the *small*
//! forward on AVX-512; 0.60 ms on a 2-core AVX2 EPYC). Taller products, and
//! CPUs with neither, go to faer.

use super::simd::{isa, runs, Isa};
use super::team::Team;
use faer::{Accum, MatMut, MatRef, Par};

/// Below this many multiply-adds a product stays on one thread.
const PAR_MIN_MACS: usize = 1 << 21;
/// The parallelism for a faer product of `macs` multiply-adds: one thread
/// below `PAR_MIN_MACS`, where splitting costs more than it saves, and
/// inside a rayon task, whose caller has already split the work across the
/// threads (a nested split would only contend for them).
pub fn par_for(macs: usize) -> Par {
    if macs >= PAR_MIN_MACS
        && rayon::current_num_threads() > 1
        && rayon::current_thread_index().is_none()
    {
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
    gemm_add_on(isa(), x, wt, y, rows, inp, out, team)
}

/// `gemm_add` on a chosen instruction set, so that one machine can check
/// every kernel it is able to run. Panics if the CPU lacks `on`.
#[allow(clippy::too_many_arguments)]
pub fn gemm_add_on(
    on: Isa,
    x: &[f32],
    wt: &[f32],
    y: &mut [f32],
    rows: usize,
    inp: usize,
    out: usize,
    team: Option<&Team>,
) {
    assert!(runs(on), "gemm_add_on: this CPU cannot run {on:?}");
    // Real checks: the register-tiled kernels read and write through raw
    // pointers sized by these lengths.
    assert_eq!(x.len(), rows * inp, "gemm_add: x");
    assert_eq!(wt.len(), inp * out, "gemm_add: wt");
    assert_eq!(y.len(), rows * out, "gemm_add: y");
    let parallel = !matches!(par_for(rows * inp * out), Par::Seq);
    #[cfg(target_arch = "x86_64")]
    if let (Some((width, panel)), true) = (short_kernel(on, rows), rows <= SHORT_ROWS) {
        let panels = out.div_ceil(width);
        let y_ptr = SendPtr(y.as_mut_ptr());
        let run = |p: usize| {
            let y_ptr = &y_ptr;
            // SAFETY: the kernel's instruction set is present (`runs`, asserted
            // above); every panel writes only its own columns of y, and all
            // indices stay inside the slices whose lengths are asserted above.
            unsafe { panel(x, wt, y_ptr.0, rows, inp, out, p * width) }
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

/// A panel kernel: columns `c0 .. c0 + width` of `y += x · Wt` for all rows.
#[cfg(target_arch = "x86_64")]
type Panel = unsafe fn(&[f32], &[f32], *mut f32, usize, usize, usize, usize);

/// The register-tiled kernel of an instruction set and its panel width, if
/// it has one.
#[cfg(target_arch = "x86_64")]
fn short_kernel(on: Isa, rows: usize) -> Option<(usize, Panel)> {
    match on {
        Isa::Avx512 => Some((avx512::panel_width(rows), avx512::panel as Panel)),
        Isa::Avx2 => Some((avx2::PANEL, avx2::panel as Panel)),
        Isa::Scalar => None,
    }
}

struct SendPtr(*mut f32);
// SAFETY: panels write disjoint columns; see `gemm_add`.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// The register tiling of a product with `rows` rows: up to 12 rows take
    /// one tile of all rows × 2 vectors (so every weight is loaded once per
    /// call), taller products tiles of 6 rows × 4 vectors. Returns the panel
    /// width in columns.
    pub fn panel_width(rows: usize) -> usize {
        if rows <= 12 {
            32
        } else {
            64
        }
    }

    /// Columns `c0 .. c0 + panel_width` (masked at the right edge) for all rows.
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
        let width = (out - c0).min(panel_width(rows));
        let mut masks = [0u16; 4];
        for (v, m) in masks.iter_mut().enumerate() {
            let lanes = width.saturating_sub(16 * v).min(16);
            *m = if lanes == 16 {
                u16::MAX
            } else {
                (1u16 << lanes) - 1
            };
        }
        macro_rules! one_tile {
            ($($r:literal)*) => {
                match rows {
                    $($r => tile::<$r, 2>(x, wt, y, inp, out, c0, 0, &masks),)*
                    _ => unreachable!("rows ≤ 12 here"),
                }
            };
        }
        if rows <= 12 {
            one_tile!(1 2 3 4 5 6 7 8 9 10 11 12);
            return;
        }
        let mut r0 = 0;
        while r0 < rows {
            let rt = (rows - r0).min(6);
            match rt {
                6 => tile::<6, 4>(x, wt, y, inp, out, c0, r0, &masks),
                5 => tile::<5, 4>(x, wt, y, inp, out, c0, r0, &masks),
                4 => tile::<4, 4>(x, wt, y, inp, out, c0, r0, &masks),
                3 => tile::<3, 4>(x, wt, y, inp, out, c0, r0, &masks),
                2 => tile::<2, 4>(x, wt, y, inp, out, c0, r0, &masks),
                _ => tile::<1, 4>(x, wt, y, inp, out, c0, r0, &masks),
            }
            r0 += rt;
        }
    }

    /// R rows × V·16 columns held in registers across the whole k loop
    /// (R·V accumulators + V weights + 1 broadcast ≤ 32 registers).
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const V: usize>(
        x: &[f32],
        wt: &[f32],
        y: *mut f32,
        inp: usize,
        out: usize,
        c0: usize,
        r0: usize,
        masks: &[u16; 4],
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            for (v, av) in a.iter_mut().enumerate() {
                *av = _mm512_maskz_loadu_ps(masks[v], y.add((r0 + r) * out + c0 + 16 * v));
            }
        }
        let xp = x.as_ptr().add(r0 * inp);
        let wp = wt.as_ptr().add(c0);
        for k in 0..inp {
            let wk = wp.add(k * out);
            let mut w = [_mm512_setzero_ps(); V];
            for (v, wv) in w.iter_mut().enumerate() {
                *wv = _mm512_maskz_loadu_ps(masks[v], wk.add(16 * v));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*xp.add(r * inp + k));
                for v in 0..V {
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

/// AVX2 has 16 vector registers, so a tile cannot hold ten rows of a wide
/// panel as the AVX-512 kernel does: tiles of 6 rows × 16 columns (12
/// accumulators, 2 weight vectors, 1 broadcast) re-read each panel's weights
/// once per tile, from L1 (a panel is `inp` × 64 bytes).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Columns per panel: two 8-lane vectors.
    pub const PANEL: usize = 16;
    const TILE_ROWS: usize = 6;

    /// Columns `c0 .. c0 + PANEL` (masked at the right edge) for all rows.
    #[target_feature(enable = "avx2,fma")]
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
        let lane = |v: usize, l: usize| if 8 * v + l < width { -1 } else { 0 };
        let masks = [0, 1].map(|v| {
            _mm256_setr_epi32(
                lane(v, 0),
                lane(v, 1),
                lane(v, 2),
                lane(v, 3),
                lane(v, 4),
                lane(v, 5),
                lane(v, 6),
                lane(v, 7),
            )
        });
        let mut r0 = 0;
        while r0 < rows {
            let rt = (rows - r0).min(TILE_ROWS);
            macro_rules! tiles {
                ($($r:literal)*) => {
                    match (rt, width == PANEL) {
                        $(($r, true) => tile::<$r, false>(x, wt, y, inp, out, c0, r0, &masks),
                          ($r, false) => tile::<$r, true>(x, wt, y, inp, out, c0, r0, &masks),)*
                        _ => unreachable!("tiles have 1 to {TILE_ROWS} rows"),
                    }
                };
            }
            tiles!(1 2 3 4 5 6);
            r0 += rt;
        }
    }

    /// R rows × 16 columns held in registers across the whole k loop; only
    /// the right-edge panel pays for masked loads.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const MASKED: bool>(
        x: &[f32],
        wt: &[f32],
        y: *mut f32,
        inp: usize,
        out: usize,
        c0: usize,
        r0: usize,
        masks: &[__m256i; 2],
    ) {
        // wrapping_add: a masked-off vector's address may lie past the end
        // of the buffer, and is never dereferenced.
        let load = |p: *const f32, v: usize| {
            if MASKED {
                _mm256_maskload_ps(p.wrapping_add(8 * v), masks[v])
            } else {
                _mm256_loadu_ps(p.add(8 * v))
            }
        };
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            let yr = y.wrapping_add((r0 + r) * out + c0);
            *a = [load(yr, 0), load(yr, 1)];
        }
        let xp = x.as_ptr().add(r0 * inp);
        let wp = wt.as_ptr().add(c0);
        for k in 0..inp {
            let wk = wp.wrapping_add(k * out);
            let w = [load(wk, 0), load(wk, 1)];
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm256_set1_ps(*xp.add(r * inp + k));
                a[0] = _mm256_fmadd_ps(xb, w[0], a[0]);
                a[1] = _mm256_fmadd_ps(xb, w[1], a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let yr = y.wrapping_add((r0 + r) * out + c0);
            for (v, av) in a.iter().enumerate() {
                if MASKED {
                    _mm256_maskstore_ps(yr.wrapping_add(8 * v), masks[v], *av);
                } else {
                    _mm256_storeu_ps(yr.add(8 * v), *av);
                }
            }
        }
    }
}

/// Each part keeps at least this many rows: well above the short-product
/// kernels' `SHORT_ROWS` (48), so a part's products stay on faer's packed
/// kernels, the shapes the split was measured on (docs/perf.md). Smaller
/// batches, the runtime's plans among them, are not split.
const PART_MIN_ROWS: usize = 128;

/// How many parts a batch of `rows` rows (windows × steps, or points) is
/// split into: one per thread, as long as each part keeps `PART_MIN_ROWS`.
pub fn count_for(rows: usize) -> usize {
    rayon::current_num_threads()
        .min(rows / PART_MIN_ROWS)
        .max(1)
}
