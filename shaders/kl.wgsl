// Anomaly KL reduction (SPEC §4, MDF eq. 2). `kl`: one thread per scored
// entry of a chunk (sweep and isolated sweep: the one scored entry of each
// window; global: every entry), ‖ε − ε̂‖² over the entry's d_m features, times the level's
// KL weight, over d_m, into contrib [|I|, B, T, M] at the job's slot.
// `accumulate`: score[b, t, m] += Σ_l contrib[l, b, t, m], one thread per
// score, so no two threads ever write the same value (no atomics needed).

// JobParams and Level are in prelude.wgsl.
@group(0) @binding(0) var<uniform> p: JobParams;
@group(0) @binding(1) var<storage, read> abar: array<f32>;
@group(0) @binding(2) var<storage, read> lv: array<Level>;
// (feature offset, d_m) per modality.
@group(0) @binding(3) var<storage, read> span: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read> xn: array<f32>;
@group(0) @binding(5) var<storage, read> o: array<f32>;
@group(0) @binding(6) var<storage, read> eps: array<f32>;
@group(0) @binding(7) var<storage, read_write> contrib: array<f32>;
@group(0) @binding(8) var<storage, read_write> score: array<f32>;

fn eps_hat(xv: f32, ov: f32, sa: f32, s1: f32) -> f32 {
    if (p.prediction == 0u) {
        return ov;
    }
    if (p.prediction == 1u) {
        return s1 * xv + sa * ov;
    }
    // A clean entry (ᾱ = 1) holds no noise; as the CPU path, ε̂ = 0 there.
    if (s1 == 0.0) {
        return 0.0;
    }
    return (xv - sa * ov) / s1;
}

@compute @workgroup_size(256)
fn kl(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 256u;
    let tm = p.steps * p.m;
    var w: u32;
    var e: u32;
    var slot: u32;
    if (p.mode != 1u) {
        w = idx;
        slot = p.job0 + w;
        e = slot % tm;
    } else {
        w = idx / tm;
        e = idx % tm;
        slot = (p.job0 + w) * tm + e;
    }
    if (w >= p.windows || p.job0 + w >= p.jobs) {
        return;
    }
    let t = e / p.m;
    let sp = span[e % p.m];
    let l = slot / (p.batch * tm);
    let b = (slot / tm) % p.batch;
    let a = abar[lv[l].level];
    let sa = sqrt(a);
    let s1 = sqrt(1.0 - a);
    let at = (w * p.steps + t) * p.dx + sp.x;
    let src = (b * p.steps + t) * p.dx + sp.x;
    var err = 0.0;
    for (var j = 0u; j < sp.y; j++) {
        let dv = eps[src + j] - eps_hat(xn[at + j], o[at + j], sa, s1);
        err = fma(dv, dv, err);
    }
    contrib[slot] = lv[l].weight * err / f32(sp.y);
}

@compute @workgroup_size(256)
fn accumulate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 256u;
    let n = p.batch * p.steps * p.m;
    if (idx >= n) {
        return;
    }
    var s = score[idx];
    for (var l = 0u; l < p.n_levels; l++) {
        s += contrib[l * n + idx];
    }
    score[idx] = s;
}
