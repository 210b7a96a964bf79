//! Element-wise kernels (exp, tanh-GELU, LayerNorm, softmax) written as plain
//! loops and compiled three times: for AVX-512, for AVX2+FMA and for the
//! baseline. The widest the CPU supports is picked once at run time, so the
//! binary stays portable while this Xeon runs 16-lane code.

use std::sync::OnceLock;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Isa {
    Avx512,
    Avx2,
    Scalar,
}

/// The widest instruction set this CPU runs, capped by `FORCING_ISA`
/// (`avx512`, `avx2` or `scalar`) so that the kernels of narrower CPUs can
/// be run, tested and timed here; a cap above the CPU's changes nothing.
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        let found = detected();
        match std::env::var("FORCING_ISA") {
            Err(_) => found,
            Ok(cap) => match Isa::parse(&cap) {
                Some(cap) if cap.width() < found.width() => cap,
                Some(_) => found,
                None => {
                    eprintln!(
                        "forcing: FORCING_ISA='{cap}' is not avx512, avx2 or scalar; ignored"
                    );
                    found
                }
            },
        }
    })
}

impl Isa {
    /// Vector width in bits (the scalar build's as 0), to order the ISAs.
    fn width(self) -> u32 {
        match self {
            Isa::Avx512 => 512,
            Isa::Avx2 => 256,
            Isa::Scalar => 0,
        }
    }

    fn parse(s: &str) -> Option<Isa> {
        match s {
            "avx512" => Some(Isa::Avx512),
            "avx2" => Some(Isa::Avx2),
            "scalar" => Some(Isa::Scalar),
            _ => None,
        }
    }
}

fn detected() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("fma")
        {
            return Isa::Avx512;
        }
        // F16C came before AVX2 on every x86 CPU; the AVX2 matmul
        // kernel reads f16 weights with it.
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && std::arch::is_x86_feature_detected!("f16c")
        {
            return Isa::Avx2;
        }
    }
    Isa::Scalar
}

/// Whether kernels compiled for `on` may run: this CPU has it and
/// `FORCING_ISA` does not cap it (tests that check every kernel ask for
/// each one up to `isa()`).
pub fn runs(on: Isa) -> bool {
    match on {
        Isa::Scalar => true,
        Isa::Avx512 => isa() == Isa::Avx512,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => {
            isa() != Isa::Scalar
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
        }
        #[cfg(not(target_arch = "x86_64"))]
        Isa::Avx2 => false,
    }
}

/// Defines `pub fn $name(..)` that runs `$body` compiled for the best ISA.
macro_rules! multiversion {
    ($(#[$m:meta])* pub fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn inner($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,fma,avx2")]
                unsafe fn v4($($arg: $ty),*) { inner($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($arg: $ty),*) { inner($($arg),*) }
                match isa() {
                    // SAFETY: `isa()` checked that the CPU has these features.
                    Isa::Avx512 => return unsafe { v4($($arg),*) },
                    Isa::Avx2 => return unsafe { v3($($arg),*) },
                    Isa::Scalar => {}
                }
            }
            inner($($arg),*)
        }
    };
}

// The training kernels (`train::kernels`) are compiled the same way.
pub(crate) use multiversion;

/// e^x in f32 within about 2 ulp, branch-free so loops over it vectorise:
/// x = n·ln2 + r with |r| ≤ ln2/2, e^r by its degree-7 Taylor polynomial,
/// 2^n by building the exponent bits. Inputs are clamped to the finite range.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + 0.5).floor();
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Fused multiply-adds: one instruction a term where the kernels are
    // compiled with FMA (AVX2 and AVX-512), a library call on the baseline.
    let p: f32 = 1.0 / 5040.0;
    let p = p.mul_add(r, 1.0 / 720.0);
    let p = p.mul_add(r, 1.0 / 120.0);
    let p = p.mul_add(r, 1.0 / 24.0);
    let p = p.mul_add(r, 1.0 / 6.0);
    let p = p.mul_add(r, 0.5);
    let p = p.mul_add(r, 1.0);
    let p = p.mul_add(r, 1.0);
    // SAFETY: the clamp keeps n within −126..=127, so the cast is exact
    // (and, unlike `as`, needs no saturation code, so the loop vectorises).
    let n = unsafe { n.to_int_unchecked::<i32>() };
    let scale = f32::from_bits(((n + 127) as u32) << 23);
    p * scale
}

/// tanh-GELU, `0.5·x·(1 + tanh(u))` with `u = sqrt(2/π)(x + 0.044715x³)`,
/// computed as `x / (1 + e^(−2u))`, the same function without a tanh call.
#[inline(always)]
pub fn gelu_scalar(x: f32) -> f32 {
    const C: f32 = 0.797_884_6; // sqrt(2/π)
    let u = C * (x + 0.044_715 * x * x * x);
    x / (1.0 + exp(-2.0 * u))
}

/// In-place tanh-GELU.
pub fn gelu(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 {
        // SAFETY: `isa` found AVX-512F.
        unsafe { gelu_avx512(x) };
        return;
    }
    gelu_lanes(x);
}

multiversion! {
    /// `gelu` as plain loops, for every ISA but AVX-512.
    pub fn gelu_lanes(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu_scalar(*v);
        }
    }
}

/// `gelu_scalar` on 16 lanes at a time, the last ones masked. The division
/// is a reciprocal estimate refined by one Newton step (within an ulp or
/// two of it): a true division a value bounds the plain loop (perf puts
/// 60% of its time on the quotient), where the multiply-adds around it
/// would run several times faster.
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_avx512(x: &mut [f32]) {
    use std::arch::x86_64::*;
    let set = _mm512_set1_ps;
    let (n, p) = (x.len(), x.as_mut_ptr());
    for i in (0..n).step_by(LANES) {
        let mask: __mmask16 = if n - i >= LANES {
            0xffff
        } else {
            ((1u32 << (n - i)) - 1) as __mmask16
        };
        let v = _mm512_maskz_loadu_ps(mask, p.add(i));
        // −2u = −2·sqrt(2/π)·(x + 0.044715·x³), then e^(−2u) as `exp`.
        let x3 = _mm512_mul_ps(_mm512_mul_ps(v, v), set(0.044_715));
        let t = _mm512_mul_ps(_mm512_fmadd_ps(x3, v, v), set(-2.0 * 0.797_884_6));
        let t = _mm512_min_ps(_mm512_max_ps(t, set(-87.0)), set(88.0));
        let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(
            _mm512_fmadd_ps(t, set(std::f32::consts::LOG2_E), set(0.5)),
        );
        let r = _mm512_fnmadd_ps(k, set(0.693_145_75), t);
        let r = _mm512_fnmadd_ps(k, set(1.428_606_8e-6), r);
        let mut e = set(1.0 / 5040.0);
        for c in [
            1.0 / 720.0,
            1.0 / 120.0,
            1.0 / 24.0,
            1.0 / 6.0,
            0.5,
            1.0,
            1.0,
        ] {
            e = _mm512_fmadd_ps(e, r, set(c));
        }
        let bits = _mm512_slli_epi32::<23>(_mm512_add_epi32(
            _mm512_cvttps_epi32(k),
            _mm512_set1_epi32(127),
        ));
        let e = _mm512_mul_ps(e, _mm512_castsi512_ps(bits));
        // x / (1 + e): r0 ≈ 1/d to 14 bits, r0·(2 − d·r0) to about 28.
        let d = _mm512_add_ps(e, set(1.0));
        let r0 = _mm512_rcp14_ps(d);
        let inv = _mm512_mul_ps(r0, _mm512_fnmadd_ps(d, r0, set(2.0)));
        _mm512_mask_storeu_ps(p.add(i), mask, _mm512_mul_ps(v, inv));
    }
}

/// Lanes of the partial sums below: wide enough for one AVX-512 register,
/// so strict left-to-right float sums do not block vectorisation.
const LANES: usize = 16;

/// Adds the lanes pairwise in halves, which compiles to a few shuffles
/// instead of 15 dependent scalar adds.
#[inline(always)]
fn reduce(acc: [f32; LANES]) -> f32 {
    let mut a8 = [0.0f32; 8];
    for l in 0..8 {
        a8[l] = acc[l] + acc[l + 8];
    }
    let mut a4 = [0.0f32; 4];
    for l in 0..4 {
        a4[l] = a8[l] + a8[l + 4];
    }
    (a4[0] + a4[2]) + (a4[1] + a4[3])
}

/// Σ x in LANES independent partial sums.
#[inline(always)]
pub fn sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    let tail: f32 = chunks.remainder().iter().sum();
    reduce(acc) + tail
}

/// Σ (x − c)² in LANES independent partial sums.
#[inline(always)]
fn sum_sq_dev(x: &[f32], c: f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for ch in &mut chunks {
        for l in 0..LANES {
            let d = ch[l] - c;
            acc[l] += d * d;
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|v| (v - c) * (v - c)).sum();
    reduce(acc) + tail
}

multiversion! {
    /// LayerNorm over rows of width `w.len()` (eps 1e-5, biased variance,
    /// two passes so large means do not cancel).
    pub fn layer_norm(x: &[f32], w: &[f32], b: &[f32], y: &mut [f32]) {
        let d = w.len();
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let mean = sum(xr) / d as f32;
            let var = sum_sq_dev(xr, mean) / d as f32;
            let inv = 1.0 / (var + 1e-5).sqrt();
            for (((o, &v), &g), &bb) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *o = (v - mean) * inv * g + bb;
            }
        }
    }
}

/// Queries whose scores and outputs are formed together: each holds its own
/// register sums, so at most this many multiply-add chains run side by side
/// (enough to hide the multiply-add latency on two FMA ports).
const GROUP: usize = 8;

/// Scratch values `attend` and `attend_backward` need for one sequence:
/// one head's keys (or values) transposed, `[d_head, P]`, and the score
/// rows of a group of queries, `GROUP` rows of `P` lanes, where `P` is
/// `steps` rounded up to whole lanes.
pub fn attend_scratch_len(steps: usize, d: usize, heads: usize) -> usize {
    let lanes = steps.div_ceil(LANES) * LANES;
    (d / heads + GROUP) * lanes
}

/// `steps` queries cut into groups of at most `GROUP`, as even as they
/// go (10 is two of 5, not 8 and 2, whose pair of chains would wait on
/// each multiply-add): `(first query, size)`.
#[inline(always)]
fn query_groups(steps: usize) -> impl Iterator<Item = (usize, usize)> {
    let n = steps.div_ceil(GROUP).max(1);
    (0..n).map(move |g| (g * steps / n, (g + 1) * steps / n - g * steps / n))
}

/// Calls `$f::<N>($args)` for the group size `$n` (1 to `GROUP`), so each
/// size's register sums are a fixed-size array.
macro_rules! by_group_size {
    ($n:expr, $f:ident($($arg:expr),*)) => {
        match $n {
            1 => $f::<1>($($arg),*),
            2 => $f::<2>($($arg),*),
            3 => $f::<3>($($arg),*),
            4 => $f::<4>($($arg),*),
            5 => $f::<5>($($arg),*),
            6 => $f::<6>($($arg),*),
            7 => $f::<7>($($arg),*),
            _ => $f::<8>($($arg),*),
        }
    };
}

multiversion! {
    /// Attention of one sequence, all heads: `seq [T, 3d]` (`[q | k | v]`)
    /// into `out [T, d]`, the probabilities into `probs [H, T, T]`. Each
    /// head's keys are first transposed into `kt` (`attend_scratch_len`
    /// values), so a query's scores are d_head broadcast multiply-adds over
    /// whole lanes of keys, and its softmax runs on those lanes: a dot
    /// product per (query, key) pair ends in a horizontal sum, which cost
    /// more than all of the pair's multiply-adds at d_head 32. Queries go
    /// in groups whose sums stay in registers: each key lane (each value
    /// lane) is loaded once per group, and the group's chains of
    /// multiply-adds run side by side instead of each waiting on the last.
    pub fn attend(seq: &[f32], out: &mut [f32], probs: &mut [f32], kt: &mut [f32], steps: usize, d: usize, heads: usize) {
        let dh = d / heads;
        let stride = 3 * d;
        let lanes = steps.div_ceil(LANES) * LANES;
        let scale = 1.0 / (dh as f32).sqrt();
        let (kt, rows) = kt[..(dh + GROUP) * lanes].split_at_mut(dh * lanes);
        for h in 0..heads {
            transpose_rows(&seq[d + h * dh..], stride, steps, dh, lanes, kt);
            let ph = &mut probs[h * steps * steps..][..steps * steps];
            for (first, n) in query_groups(steps) {
                let queries = &seq[first * stride + h * dh..];
                let rows = &mut rows[..n * lanes];
                by_group_size!(n, group_scores(queries, stride, dh, kt, lanes, rows));
                softmax_rows(rows, lanes, steps, scale, &mut ph[first * steps..][..n * steps]);
            }
            let values = &seq[2 * d + h * dh..];
            for (first, n) in query_groups(steps) {
                let o = &mut out[first * d + h * dh..];
                let p = &ph[first * steps..];
                by_group_size!(n, group_outputs(o, d, dh, values, stride, p, steps));
            }
        }
    }
}

/// The scores of `N` queries (rows `j·stride` of `queries`, `dh` values
/// each) against every key of `kt` (`[dh, lanes]`) into `rows`, `N` rows of
/// `lanes`: one register sum per query and lane vector.
#[inline(always)]
fn group_scores<const N: usize>(
    queries: &[f32],
    stride: usize,
    dh: usize,
    kt: &[f32],
    lanes: usize,
    rows: &mut [f32],
) {
    let q: [&[f32]; N] = std::array::from_fn(|g| &queries[g * stride..][..dh]);
    for lc in (0..lanes).step_by(LANES) {
        group_lane_sums(&q, &kt[lc..], lanes, &mut rows[lc..], lanes);
    }
}

/// `out[g·out_stride..][..LANES] = Σ_j w[g][j] · src[j·src_stride..][..LANES]`
/// for the `N` rows of weights `w` (all of one length): one register sum
/// a row, each source vector loaded once for all of them.
#[inline(always)]
fn group_lane_sums<const N: usize>(
    w: &[&[f32]; N],
    src: &[f32],
    src_stride: usize,
    out: &mut [f32],
    out_stride: usize,
) {
    let mut acc = [[0.0f32; LANES]; N];
    for j in 0..w[0].len() {
        let v = lane_array(&src[j * src_stride..]);
        for g in 0..N {
            axpy(&mut acc[g], w[g][j], v);
        }
    }
    for (g, a) in acc.iter().enumerate() {
        out[g * out_stride..][..LANES].copy_from_slice(a);
    }
}

/// The softmax of a group's score rows (`lanes` values each, the padding
/// lanes from `steps` on ignored) after scaling, into `probs` (`steps`
/// values a row). Each step runs over every row before the next, so the
/// rows' chains (maximum, exp, sum, reciprocal) overlap instead of each
/// row waiting on its own. The padding lanes are −∞, whose exp is below
/// f32's resolution next to the largest score's 1, so sums run on whole
/// lanes.
#[inline(always)]
fn softmax_rows(rows: &mut [f32], lanes: usize, steps: usize, scale: f32, probs: &mut [f32]) {
    let mut max = [0.0f32; GROUP];
    for (row, m) in rows.chunks_exact_mut(lanes).zip(max.iter_mut()) {
        let mut top = [f32::NEG_INFINITY; LANES];
        for (lc, ch) in row.chunks_exact_mut(LANES).enumerate() {
            let ch: &mut [f32; LANES] = ch.try_into().expect("LANES values");
            for (l, (v, t)) in ch.iter_mut().zip(top.iter_mut()).enumerate() {
                *v = if lc * LANES + l < steps {
                    *v * scale
                } else {
                    f32::NEG_INFINITY
                };
                *t = if *v > *t { *v } else { *t };
            }
        }
        *m = max_lanes(top);
    }
    let mut inv = [0.0f32; GROUP];
    for ((row, &m), s) in rows
        .chunks_exact_mut(lanes)
        .zip(max.iter())
        .zip(inv.iter_mut())
    {
        let mut acc = [0.0f32; LANES];
        for ch in row.chunks_exact_mut(LANES) {
            let ch: &mut [f32; LANES] = ch.try_into().expect("LANES values");
            for (v, a) in ch.iter_mut().zip(acc.iter_mut()) {
                *v = exp(*v - m);
                *a += *v;
            }
        }
        *s = reduce(acc);
    }
    let inv = &mut inv[..rows.len() / lanes];
    for s in inv.iter_mut() {
        *s = 1.0 / *s;
    }
    for ((row, p), &s) in rows
        .chunks_exact(lanes)
        .zip(probs.chunks_exact_mut(steps))
        .zip(inv.iter())
    {
        for (pj, &r) in p.iter_mut().zip(row) {
            *pj = r * s;
        }
    }
}

/// `out[g·d + c] = Σ_j p[g·steps + j] · values[j·stride + c]` for `N`
/// queries and `c < dh`: one register sum per query and lane vector, each
/// value vector loaded once for the group; then the ragged rest.
#[inline(always)]
fn group_outputs<const N: usize>(
    out: &mut [f32],
    d: usize,
    dh: usize,
    values: &[f32],
    stride: usize,
    p: &[f32],
    steps: usize,
) {
    let p: [&[f32]; N] = std::array::from_fn(|g| &p[g * steps..][..steps]);
    let whole = dh - dh % LANES;
    for c in (0..whole).step_by(LANES) {
        group_lane_sums(&p, &values[c..], stride, &mut out[c..], d);
    }
    for (g, pg) in p.iter().enumerate() {
        for c in whole..dh {
            out[g * d + c] = pg
                .iter()
                .enumerate()
                .map(|(j, pj)| pj * values[j * stride + c])
                .sum::<f32>();
        }
    }
}

multiversion! {
    /// The backward of `attend` for one sequence: `dseq [T, 3d] +=
    /// ∂/∂[q | k | v]` from `dout [T, d]` and the saved `probs [H, T, T]`.
    /// With `dP = dout vᵀ` and `dS = P ∘ (dP − rowsum(P ∘ dP))`: `dv = Pᵀ dout`,
    /// `dq = scale · dS k`, `dk = scale · dSᵀ q`. `ds` holds H·T·T values of
    /// scratch for dS, `vt` `attend_scratch_len` for one head's values
    /// transposed (as `attend` transposes the keys). `dims` is (T, d, heads).
    pub fn attend_backward(seq: &[f32], dout: &[f32], probs: &[f32], dseq: &mut [f32], ds: &mut [f32], vt: &mut [f32], dims: (usize, usize, usize)) {
        let (steps, d, heads) = dims;
        let dh = d / heads;
        let stride = 3 * d;
        let lanes = steps.div_ceil(LANES) * LANES;
        let scale = 1.0 / (dh as f32).sqrt();
        let (vt, row) = vt[..(dh + 1) * lanes].split_at_mut(dh * lanes);
        for h in 0..heads {
            let ph = &probs[h * steps * steps..][..steps * steps];
            let dsh = &mut ds[h * steps * steps..][..steps * steps];
            transpose_rows(&seq[2 * d + h * dh..], stride, steps, dh, lanes, vt);
            for ((go, p), dsr) in dout.chunks_exact(d).zip(ph.chunks_exact(steps)).zip(dsh.chunks_exact_mut(steps)) {
                lane_dots(&go[h * dh..][..dh], vt, lanes, row);
                let along: f32 = p.iter().zip(row.iter()).map(|(pj, dj)| pj * dj).sum();
                for ((dsj, &pj), &dj) in dsr.iter_mut().zip(p).zip(row.iter()) {
                    *dsj = pj * (dj - along) * scale;
                }
            }
            let dsh = &*dsh;
            let (keys, queries, grads) = (&seq[d + h * dh..], &seq[h * dh..], &dout[h * dh..]);
            for (i, dr) in dseq.chunks_exact_mut(stride).enumerate() {
                let (dq, rest) = dr.split_at_mut(d);
                let (dk, dv) = rest.split_at_mut(d);
                add_weighted_rows(&mut dq[h * dh..][..dh], keys, stride, &dsh[i * steps..][..steps]);
                // Row i of dseq also takes key i's and value i's gradients:
                // column i of dS and of P, gathered into `row`.
                let col = &mut row[..steps];
                for (cv, dsr) in col.iter_mut().zip(dsh.chunks_exact(steps)) {
                    *cv = dsr[i];
                }
                add_weighted_rows(&mut dk[h * dh..][..dh], queries, stride, col);
                for (cv, pr) in col.iter_mut().zip(ph.chunks_exact(steps)) {
                    *cv = pr[i];
                }
                add_weighted_rows(&mut dv[h * dh..][..dh], grads, d, col);
            }
        }
    }
}

/// `kt[c·lanes + j] = x[j·stride + c]` for `j < rows`, `c < width`: rows of
/// `width` values, transposed into columns of `lanes`; the padding lanes are
/// zeroed so they hold no stale values of an earlier call.
#[inline(always)]
fn transpose_rows(
    x: &[f32],
    stride: usize,
    rows: usize,
    width: usize,
    lanes: usize,
    kt: &mut [f32],
) {
    assert!(rows <= lanes && (rows == 0 || (rows - 1) * stride + width <= x.len()));
    assert!(kt.len() >= width * lanes && lanes.is_multiple_of(LANES));
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 && lanes * stride < i32::MAX as usize {
        // SAFETY: the CPU has AVX-512F (`isa`), and the asserts above keep
        // every gathered index inside `x` and every store inside `kt`.
        unsafe { gather_columns(x, stride, (rows, width, lanes), kt) };
        return;
    }
    // Column by column, each column's lanes written whole (row by row the
    // stores land `lanes` apart and vectorise into scatters, which are
    // slow on AMD's cores).
    for (c, col) in kt[..width * lanes].chunks_exact_mut(lanes).enumerate() {
        let (head, pad) = col.split_at_mut(rows);
        for (j, v) in head.iter_mut().enumerate() {
            *v = x[j * stride + c];
        }
        pad.fill(0.0);
    }
}

/// `transpose_rows` on AVX-512, for `(rows, width, lanes)`: each column
/// of 16 lanes is one masked gather of the rows' values (lanes past `rows`
/// read nothing and hold 0) instead of 16 scalar copies.
///
/// # Safety
/// The CPU has AVX-512F; `(rows − 1)·stride + width ≤ x.len()`,
/// `width·lanes ≤ kt.len()`, `lanes` is a multiple of 16 at least `rows`,
/// and `lanes·stride` fits an i32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gather_columns(x: &[f32], stride: usize, shape: (usize, usize, usize), kt: &mut [f32]) {
    use std::arch::x86_64::*;
    let (rows, width, lanes) = shape;
    let s = stride as i32;
    let offsets = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(s),
    );
    for lc in (0..lanes).step_by(LANES) {
        let n = rows.saturating_sub(lc).min(LANES);
        let mask = ((1u32 << n) - 1) as __mmask16;
        for c in 0..width {
            let v = if n == 0 {
                _mm512_setzero_ps()
            } else {
                let base = x.as_ptr().add(lc * stride + c);
                _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, offsets, base)
            };
            _mm512_storeu_ps(kt.as_mut_ptr().add(c * lanes + lc), v);
        }
    }
}

/// `row[l] = Σ_c x[c] · kt[c·lanes + l]` over every lane: four partial sums
/// in registers (one kept in `row` would be a store-to-load chain, and a
/// single register one waits on each multiply-add's latency).
#[inline(always)]
fn lane_dots(x: &[f32], kt: &[f32], lanes: usize, row: &mut [f32]) {
    let n = x.len();
    for (lc, rch) in row[..lanes].chunks_exact_mut(LANES).enumerate() {
        let col = |c: usize| lane_array(&kt[c * lanes + lc * LANES..]);
        let mut acc = [[0.0f32; LANES]; 4];
        let mut quads = x.chunks_exact(4);
        for (g, xx) in (&mut quads).enumerate() {
            let [a0, a1, a2, a3] = &mut acc;
            axpy(a0, xx[0], col(4 * g));
            axpy(a1, xx[1], col(4 * g + 1));
            axpy(a2, xx[2], col(4 * g + 2));
            axpy(a3, xx[3], col(4 * g + 3));
        }
        let done = n - quads.remainder().len();
        for (c, &xc) in quads.remainder().iter().enumerate() {
            axpy(&mut acc[0], xc, col(done + c));
        }
        for l in 0..LANES {
            rch[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
        }
    }
}

/// `out[c] += Σ_j w[j] · x[j·stride + c]` for `c < out.len()`: whole lanes
/// in two partial sums in registers, then the ragged rest.
#[inline(always)]
fn add_weighted_rows(out: &mut [f32], x: &[f32], stride: usize, w: &[f32]) {
    let width = out.len();
    let whole = width - width % LANES;
    for c in (0..whole).step_by(LANES) {
        let at = |j: usize| lane_array(&x[j * stride + c..]);
        let mut acc = [[0.0f32; LANES]; 2];
        let mut pairs = w.chunks_exact(2);
        for (g, ww) in (&mut pairs).enumerate() {
            let [a0, a1] = &mut acc;
            axpy(a0, ww[0], at(2 * g));
            axpy(a1, ww[1], at(2 * g + 1));
        }
        if let [wl] = pairs.remainder() {
            axpy(&mut acc[0], *wl, at(w.len() - 1));
        }
        for l in 0..LANES {
            out[c + l] += acc[0][l] + acc[1][l];
        }
    }
    for (c, o) in out.iter_mut().enumerate().skip(whole) {
        *o += w
            .iter()
            .enumerate()
            .map(|(j, wj)| wj * x[j * stride + c])
            .sum::<f32>();
    }
}

/// The first LANES values of `x` as an array, which the loops over it
/// need to be unrolled into whole vectors.
#[inline(always)]
fn lane_array(x: &[f32]) -> &[f32; LANES] {
    x[..LANES].try_into().expect("LANES values")
}

/// `acc += a · k`, lane by lane.
#[inline(always)]
fn axpy(acc: &mut [f32; LANES], a: f32, k: &[f32; LANES]) {
    for l in 0..LANES {
        acc[l] += a * k[l];
    }
}

/// The largest of the lanes, pairwise in halves as `reduce` sums them.
#[inline(always)]
fn max_lanes(acc: [f32; LANES]) -> f32 {
    let m = |a: f32, b: f32| if a > b { a } else { b };
    let mut a8 = [0.0f32; 8];
    for l in 0..8 {
        a8[l] = m(acc[l], acc[l + 8]);
    }
    let mut a4 = [0.0f32; 4];
    for l in 0..4 {
        a4[l] = m(a8[l], a8[l + 4]);
    }
    m(m(a4[0], a4[2]), m(a4[1], a4[3]))
}

multiversion! {
    /// Softmax of one row in place (max-subtracted): the fusion weights.
    pub fn softmax(x: &mut [f32]) {
        let max = x.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mut sum = 0.0;
        for v in x.iter_mut() {
            *v = exp(*v - max);
            sum += *v;
        }
        let inv = 1.0 / sum;
        for v in x.iter_mut() {
            *v *= inv;
        }
    }
}

multiversion! {
    /// `y[i] += x[i]`.
    pub fn add_assign(y: &mut [f32], x: &[f32]) {
        for (a, b) in y.iter_mut().zip(x) {
            *a += b;
        }
    }
}

multiversion! {
    /// Fills each row of `y` (width `b.len()`) with `b`.
    pub fn fill_rows(y: &mut [f32], b: &[f32]) {
        for row in y.chunks_exact_mut(b.len()) {
            row.copy_from_slice(b);
        }
    }
}

multiversion! {
    /// Adds `b` to each row of `y` (width `b.len()`).
    pub fn add_rows(y: &mut [f32], b: &[f32]) {
        for row in y.chunks_exact_mut(b.len()) {
            for (a, c) in row.iter_mut().zip(b) {
                *a += c;
            }
        }
    }
}
