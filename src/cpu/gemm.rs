//! `y += x · Wᵀ` for the denoiser's linears (rows = B·T, often 10), on
//! weights packed once at load (`Packed`). On AVX-512 and on AVX2 a
//! register-tiled kernel streams each packed weight panel once per tile of
//! rows: at 10 rows faer's general kernels spend their time on edge tiles
//! (measured 0.36 ms vs the 0.22 ms target for the *small* forward on
//! AVX-512; 0.60 ms on a 2-core AVX2 EPYC). Taller products, and CPUs with
//! neither, go to faer.

use super::simd::{isa, runs, Isa};
use super::team::Team;
use crate::bail;
use crate::error::Result;
use faer::{Accum, MatMut, MatRef, Par};
use std::sync::OnceLock;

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

/// The number format a CPU model's linear weights are held in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// As the checkpoint stores them: outputs within the golden tolerances.
    #[default]
    F32,
    /// Rounded to IEEE f16, accumulated in f32 (`--device cpu-f16`).
    F16,
    /// Weights and every product's input rounded to bfloat16, the products
    /// accumulated in f32 (`--device cpu-bf16`): AVX-512 BF16 multiplies
    /// twice the pairs per instruction that f32 FMAs do, a documented mode
    /// outside the golden tolerances (docs/perf.md).
    Bf16,
}

/// A linear's weight in the layouts the kernels read, made once at load.
///
/// Short products (the runtime's plans, small batches: up to 128 rows) run
/// on the register-tiled kernel of the CPU's instruction set from column
/// panels of the kernel's width (zero padded at the right edge), each panel
/// stored `[inp, width]` row-major so that a tile streams one contiguous
/// block. Read from `[inp, out]` row-major instead, a 16-column tile touched
/// a new cache line `out` floats away at every k, one page in four at `out`
/// = 1024, and ran at 24–34 GFLOP/s on a Zen 3 core against 36–50 GFLOP/s
/// from panels (10 rows, weights streamed from L3).
///
/// Taller products, and every product on a CPU without such a kernel, run
/// on faer from `[inp, out]` row-major, made on the first tall product: a
/// policy that only ever plans one window never holds the second copy.
///
/// With f16 weights (`new_f16`) the panels hold IEEE half floats, widened to
/// f32 in the AVX2 kernel's registers (F16C) and accumulated in f32: half
/// the bytes a short product streams. Every product of such a weight, tall
/// ones included, multiplies by the f16-rounded values.
///
/// With bf16 weights (`new_bf16`) a panel row holds a pair of k, two
/// bfloat16 in one u32, as VDPBF16PS multiplies them; every product, of
/// any height, runs on the AVX-512 BF16 kernel.
pub struct Packed {
    /// `[out / width, depth, width]`; empty with f16 and bf16.
    panels: Vec<f32>,
    /// The same panels in f16; empty unless made by `new_f16`.
    half: Vec<u16>,
    /// The panels as bf16 pairs of k (`[out / width, inp / 2, width]`,
    /// low half the even k); empty unless made by `new_bf16`.
    pairs: Vec<u32>,
    /// Rows per panel: `inp`, or the pairs of k (`inp / 2` rounded up).
    depth: usize,
    precision: Precision,
    /// `[inp, out]` row-major, where the panels are not.
    row_major: OnceLock<Vec<f32>>,
    inp: usize,
    out: usize,
    /// Columns per panel.
    width: usize,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    on: Isa,
}

impl Packed {
    /// `w` as a checkpoint holds it, `[out, inp]` row-major, laid out for the
    /// kernels of `on`. Panics if the CPU lacks `on`.
    pub fn new(on: Isa, w: &[f32], inp: usize, out: usize) -> Packed {
        assert!(runs(on), "Packed: this CPU cannot run {on:?}");
        assert_eq!(w.len(), inp * out, "Packed: w");
        // Without a kernel, one panel `out` wide: `[inp, out]` row-major.
        let width = panel_width(on).unwrap_or(out).max(1);
        Packed {
            panels: pack(w, inp, out, width, |v| v),
            half: Vec::new(),
            pairs: Vec::new(),
            depth: inp,
            precision: Precision::F32,
            row_major: OnceLock::new(),
            inp,
            out,
            width,
            on,
        }
    }

    /// `w` (`[out, inp]` row-major) rounded to f16 panels for the AVX2
    /// kernel. Refused on a CPU without AVX2, FMA and F16C, and for a weight
    /// beyond f16's range (±65504).
    pub fn new_f16(w: &[f32], inp: usize, out: usize) -> Result<Packed> {
        assert_eq!(w.len(), inp * out, "Packed: w");
        #[cfg(target_arch = "x86_64")]
        if runs(Isa::Avx2) {
            if let Some(v) = w.iter().find(|v| !v.is_finite() || v.abs() > F16_MAX) {
                if v.is_nan() {
                    bail!("f16 weights: a weight is NaN");
                }
                bail!("f16 weights: a weight of {v} is outside f16's range (±{F16_MAX})");
            }
            let width = avx2::PANEL;
            // SAFETY: `runs(Isa::Avx2)` checked for F16C.
            let half = pack(w, inp, out, width, |v| unsafe { f16c::to_f16(v) });
            return Ok(Packed {
                panels: Vec::new(),
                half,
                pairs: Vec::new(),
                depth: inp,
                precision: Precision::F16,
                row_major: OnceLock::new(),
                inp,
                out,
                width,
                on: Isa::Avx2,
            });
        }
        bail!("f16 weights need a CPU with AVX2, FMA and F16C; use --device cpu")
    }

    /// `w` (`[out, inp]` row-major) rounded to bfloat16 (to nearest, ties to
    /// even) in pairs of k for the AVX-512 BF16 kernel. Refused on a CPU
    /// without it. bf16 keeps f32's exponent range, so no weight is out of
    /// range.
    pub fn new_bf16(w: &[f32], inp: usize, out: usize) -> Result<Packed> {
        assert_eq!(w.len(), inp * out, "Packed: w");
        if !runs_bf16() {
            bail!(
                "bf16 weights need a CPU with AVX-512 BF16 (AMD Zen 4 or later, \
                 Intel Cooper Lake or Sapphire Rapids or later); use --device cpu"
            );
        }
        #[cfg(target_arch = "x86_64")]
        {
            let (width, depth) = (avx512bf16::PANEL, inp.div_ceil(2));
            let mut pairs = vec![0u32; out.div_ceil(width) * depth * width];
            for (c, row) in w.chunks_exact(inp.max(1)).enumerate().take(out) {
                let panel = &mut pairs[(c / width) * depth * width..][..depth * width];
                for (k, v) in row.iter().enumerate() {
                    panel[(k / 2) * width + c % width] |= u32::from(to_bf16(*v)) << (16 * (k % 2));
                }
            }
            Ok(Packed {
                panels: Vec::new(),
                half: Vec::new(),
                pairs,
                depth,
                precision: Precision::Bf16,
                row_major: OnceLock::new(),
                inp,
                out,
                width,
                on: Isa::Avx512,
            })
        }
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("runs_bf16 is false off x86")
    }

    /// For the kernels this CPU runs best.
    pub fn for_this_cpu(w: &[f32], inp: usize, out: usize) -> Packed {
        Packed::new(isa(), w, inp, out)
    }

    /// In `precision`, for the kernels this CPU runs best.
    pub fn with(precision: Precision, w: &[f32], inp: usize, out: usize) -> Result<Packed> {
        match precision {
            Precision::F32 => Ok(Packed::for_this_cpu(w, inp, out)),
            Precision::F16 => Packed::new_f16(w, inp, out),
            Precision::Bf16 => Packed::new_bf16(w, inp, out),
        }
    }

    pub fn inp(&self) -> usize {
        self.inp
    }

    pub fn out(&self) -> usize {
        self.out
    }

    /// `[inp, out]` row-major: the panels themselves when there is one
    /// panel of f32 `out` wide, else unpacked from f16 panels on first use
    /// (bf16 weights never reach faer).
    fn row_major(&self) -> &[f32] {
        if self.width == self.out && self.precision == Precision::F32 {
            return &self.panels;
        }
        self.row_major.get_or_init(|| {
            let (inp, out) = (self.inp, self.out);
            let mut t = vec![0.0f32; inp * out];
            for (k, row) in t.chunks_exact_mut(out.max(1)).enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = self.value(self.at(c) + k * self.width);
                }
            }
            t
        })
    }

    /// The f32 or f16 panels' value at index `i`, widened from f16 where
    /// they hold f16.
    fn value(&self, i: usize) -> f32 {
        if self.precision == Precision::F32 {
            return self.panels[i];
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: f16 panels exist only where `new_f16` found F16C.
        return unsafe { f16c::from_f16(self.half[i]) };
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("f16 panels are made on x86 only")
    }

    /// The index in the panels where column `c`'s weights start; the next k
    /// is `width` values on. Columns past `out` give an index past the
    /// panels, whose address the kernels never dereference (they mask it).
    fn at(&self, c: usize) -> usize {
        (c / self.width) * self.depth * self.width + c % self.width
    }

    /// Where column `c`'s f32 weights start in the panels.
    #[cfg(target_arch = "x86_64")]
    fn column(&self, c: usize) -> *const f32 {
        self.panels.as_ptr().wrapping_add(self.at(c))
    }
}

/// The largest finite f16.
const F16_MAX: f32 = 65504.0;

/// Whether this CPU runs the bf16 kernel: AVX-512 with its BF16 extension.
pub fn runs_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    return runs(Isa::Avx512) && std::arch::is_x86_feature_detected!("avx512bf16");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `v` rounded to the nearest bfloat16 (ties to even, NaN kept quiet), as
/// VCVTNEPS2BF16 rounds the activations; its top 16 bits.
pub fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// `w` (`[out, inp]` row-major) as zero-padded column panels of `width`,
/// each `[inp, width]` row-major, with `f` applied to every value.
fn pack<T: Copy + Default>(
    w: &[f32],
    inp: usize,
    out: usize,
    width: usize,
    f: impl Fn(f32) -> T,
) -> Vec<T> {
    let mut panels = vec![T::default(); out.div_ceil(width) * inp * width];
    for (c, row) in w.chunks_exact(inp.max(1)).enumerate().take(out) {
        let panel = &mut panels[(c / width) * inp * width..][..inp * width];
        for (k, v) in row.iter().enumerate() {
            panel[k * width + c % width] = f(*v);
        }
    }
    panels
}

/// Round-to-nearest-even conversions between f32 and IEEE f16 (F16C).
#[cfg(target_arch = "x86_64")]
mod f16c {
    use std::arch::x86_64::*;

    #[target_feature(enable = "f16c")]
    pub unsafe fn to_f16(v: f32) -> u16 {
        _mm_extract_epi16::<0>(_mm_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(_mm_set_ss(v))) as u16
    }

    #[target_feature(enable = "f16c")]
    pub unsafe fn from_f16(h: u16) -> f32 {
        _mm_cvtss_f32(_mm_cvtph_ps(_mm_set1_epi16(h as i16)))
    }
}

/// The panel width of a set's register-tiled kernels, if it has any.
fn panel_width(on: Isa) -> Option<usize> {
    match on {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => Some(avx512::PANEL),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => Some(avx2::PANEL),
        _ => None,
    }
}

/// `y += x · Wᵀ` for `x: [rows, inp]`, `y: [rows, out]`. With a `team`,
/// short products share their column tiles between its two threads.
pub fn gemm_add(x: &[f32], w: &Packed, y: &mut [f32], rows: usize, team: Option<&Team>) {
    let (inp, out) = (w.inp, w.out);
    // Real checks: the register-tiled kernels read and write through raw
    // pointers sized by these lengths.
    assert_eq!(x.len(), rows * inp, "gemm_add: x");
    assert_eq!(y.len(), rows * out, "gemm_add: y");
    #[cfg(target_arch = "x86_64")]
    if w.precision == Precision::Bf16 {
        BF16_ROWS.with_borrow_mut(|xs| {
            // No clearing: `round_rows` writes every pair (zeroing them
            // first was a memset of the whole input per product).
            xs.resize(rows * w.depth, 0);
            // SAFETY: bf16 panels exist only where `new_bf16` found AVX-512
            // BF16; `xs` holds `rows` rows of `depth` pairs.
            unsafe { avx512bf16::round_rows(x, xs, rows, inp) };
            let xs: &[u32] = xs;
            let width = avx512bf16::tile_width(rows);
            let y_ptr = SendPtr(y.as_mut_ptr());
            // SAFETY: as for the f32 kernels below.
            let run = |p: usize| unsafe {
                let y_ptr = &y_ptr;
                avx512bf16::panel(xs, w, y_ptr.0, rows, p * width)
            };
            over_tiles(out.div_ceil(width), rows * inp * out, team, &run);
        });
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if let Some((width, tile)) = kernel(w.on, rows) {
        let y_ptr = SendPtr(y.as_mut_ptr());
        let run = |p: usize| {
            let y_ptr = &y_ptr;
            // SAFETY: `Packed::new` checked that the CPU runs the kernel's
            // instruction set; every tile writes only its own columns of y,
            // and all indices stay inside the slices whose lengths are
            // asserted above and in `Packed::new`.
            unsafe { tile(x, w, y_ptr.0, rows, p * width) }
        };
        over_tiles(out.div_ceil(width), rows * inp * out, team, &run);
        return;
    }
    let w = MatRef::from_row_major_slice(w.row_major(), inp, out);
    let x = MatRef::from_row_major_slice(x, rows, inp);
    let y = MatMut::from_row_major_slice_mut(y, rows, out);
    faer::linalg::matmul::matmul(y, Accum::Add, x, w, 1.0f32, par_for(rows * inp * out));
}

/// Runs the column tiles `0..tiles` of a product of `macs` multiply-adds:
/// on the team when there is one and more than one tile, across the pool
/// when the product is large enough (`par_for`), else in order here.
#[cfg(target_arch = "x86_64")]
fn over_tiles(tiles: usize, macs: usize, team: Option<&Team>, run: &(dyn Fn(usize) + Sync)) {
    if let (Some(team), true) = (team, tiles > 1) {
        team.run(tiles, run);
    } else if !matches!(par_for(macs), Par::Seq) {
        use rayon::prelude::*;
        (0..tiles).into_par_iter().for_each(run);
    } else {
        (0..tiles).for_each(run);
    }
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// The rows of a bf16 product's input, rounded once per call and read
    /// by every column tile: reused, so a sampling loop allocates nothing.
    static BF16_ROWS: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A column-tile kernel: columns `c0 .. c0 + width` of `y += x · Wᵀ` for all
/// rows.
#[cfg(target_arch = "x86_64")]
type Tile = unsafe fn(&[f32], &Packed, *mut f32, usize, usize);

/// The register-tiled kernel of an instruction set for a product of `rows`
/// rows and its tile width, if the set has one and the product is short
/// enough for it.
#[cfg(target_arch = "x86_64")]
fn kernel(on: Isa, rows: usize) -> Option<(usize, Tile)> {
    match on {
        Isa::Avx512 if rows <= avx512::SHORT_ROWS => {
            Some((avx512::tile_width(rows), avx512::panel as Tile))
        }
        Isa::Avx2 if rows <= avx2::SHORT_ROWS => Some((avx2::PANEL, avx2::panel as Tile)),
        _ => None,
    }
}

struct SendPtr(*mut f32);
// SAFETY: tiles write disjoint columns; see `gemm_add`.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

/// Columns `c0 .. c0 + tile_width(rows)` of a product on the AVX-512
/// kernels' tiling, with `$tile::<R, V>` the register tile of R rows × V
/// vectors: up to 12 rows one tile of all rows × 2 vectors (so every weight
/// is loaded once per call), taller products tiles of 6 rows × 4 vectors
/// (two panels). Lanes past `out` are masked.
#[cfg(target_arch = "x86_64")]
macro_rules! row_tiles {
    ($tile:ident, $x:expr, $w:expr, $y:expr, $rows:expr, $c0:expr) => {{
        let (x, w, y, rows, c0) = ($x, $w, $y, $rows, $c0);
        let width = (w.out - c0).min(super::avx512::tile_width(rows));
        let masks: [u16; 4] = std::array::from_fn(|v| super::lanes(width.saturating_sub(16 * v)));
        if rows <= 12 {
            match rows {
                1 => $tile::<1, 2>(x, w, y, c0, 0, &masks),
                2 => $tile::<2, 2>(x, w, y, c0, 0, &masks),
                3 => $tile::<3, 2>(x, w, y, c0, 0, &masks),
                4 => $tile::<4, 2>(x, w, y, c0, 0, &masks),
                5 => $tile::<5, 2>(x, w, y, c0, 0, &masks),
                6 => $tile::<6, 2>(x, w, y, c0, 0, &masks),
                7 => $tile::<7, 2>(x, w, y, c0, 0, &masks),
                8 => $tile::<8, 2>(x, w, y, c0, 0, &masks),
                9 => $tile::<9, 2>(x, w, y, c0, 0, &masks),
                10 => $tile::<10, 2>(x, w, y, c0, 0, &masks),
                11 => $tile::<11, 2>(x, w, y, c0, 0, &masks),
                12 => $tile::<12, 2>(x, w, y, c0, 0, &masks),
                _ => unreachable!("rows ≤ 12 here"),
            }
        } else {
            let mut r0 = 0;
            while r0 < rows {
                let rt = (rows - r0).min(6);
                match rt {
                    6 => $tile::<6, 4>(x, w, y, c0, r0, &masks),
                    5 => $tile::<5, 4>(x, w, y, c0, r0, &masks),
                    4 => $tile::<4, 4>(x, w, y, c0, r0, &masks),
                    3 => $tile::<3, 4>(x, w, y, c0, r0, &masks),
                    2 => $tile::<2, 4>(x, w, y, c0, r0, &masks),
                    _ => $tile::<1, 4>(x, w, y, c0, r0, &masks),
                }
                r0 += rt;
            }
        }
    }};
}

/// The mask of the first `n` lanes of 16 (all of them from 16 on).
#[cfg(target_arch = "x86_64")]
fn lanes(n: usize) -> u16 {
    if n >= 16 {
        u16::MAX
    } else {
        (1u16 << n) - 1
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::Packed;
    use std::arch::x86_64::*;

    /// Columns per packed panel: two 16-lane vectors.
    pub const PANEL: usize = 32;
    /// Up to this many rows the kernel on packed panels beats faer on a
    /// 2-core Zen 5 EPYC: the small forward at B = 8 (80 rows) 0.87 →
    /// 0.63 ms alone, 0.44 ms as two 40-row parts (`part_min_rows`).
    pub const SHORT_ROWS: usize = 128;

    /// The register tiling of a product with `rows` rows: up to 12 rows take
    /// one tile of all rows × 2 vectors (so every weight is loaded once per
    /// call), taller products tiles of 6 rows × 4 vectors (two panels).
    /// Returns the tile width in columns.
    pub fn tile_width(rows: usize) -> usize {
        if rows <= 12 {
            PANEL
        } else {
            2 * PANEL
        }
    }

    /// Columns `c0 .. c0 + tile_width` (masked at the right edge) for all rows.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn panel(x: &[f32], w: &Packed, y: *mut f32, rows: usize, c0: usize) {
        row_tiles!(tile, x, w, y, rows, c0);
    }

    /// R rows × V·16 columns held in registers across the whole k loop
    /// (R·V accumulators + V weights + 1 broadcast ≤ 32 registers).
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const R: usize, const V: usize>(
        x: &[f32],
        w: &Packed,
        y: *mut f32,
        c0: usize,
        r0: usize,
        masks: &[u16; 4],
    ) {
        let (inp, out, stride) = (w.inp, w.out, w.width);
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            for (v, av) in a.iter_mut().enumerate() {
                *av = _mm512_maskz_loadu_ps(masks[v], y.add((r0 + r) * out + c0 + 16 * v));
            }
        }
        let bases: [*const f32; V] = std::array::from_fn(|v| w.column(c0 + 16 * v));
        let xp = x.as_ptr().add(r0 * inp);
        for k in 0..inp {
            let mut wv = [_mm512_setzero_ps(); V];
            for (v, wv) in wv.iter_mut().enumerate() {
                *wv = _mm512_maskz_loadu_ps(masks[v], bases[v].wrapping_add(k * stride));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*xp.add(r * inp + k));
                for v in 0..V {
                    a[v] = _mm512_fmadd_ps(xb, wv[v], a[v]);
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

/// The f32 AVX-512 kernel's tiling on bf16 pairs: VDPBF16PS multiplies
/// two k per lane and instruction, so a tile's k loop runs over `depth`
/// pairs with one 64-byte weight load per vector, as many as the f32 kernel
/// loads for one k.
#[cfg(target_arch = "x86_64")]
mod avx512bf16 {
    use super::Packed;
    use std::arch::x86_64::*;

    /// The same 512 bits as 32 bf16 (no instruction: a type change).
    #[inline(always)]
    fn bh(v: __m512i) -> __m512bh {
        // SAFETY: both are 64 bytes of plain data, every bit pattern valid.
        unsafe { std::mem::transmute::<__m512i, __m512bh>(v) }
    }

    /// Columns per packed panel: two 16-lane vectors.
    pub const PANEL: usize = 32;

    /// As the f32 kernel tiles: all rows × 2 vectors up to 12 rows, tiles
    /// of 6 rows × 4 vectors (two panels) above, for any height.
    pub fn tile_width(rows: usize) -> usize {
        super::avx512::tile_width(rows)
    }

    /// Each of `rows` rows of `x` (`inp` wide) rounded to bfloat16 by
    /// VCVTNEPS2BF16 into `xs`, two k to a u32 (`inp / 2` rounded up per
    /// row, the odd last k paired with a zero).
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn round_rows(x: &[f32], xs: &mut [u32], rows: usize, inp: usize) {
        let depth = inp.div_ceil(2);
        debug_assert_eq!(xs.len(), rows * depth);
        for r in 0..rows {
            let src = x.as_ptr().add(r * inp);
            let dst = xs.as_mut_ptr().add(r * depth);
            let mut k = 0;
            while k < inp {
                let n = (inp - k).min(32);
                let lo = _mm512_maskz_loadu_ps(super::lanes(n.min(16)), src.add(k));
                let hi = _mm512_maskz_loadu_ps(
                    super::lanes(n.saturating_sub(16)),
                    src.wrapping_add(k + 16),
                );
                let pairs = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_mask_storeu_epi32(dst.add(k / 2).cast(), super::lanes(n.div_ceil(2)), pairs);
                k += 32;
            }
        }
    }

    /// Columns `c0 .. c0 + tile_width` (masked at the right edge) for all
    /// rows of the rounded input `xs`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn panel(xs: &[u32], w: &Packed, y: *mut f32, rows: usize, c0: usize) {
        row_tiles!(tile, xs, w, y, rows, c0);
    }

    /// R rows × V·16 columns in registers across the whole loop over pairs
    /// of k; masked-off lanes (past `out`) are neither loaded nor stored.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn tile<const R: usize, const V: usize>(
        xs: &[u32],
        w: &Packed,
        y: *mut f32,
        c0: usize,
        r0: usize,
        masks: &[u16; 4],
    ) {
        let (depth, out, stride) = (w.depth, w.out, w.width);
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            for (v, av) in a.iter_mut().enumerate() {
                *av = _mm512_maskz_loadu_ps(masks[v], y.wrapping_add((r0 + r) * out + c0 + 16 * v));
            }
        }
        let bases: [*const u32; V] =
            std::array::from_fn(|v| w.pairs.as_ptr().wrapping_add(w.at(c0 + 16 * v)));
        let xp = xs.as_ptr().add(r0 * depth);
        for p in 0..depth {
            let mut wv = [bh(_mm512_setzero_si512()); V];
            for (v, wv) in wv.iter_mut().enumerate() {
                let at = bases[v].wrapping_add(p * stride);
                *wv = bh(_mm512_maskz_loadu_epi32(masks[v], at.cast()));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = bh(_mm512_set1_epi32(*xp.add(r * depth + p) as i32));
                for v in 0..V {
                    a[v] = _mm512_dpbf16_ps(a[v], xb, wv[v]);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (v, av) in a.iter().enumerate() {
                _mm512_mask_storeu_ps(y.wrapping_add((r0 + r) * out + c0 + 16 * v), masks[v], *av);
            }
        }
    }
}

/// AVX2 has 16 vector registers, so a tile cannot hold ten rows of a wide
/// panel as the AVX-512 kernel does: tiles of 6 rows × 16 columns (12
/// accumulators, 2 weight vectors, 1 broadcast) re-read each panel's weights
/// once per tile, from L1 or L2 (a panel is `inp` × 64 bytes).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Packed;
    use std::arch::x86_64::*;

    /// Columns per panel and per tile: two 8-lane vectors.
    pub const PANEL: usize = 16;
    /// Up to this many rows the kernel beats faer on both cores of a Zen 3
    /// EPYC (1.1–1.8× at 40 and 80 rows of 256-wide products, 1.25× for the
    /// *small* forward at B = 8); at 160 rows the two were within noise of
    /// each other, and the parts of a split batch (300 rows each at B = 60,
    /// both cores busy) ran 10–15% slower on the kernel.
    pub const SHORT_ROWS: usize = 128;
    const TILE_ROWS: usize = 6;

    /// Columns `c0 .. c0 + PANEL` (masked at the right edge) for all rows,
    /// on f32 or f16 panels.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn panel(x: &[f32], w: &Packed, y: *mut f32, rows: usize, c0: usize) {
        let half = !w.half.is_empty();
        let width = (w.out - c0).min(PANEL);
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
                    match (rt, width == PANEL, half) {
                        $(($r, true, false) => tile::<$r, false, false>(x, w, y, c0, r0, &masks),
                          ($r, false, false) => tile::<$r, true, false>(x, w, y, c0, r0, &masks),
                          ($r, true, true) => tile::<$r, false, true>(x, w, y, c0, r0, &masks),
                          ($r, false, true) => tile::<$r, true, true>(x, w, y, c0, r0, &masks),)*
                        _ => unreachable!("tiles have 1 to {TILE_ROWS} rows"),
                    }
                };
            }
            tiles!(1 2 3 4 5 6);
            r0 += rt;
        }
    }

    /// R rows × 16 columns held in registers across the whole k loop; only
    /// the right-edge panel pays for masked loads and stores. With `HALF`
    /// the weights are f16, widened as they are loaded.
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn tile<const R: usize, const MASKED: bool, const HALF: bool>(
        x: &[f32],
        w: &Packed,
        y: *mut f32,
        c0: usize,
        r0: usize,
        masks: &[__m256i; 2],
    ) {
        let (inp, out) = (w.inp, w.out);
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
        // A tile is one panel: both vectors' weights are contiguous, and
        // the padded columns of the edge panel are zeros in the buffer.
        let off = w.at(c0);
        for k in 0..inp {
            let wv = if HALF {
                let wk = w.half.as_ptr().add(off + k * PANEL);
                [
                    _mm256_cvtph_ps(_mm_loadu_si128(wk.cast())),
                    _mm256_cvtph_ps(_mm_loadu_si128(wk.add(8).cast())),
                ]
            } else {
                let wk = w.panels.as_ptr().add(off + k * PANEL);
                [_mm256_loadu_ps(wk), _mm256_loadu_ps(wk.add(8))]
            };
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm256_set1_ps(*xp.add(r * inp + k));
                a[0] = _mm256_fmadd_ps(xb, wv[0], a[0]);
                a[1] = _mm256_fmadd_ps(xb, wv[1], a[1]);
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

/// Each part keeps at least this many rows, the shapes the split was
/// measured on (docs/perf.md). Smaller batches, the runtime's plans among
/// them, are not split. On AVX-512 two 40-row parts, each on the kernel on
/// its own core, beat the team sharing one 80-row product's tiles (the
/// small forward at B = 8: 0.63 → 0.44 ms; B = 16 1.55 → 0.84 ms on a
/// Zen 5 EPYC); on AVX2 the split was measured from 128 rows (Zen 3).
fn part_min_rows() -> usize {
    match isa() {
        Isa::Avx512 => 40,
        _ => 128,
    }
}

/// How many parts a batch of `rows` rows (windows × steps, or points) is
/// split into: one per thread, as long as each part keeps `part_min_rows`.
pub fn count_for(rows: usize) -> usize {
    rayon::current_num_threads()
        .min(rows / part_min_rows())
        .max(1)
}
