// Fused forward noising (SPEC §2) for the anomaly corruptions, one thread
// per value of the corrupted batch xn [W, T, D]: every entry gets its own
// level from the level matrix, x^k = sqrt(ᾱ(k))·x0 + sqrt(1 − ᾱ(k))·ε, and
// level 0 returns x0 unchanged. ᾱ is read from the schedule table on the
// device. The level matrix is generated here as well, one thread per entry,
// and written as the condition levels the embedding's token gather reads:
//   sweep (mode 0): window w is job (l, b, t, m): only (t, m) at I[l];
//   global (mode 1): window w is job (l, b): every entry at I[l];
//   isolated (mode 2): as the sweep, and the other modalities of step t at K.

// JobParams and Level are in prelude.wgsl.
@group(0) @binding(0) var<uniform> p: JobParams;
@group(0) @binding(1) var<storage, read> abar: array<f32>;
@group(0) @binding(2) var<storage, read> lv: array<Level>;
@group(0) @binding(3) var<storage, read> featmod: array<u32>;
@group(0) @binding(4) var<storage, read> x0: array<f32>;
@group(0) @binding(5) var<storage, read> eps: array<f32>;
@group(0) @binding(6) var<storage, read_write> xn: array<f32>;
@group(0) @binding(7) var<storage, read_write> cond: array<u32>;

// The level of entry (t, m) of window w; 0 for the padding windows of the
// last chunk.
fn level_of(w: u32, t: u32, m: u32) -> u32 {
    let job = p.job0 + w;
    if (job >= p.jobs) {
        return 0u;
    }
    let tm = p.steps * p.m;
    if (p.mode != 1u) {
        let l = job / (p.batch * tm);
        let e = job % tm;
        if (e == t * p.m + m) {
            return lv[l].level;
        }
        if (p.mode == 2u && e / p.m == t) {
            return p.top;
        }
        return 0u;
    }
    return lv[job / p.batch].level;
}

// The batch element whose clean window window w corrupts.
fn source_of(w: u32) -> u32 {
    let job = min(p.job0 + w, p.jobs - 1u);
    if (p.mode != 1u) {
        return (job / (p.steps * p.m)) % p.batch;
    }
    return job % p.batch;
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 256u;
    let per = p.steps * p.dx;
    if (idx < p.windows * p.steps * p.m) {
        let w = idx / (p.steps * p.m);
        let t = (idx / p.m) % p.steps;
        cond[idx] = level_of(w, t, idx % p.m);
    }
    if (idx >= p.windows * per) {
        return;
    }
    let w = idx / per;
    let t = (idx / p.dx) % p.steps;
    let src = source_of(w) * per + idx % per;
    let k = level_of(w, t, featmod[idx % p.dx]);
    if (k == 0u) {
        xn[idx] = x0[src];
    } else {
        let a = abar[k];
        xn[idx] = sqrt(a) * x0[src] + sqrt(1.0 - a) * eps[src];
    }
}
