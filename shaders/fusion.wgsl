// The fusion front-end (SPEC §9, docs/fusion.md) at inference. Before these
// kernels run, matmul.wgsl has written each sense's projected expert latent
// into z [R, S, a] and the anchor projection c [R, a]. Then:
//   context: c̄ of each window, the mean of c_t over the steps whose anchor
//            level is 0 (all steps if there is none); one thread per
//            (window, channel);
//   anchor:  channel-wise anchoring (eq. 1) in place on z; one 64-thread
//            workgroup per (row, sense);
//   fuse:    fusion over the present senses (softmax eq. 2, mean, max or
//            concat), the interaction with c_{t−1} (relaxed eq. 4, hard
//            eq. 3, none) and the fused part of the token, [y'_t,
//            emb(L_t^senses)]; one 64-thread workgroup per row.
// A sense is present at a step when its level is below K; levels come from
// the block codes exactly as in matmul.wgsl's token gather. Reductions go
// through workgroup memory, not subgroups (subgroup sizes differ between
// devices).

struct FusionParams {
    rows: u32,
    steps: u32,
    m: u32,
    k: u32,
    senses: u32,
    a: u32,
    // Modality index of the anchor.
    anchor: u32,
    // 0 softmax, 1 mean, 2 max, 3 concat.
    fuse: u32,
    // 0 relaxed, 1 hard, 2 none.
    interaction: u32,
    // Row stride of u and the column where y'_t starts.
    din: u32,
    u_off: u32,
    e: u32,
}

// Step is in prelude.wgsl.
@group(0) @binding(0) var<uniform> p: FusionParams;
@group(0) @binding(1) var<uniform> st: Step;
@group(0) @binding(2) var<storage, read> codes: array<u32>;
@group(0) @binding(3) var<storage, read> cond: array<u32>;
// The modality index of each sense, in `senses` order.
@group(0) @binding(4) var<storage, read> sense_of: array<u32>;
@group(0) @binding(5) var<storage, read> table: array<f32>;
@group(0) @binding(6) var<storage, read> c: array<f32>;
@group(0) @binding(7) var<storage, read_write> cbar: array<f32>;
@group(0) @binding(8) var<storage, read_write> z: array<f32>;
@group(0) @binding(9) var<storage, read_write> u: array<f32>;

// Limits of the workgroup arrays below; the host refuses larger models.
const MAX_A: u32 = 256u;
const MAX_W: u32 = 1024u;
const NEG_MAX: f32 = -3.4028235e38;

// The level entry (row, modality) is fed at: a condition at its own level,
// a target at the step's level, a discard at K (as matmul.wgsl's token).
fn level_of(entry: u32) -> u32 {
    let code = codes[entry];
    if (code == 0u) {
        return cond[entry];
    }
    if (code == 1u) {
        return st.target_level;
    }
    return p.k;
}

fn present(row: u32, s: u32) -> bool {
    return level_of(row * p.m + sense_of[s]) < p.k;
}

@compute @workgroup_size(64)
fn context(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 64u;
    if (idx >= (p.rows / p.steps) * p.a) {
        return;
    }
    let b = idx / p.a;
    let i = idx % p.a;
    var clean = false;
    for (var t = 0u; t < p.steps; t++) {
        clean = clean || level_of((b * p.steps + t) * p.m + p.anchor) == 0u;
    }
    // Summed in step order and divided once, as the CPU path.
    var s = 0.0;
    var n = 0u;
    for (var t = 0u; t < p.steps; t++) {
        let r = b * p.steps + t;
        if (!clean || level_of(r * p.m + p.anchor) == 0u) {
            s += c[r * p.a + i];
            n += 1u;
        }
    }
    cbar[idx] = s / f32(n);
}

var<workgroup> zs: array<f32, MAX_A>;
var<workgroup> row_max: array<f32, MAX_A>;
var<workgroup> row_inv: array<f32, MAX_A>;

// Eq. 1: z_j ← z_j · Σ_i softmax_l(c̄_i · z_l)_j. Each softmax row i is
// reduced once (its max and the inverse of its sum), then every j sums its
// a terms: 2a² exponentials per (row, sense) instead of a³.
@compute @workgroup_size(64)
fn anchor(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let rs = wg.x + wg.y * nwg.x;
    if (rs >= p.rows * p.senses) {
        return;
    }
    let base = rs * p.a;
    let cb = (rs / p.senses / p.steps) * p.a;
    for (var j = lid.x; j < p.a; j += 64u) {
        zs[j] = z[base + j];
    }
    workgroupBarrier();
    for (var i = lid.x; i < p.a; i += 64u) {
        let ci = cbar[cb + i];
        var mx = NEG_MAX;
        for (var l = 0u; l < p.a; l++) {
            mx = max(mx, ci * zs[l]);
        }
        var sum = 0.0;
        for (var l = 0u; l < p.a; l++) {
            sum += exp(ci * zs[l] - mx);
        }
        row_max[i] = mx;
        row_inv[i] = 1.0 / sum;
    }
    workgroupBarrier();
    for (var j = lid.x; j < p.a; j += 64u) {
        var acc = 0.0;
        for (var i = 0u; i < p.a; i++) {
            acc += exp(cbar[cb + i] * zs[j] - row_max[i]) * row_inv[i];
        }
        z[base + j] = zs[j] * acc;
    }
}

var<workgroup> y: array<f32, MAX_W>;
var<workgroup> red: array<f32, 64>;

fn reduce_sum(v: f32, t: u32) -> f32 {
    red[t] = v;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (t < s) {
            red[t] += red[t + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

// Channel j of the fused feature over the present senses (fuse 0–2; at
// least one sense is present).
fn fuse_channel(row: u32, j: u32) -> f32 {
    let zr = row * p.senses * p.a + j;
    if (p.fuse == 1u) {
        var n = 0.0;
        for (var s = 0u; s < p.senses; s++) {
            n += select(0.0, 1.0, present(row, s));
        }
        var acc = 0.0;
        for (var s = 0u; s < p.senses; s++) {
            if (present(row, s)) {
                acc += z[zr + s * p.a] / n;
            }
        }
        return acc;
    }
    var mx = NEG_MAX;
    for (var s = 0u; s < p.senses; s++) {
        if (present(row, s)) {
            mx = max(mx, z[zr + s * p.a]);
        }
    }
    if (p.fuse == 2u) {
        return mx;
    }
    var sum = 0.0;
    for (var s = 0u; s < p.senses; s++) {
        if (present(row, s)) {
            sum += exp(z[zr + s * p.a] - mx);
        }
    }
    var acc = 0.0;
    for (var s = 0u; s < p.senses; s++) {
        if (present(row, s)) {
            let v = z[zr + s * p.a];
            acc += exp(v - mx) / sum * v;
        }
    }
    return acc;
}

@compute @workgroup_size(64)
fn fuse(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wg.x + wg.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let tid = lid.x;
    var any = false;
    for (var s = 0u; s < p.senses; s++) {
        any = any || present(row, s);
    }
    // Concat keeps one a-wide block per sense (an absent one as zeros); the
    // other fusions give one block.
    let blocks = select(1u, p.senses, p.fuse == 3u);
    let width = blocks * p.a;
    for (var j = tid; j < width; j += 64u) {
        var v = 0.0;
        if (any && p.fuse == 3u && present(row, j / p.a)) {
            v = z[row * p.senses * p.a + j];
        } else if (any && p.fuse != 3u) {
            v = fuse_channel(row, j);
        }
        y[j] = v;
    }
    workgroupBarrier();
    // c_{t−1}, with c_{−1} = c_0.
    var prev = row;
    if (row % p.steps > 0u) {
        prev = row - 1u;
    }
    let cp = prev * p.a;
    var q = 0.0;
    for (var j = tid; j < p.a; j += 64u) {
        q += c[cp + j] * c[cp + j];
    }
    let n2 = reduce_sum(q, tid);
    let out = row * p.din + p.u_off;
    for (var blk = 0u; blk < blocks; blk++) {
        var d = 0.0;
        for (var j = tid; j < p.a; j += 64u) {
            d += y[blk * p.a + j] * c[cp + j];
        }
        let yc = reduce_sum(d, tid);
        // Below a norm of 1e-12, c_{t−1} gives no direction: no projection.
        let project = (p.interaction == 1u || (p.interaction == 0u && yc < 0.0)) && sqrt(n2) > 1e-12;
        let alpha = yc / n2;
        for (var j = tid; j < p.a; j += 64u) {
            var v = y[blk * p.a + j];
            if (project) {
                v -= alpha * c[cp + j];
            }
            u[out + blk * p.a + j] = v;
        }
    }
    // L^senses: 0 when any sense is present, else K (and y' = 0 above).
    let level = select(p.k, 0u, any);
    for (var i = tid; i < p.e; i += 64u) {
        u[out + width + i] = table[level * p.e + i];
    }
}
