// The tiled product y (+)= act(x' · Wᵀ + b) (+ pos[t]) and what is fused
// around it, so that a transformer block is four dispatches and everything
// outside the blocks three (docs/gpu.md, "Dispatches").
// x: rows of inp values, W: [out, inp] (PyTorch layout) inside the flat
// weight buffer at w_off, b at b_off. x and y may be column ranges of wider
// rows (x_off, x_stride; y_off, y_stride): the fusion experts read their
// sense's span of x in place and the projections write their slot of z.
// One 16×16 workgroup computes a 32×64 tile of y (2×4 values per thread),
// stepping through inp in slices of 16 staged in workgroup memory, so each
// x and W value is read from global memory once per tile instead of once
// per output.
//
// x' is x, or with NORM its rows' LayerNorm: each workgroup first takes the
// mean and 1/std of its 32 rows over all inp columns (the full row, not the
// tile's slice) and normalises x as it stages it, so no normalised copy of
// the stream is written and read back.
//
// Entry points, one kernel each (src/gpu/kernels.rs):
// - main: the product with the epilogues of `flags`;
// - embed: x' is the token u of SPEC §3 steps 1–2, gathered from the window,
//   the block codes and the level-embedding table as it is staged (the
//   embedding's fc1, which is then also the assembly);
// - attention: one workgroup per (head, group of windows) computes that
//   head's q, k and v for the windows' rows into y ([q | k | v] rows of 3d),
//   then the scores, softmax and V product from there, writing the head's
//   output over its q columns;
// - ddim: the head's product with one DDIM step (SPEC §4) as its epilogue,
//   updating the state y in place.

struct MatmulParams {
    rows: u32,
    inp: u32,
    outd: u32,
    w_off: u32,
    b_off: u32,
    flags: u32,
    // Window length T (POS, attention) and the offset of `embed.pos`
    // [max_len, out], for POS.
    steps: u32,
    pos_off: u32,
    // Value (r, k) of x is x[x_off + r * x_stride + k]; (r, c) of y likewise.
    x_off: u32,
    x_stride: u32,
    y_off: u32,
    y_stride: u32,
    // NORM: the LayerNorm's weight and bias (inp values each).
    norm_w: u32,
    norm_b: u32,
    // embed and ddim: modalities M, features per row of the window D, and
    // for embed the level-embedding width E and K.
    m: u32,
    dx: u32,
    e: u32,
    k: u32,
    // attention: heads of width dh (heads · dh = d, outd = 3d), 1/sqrt(dh),
    // windows per workgroup.
    heads: u32,
    dh: u32,
    scale: f32,
    group: u32,
    // ddim: 0 epsilon, 1 v_prediction, 2 sample; x̂0 clipped to ±clip.
    prediction: u32,
    clip_on: u32,
    clip: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const BIAS: u32 = 1u;
const GELU: u32 = 2u;
const RELU: u32 = 4u;
// Adds pos[row % steps] after the activation (the embedding's h = fc2(..) + pos).
const POS: u32 = 8u;
// Adds the value y already holds (the transformer's residual stream).
const RESIDUAL: u32 = 16u;
// LayerNorm of x's rows as the prologue (eps 1e-5, biased variance, affine).
const NORM: u32 = 32u;

// Bindings 0–3 are every entry point's; the others are per entry point,
// and two variables may share a number because no entry point uses both.
@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
// embed and ddim: the sampling step (prelude.wgsl) and the block codes [rows, M].
@group(0) @binding(4) var<uniform> st: Step;
@group(0) @binding(5) var<storage, read> codes: array<u32>;
// embed: condition levels [rows, M], the token's column map, the [K+1, E]
// level embeddings and the window [rows, D]; x holds the columns another
// kernel writes (a fused model's senses, fusion.wgsl).
@group(0) @binding(6) var<storage, read> cond: array<u32>;
@group(0) @binding(7) var<storage, read> colmap: array<vec2<u32>>;
@group(0) @binding(8) var<storage, read> table: array<f32>;
@group(0) @binding(9) var<storage, read> win: array<f32>;
// ddim: the modality of each feature, and z for σ > 0.
@group(0) @binding(6) var<storage, read> featmod: array<u32>;
@group(0) @binding(7) var<storage, read> z: array<f32>;

const BM: u32 = 32u;
const BN: u32 = 64u;
const BK: u32 = 16u;
// A product column that is its own W row (every entry point but attention).
const ALL: u32 = 0xffffffffu;
// The longest window attention takes: its T×T scores live in workgroup
// memory beside the product's tiles (src/gpu/mod.rs, MAX_STEPS).
const MAX_T: u32 = 48u;

var<workgroup> xs: array<f32, 512>;  // [BM][BK]
var<workgroup> ws: array<f32, 1024>; // [BN][BK]
var<workgroup> mean: array<f32, 32>; // [BM]
var<workgroup> rstd: array<f32, 32>; // [BM]
var<workgroup> scores: array<f32, MAX_T * MAX_T>; // attention only

// colmap[c] = (modality, source | flags): source is a feature index of the
// window, or an embedding index when EMB is set. HIDE: the modality is
// hidden from this trunk (value 0, level K; the FDP base view, SPEC §8).
// SKIP: another kernel writes the column into x.
const EMB: u32 = 0x80000000u;
const HIDE: u32 = 0x40000000u;
const SKIP: u32 = 0x20000000u;

// tanh-GELU as x / (1 + e^(−2u)): the same function without tanh, whose
// large-argument behaviour differs between drivers. Clamped like the CPU exp.
fn gelu(v: f32) -> f32 {
    let u = 0.7978846 * (v + 0.044715 * v * v * v);
    return v / (1.0 + exp(clamp(-2.0 * u, -87.0, 88.0)));
}

// Mean and 1/std over all inp columns of the tile's rows row0 … row0 + 31
// (those below row_end) into mean and rstd: 8 threads per row, two passes
// (mean, then squared deviations) as the CPU reference, so large means do
// not cancel. The partial sums meet in ws, which is free until the product
// stages its first slice; workgroup memory rather than subgroup operations,
// whose sizes differ between devices (8 on lavapipe, 32 or 64 elsewhere).
fn row_stats(row0: u32, row_end: u32, tid: u32) {
    let lr = tid / 8u;
    let lane = tid % 8u;
    let r = row0 + lr;
    let base = p.x_off + r * p.x_stride;
    var s = 0.0;
    if (r < row_end) {
        for (var i = lane; i < p.inp; i += 8u) {
            s += x[base + i];
        }
    }
    ws[tid] = s;
    workgroupBarrier();
    if (lane == 0u) {
        var t = 0.0;
        for (var i = 0u; i < 8u; i++) {
            t += ws[tid + i];
        }
        mean[lr] = t / f32(p.inp);
    }
    workgroupBarrier();
    let mu = mean[lr];
    var q = 0.0;
    if (r < row_end) {
        for (var i = lane; i < p.inp; i += 8u) {
            let dv = x[base + i] - mu;
            q += dv * dv;
        }
    }
    ws[tid] = q;
    workgroupBarrier();
    if (lane == 0u) {
        var t = 0.0;
        for (var i = 0u; i < 8u; i++) {
            t += ws[tid + i];
        }
        rstd[lr] = 1.0 / sqrt(t / f32(p.inp) + 1e-5);
    }
    workgroupBarrier();
}

// x'(r, k) for the tile row lr = r − row0, with the norm's weight g and
// bias b of column k: zero outside the product.
fn load_x(r: u32, row_end: u32, lr: u32, k: u32, g: f32, b: f32) -> f32 {
    if (r >= row_end || k >= p.inp) {
        return 0.0;
    }
    let v = x[p.x_off + r * p.x_stride + k];
    if ((p.flags & NORM) != 0u) {
        return (v - mean[lr]) * rstd[lr] * g + b;
    }
    return v;
}

// The W row (and y column) of product column c: c, or for attention's head
// h the place of c in [q | k | v], whose heads are contiguous dh slices.
fn w_row(c: u32, head: u32) -> u32 {
    if (head == ALL) {
        return c;
    }
    return (c / p.dh) * (p.heads * p.dh) + head * p.dh + c % p.dh;
}

// One slice k0 … k0 + 15 of the product with xs already staged by the
// caller: stages W's slice for columns col0 … col0 + 63 (those below cols),
// then accumulates. Consecutive threads read consecutive k: coalesced loads.
// Threads whose two rows are both past row_end skip the sums, which a short
// window's tile (T = 10 of 32 rows) would otherwise spend mostly on padding.
// acc holds the thread's 2×4 sums, a function variable of the caller (a
// private one need not stay in registers).
fn slice(acc: ptr<function, array<f32, 8>>, k0: u32, row0: u32, row_end: u32, col0: u32, cols: u32, head: u32, lid: vec3<u32>, tid: u32) {
    for (var i = 0u; i < 4u; i++) {
        let e = tid + i * 256u;
        let c = col0 + e / BK;
        let gk = k0 + e % BK;
        var v = 0.0;
        if (c < cols && gk < p.inp) {
            v = wts[p.w_off + w_row(c, head) * p.inp + gk];
        }
        ws[e] = v;
    }
    workgroupBarrier();
    if (row0 + lid.y * 2u < row_end) {
        for (var kk = 0u; kk < BK; kk++) {
            let a0 = xs[(lid.y * 2u) * BK + kk];
            let a1 = xs[(lid.y * 2u + 1u) * BK + kk];
            for (var j = 0u; j < 4u; j++) {
                let w = ws[(lid.x + 16u * j) * BK + kk];
                (*acc)[j] = fma(a0, w, (*acc)[j]);
                (*acc)[4u + j] = fma(a1, w, (*acc)[4u + j]);
            }
        }
    }
    workgroupBarrier();
}

// The thread's sums of tile (row0, col0) of x' · Wᵀ; with NORM the caller
// has taken the rows' statistics (row_stats).
fn product(row0: u32, row_end: u32, col0: u32, cols: u32, head: u32, lid: vec3<u32>, tid: u32) -> array<f32, 8> {
    var acc: array<f32, 8>;
    for (var k0 = 0u; k0 < p.inp; k0 += BK) {
        // A thread stages the same column k of two rows (256 is a multiple
        // of BK), so it reads the norm's weight and bias once.
        let k = k0 + tid % BK;
        var g = 1.0;
        var b = 0.0;
        if ((p.flags & NORM) != 0u && k < p.inp) {
            g = wts[p.norm_w + k];
            b = wts[p.norm_b + k];
        }
        for (var i = 0u; i < 2u; i++) {
            let e = tid + i * 256u;
            xs[e] = load_x(row0 + e / BK, row_end, e / BK, k, g, b);
        }
        slice(&acc, k0, row0, row_end, col0, cols, head, lid, tid);
    }
    return acc;
}

// Product value (r, c), the thread's sum, with bias, activation and
// position.
fn activate(sum: f32, r: u32, c: u32) -> f32 {
    var v = sum;
    if ((p.flags & BIAS) != 0u) {
        v += wts[p.b_off + c];
    }
    if ((p.flags & GELU) != 0u) {
        v = gelu(v);
    }
    if ((p.flags & RELU) != 0u) {
        v = max(v, 0.0);
    }
    if ((p.flags & POS) != 0u) {
        v += wts[p.pos_off + (r % p.steps) * p.outd + c];
    }
    return v;
}

// The epilogues of flags, the tile (row0, col0) of the thread's sums acc
// into y.
fn store(acc: array<f32, 8>, row0: u32, col0: u32, lid: vec3<u32>) {
    for (var i = 0u; i < 2u; i++) {
        let r = row0 + lid.y * 2u + i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x + 16u * j;
            if (r < p.rows && c < p.outd) {
                let at = p.y_off + r * p.y_stride + c;
                var v = activate(acc[i * 4u + j], r, c);
                if ((p.flags & RESIDUAL) != 0u) {
                    v += y[at];
                }
                y[at] = v;
            }
        }
    }
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    if ((p.flags & NORM) != 0u) {
        row_stats(row0, p.rows, tid);
    }
    store(product(row0, p.rows, col0, p.outd, ALL, lid, tid), row0, col0, lid);
}

// Token value u(r, c) (SPEC §3 steps 1–2): the level of each entry comes
// from its block (SPEC §4): a condition is fed at its own level, a target at
// the step's level, a discard at K; a plain forward uploads its levels as
// conditions. The embeddings are a [K+1, E] table uploaded once, so this is
// a gather.
fn token(r: u32, c: u32) -> f32 {
    if (r >= p.rows || c >= p.inp) {
        return 0.0;
    }
    let cm = colmap[c];
    if ((cm.y & SKIP) != 0u) {
        return x[p.x_off + r * p.x_stride + c];
    }
    let hide = (cm.y & HIDE) != 0u;
    let src = cm.y & ~(EMB | HIDE);
    if ((cm.y & EMB) == 0u) {
        if (hide) {
            return 0.0;
        }
        return win[r * p.dx + src];
    }
    let entry = r * p.m + cm.x;
    let code = codes[entry];
    var level = p.k;
    if (!hide && code == 0u) {
        level = cond[entry];
    } else if (!hide && code == 1u) {
        level = st.target_level;
    }
    return table[level * p.e + src];
}

// The embedding's fc1 over the tokens it gathers: the assembly costs no
// dispatch and the token matrix is never written (but a fused model's
// sense columns, which fusion.wgsl writes into x).
@compute @workgroup_size(16, 16)
fn embed(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    var acc: array<f32, 8>;
    for (var k0 = 0u; k0 < p.inp; k0 += BK) {
        for (var i = 0u; i < 2u; i++) {
            let e = tid + i * 256u;
            xs[e] = token(row0 + e / BK, k0 + e % BK);
        }
        slice(&acc, k0, row0, p.rows, col0, p.outd, ALL, lid, tid);
    }
    store(acc, row0, col0, lid);
}

// Fused bidirectional attention of block norm1 → qkv → attn for short
// windows (T ≤ MAX_T), one workgroup per (head, group of p.group windows):
// as many whole windows as fill a 32-row tile of the product (one window
// for T > 32), so that short windows do not leave most of a tile's rows
// empty. The head's q, k, v of the group's rows go through y because 3·rows·dh
// values do not fit beside the scores in workgroup memory; only this
// workgroup reads what it wrote there, so a workgroup-scope storage barrier
// orders it. The output overwrites the head's q columns, which the scores
// no longer need: proj reads it there (columns 0 … d − 1 of the qkv rows).
@compute @workgroup_size(16, 16)
fn attention(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let t_len = p.steps;
    let windows = p.rows / t_len;
    let groups = (windows + p.group - 1u) / p.group;
    let gh = wg.x + wg.y * nwg.x;
    if (gh >= groups * p.heads) {
        return;
    }
    let h = gh % p.heads;
    let w0 = (gh / p.heads) * p.group;
    let nw = min(p.group, windows - w0);
    let first = w0 * t_len;
    let end = first + nw * t_len;
    let cols = 3u * p.dh;
    for (var row0 = first; row0 < end; row0 += BM) {
        if ((p.flags & NORM) != 0u) {
            row_stats(row0, end, tid);
        }
        for (var col0 = 0u; col0 < cols; col0 += BN) {
            let acc = product(row0, end, col0, cols, h, lid, tid);
            for (var i = 0u; i < 2u; i++) {
                let r = row0 + lid.y * 2u + i;
                for (var j = 0u; j < 4u; j++) {
                    let c = col0 + lid.x + 16u * j;
                    if (r < end && c < cols) {
                        let oc = w_row(c, h);
                        y[p.y_off + r * p.y_stride + oc] = activate(acc[i * 4u + j], r, oc);
                    }
                }
            }
        }
    }
    storageBarrier();
    // Score row s (of nw·T) is query row first + s against the keys of its
    // window, which starts at first + (s / T)·T.
    let d = p.heads * p.dh;
    let stride = p.y_stride;
    let base = p.y_off + first * stride + h * p.dh;
    for (var e = tid; e < nw * t_len * t_len; e += 256u) {
        let s = e / t_len;
        let kj = s - s % t_len + e % t_len;
        var a = 0.0;
        for (var c = 0u; c < p.dh; c++) {
            a = fma(y[base + s * stride + c], y[base + kj * stride + d + c], a);
        }
        scores[e] = a * p.scale;
    }
    workgroupBarrier();
    for (var s = tid; s < nw * t_len; s += 256u) {
        let at = s * t_len;
        var mx = scores[at];
        for (var j = 1u; j < t_len; j++) {
            mx = max(mx, scores[at + j]);
        }
        var sum = 0.0;
        for (var j = 0u; j < t_len; j++) {
            let v = exp(scores[at + j] - mx);
            scores[at + j] = v;
            sum += v;
        }
        let inv = 1.0 / sum;
        for (var j = 0u; j < t_len; j++) {
            scores[at + j] *= inv;
        }
    }
    // Every q read of the scores is before this barrier, every write of the
    // output after it.
    workgroupBarrier();
    for (var e = tid; e < nw * t_len * p.dh; e += 256u) {
        let s = e / p.dh;
        let c = e % p.dh;
        let k0 = s - s % t_len;
        var a = 0.0;
        for (var j = 0u; j < t_len; j++) {
            a = fma(scores[s * t_len + j], y[base + (k0 + j) * stride + 2u * d + c], a);
        }
        y[base + s * stride + c] = a;
    }
}

// The head o = out(norm(h)) with one DDIM step of the target entries as its
// epilogue: x̂0 = x̂0(x, o, k) (clamped when clipping is on), ε̂ = ε̂(x, o, k)
// unclipped, x' = sqrt(ᾱ(k'))·x0 + sqrt(1 − ᾱ(k') − σ²)·ε̂ + σ·z, with x
// the state y [rows, D] (dense), updated in place: only the thread that
// computes o(r, c) reads or writes x(r, c). The per-step coefficients are
// computed on the host in f64 exactly as the CPU sampler does and bound at
// a dynamic offset (one slot per step).
@compute @workgroup_size(16, 16)
fn ddim(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    if ((p.flags & NORM) != 0u) {
        row_stats(row0, p.rows, tid);
    }
    let acc = product(row0, p.rows, col0, p.outd, ALL, lid, tid);
    for (var i = 0u; i < 2u; i++) {
        let r = row0 + lid.y * 2u + i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x + 16u * j;
            if (r >= p.rows || c >= p.outd || codes[r * p.m + featmod[c]] != 1u) {
                continue;
            }
            let idx = r * p.outd + c;
            let ov = activate(acc[i * 4u + j], r, c);
            let xv = y[idx];
            var x0: f32;
            var eps: f32;
            if (p.prediction == 0u) {
                x0 = (xv - st.sqrt_1ma * ov) / st.sqrt_a;
                eps = ov;
            } else if (p.prediction == 1u) {
                x0 = st.sqrt_a * xv - st.sqrt_1ma * ov;
                eps = st.sqrt_1ma * xv + st.sqrt_a * ov;
            } else {
                x0 = ov;
                eps = (xv - st.sqrt_a * ov) / st.sqrt_1ma;
            }
            if (p.clip_on != 0u) {
                x0 = clamp(x0, -p.clip, p.clip);
            }
            var next = st.c_x0 * x0 + st.c_eps * eps;
            if (st.sigma > 0.0) {
                next += st.sigma * z[st.z_off + idx];
            }
            y[idx] = next;
        }
    }
}
