// Level embedding and input assembly (SPEC §3 steps 1–2):
// u[row] = concat_m [x[row, span_m], emb(L[row, m])], one thread per value.
// The level of each entry comes from its block (SPEC §4): a condition is fed
// at its own level, a target at the step's level, a discard at K; a plain
// forward uploads its levels as conditions. The embeddings are a [K+1, E]
// table uploaded once, so this is a gather. Each trunk has its own column
// map: an FDP base sees its hidden modalities as 0 at level K (SPEC §8), and
// a fused model's sense part of the token is written by fusion.wgsl.

struct AssembleParams {
    rows: u32,
    din: u32,
    dx: u32,
    m: u32,
    e: u32,
    k: u32,
    _pad0: u32,
    _pad1: u32,
}

// colmap[c] = (modality, source | flags): source is a feature index of x,
// or an embedding index when EMB is set. HIDE: the modality is hidden from
// this trunk (value 0, level K). SKIP: another kernel writes the column.
const EMB: u32 = 0x80000000u;
const HIDE: u32 = 0x40000000u;
const SKIP: u32 = 0x20000000u;

// Step is in prelude.wgsl.
@group(0) @binding(0) var<uniform> p: AssembleParams;
@group(0) @binding(1) var<uniform> st: Step;
@group(0) @binding(2) var<storage, read> colmap: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> table: array<f32>;
@group(0) @binding(4) var<storage, read> x: array<f32>;
@group(0) @binding(5) var<storage, read> codes: array<u32>;
@group(0) @binding(6) var<storage, read> cond: array<u32>;
@group(0) @binding(7) var<storage, read_write> u: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 256u;
    if (idx >= p.rows * p.din) {
        return;
    }
    let row = idx / p.din;
    let cm = colmap[idx % p.din];
    if ((cm.y & SKIP) != 0u) {
        return;
    }
    let hide = (cm.y & HIDE) != 0u;
    let src = cm.y & ~(EMB | HIDE);
    if ((cm.y & EMB) == 0u) {
        if (hide) {
            u[idx] = 0.0;
        } else {
            u[idx] = x[row * p.dx + src];
        }
        return;
    }
    let entry = row * p.m + cm.x;
    let code = codes[entry];
    var level = p.k;
    if (!hide && code == 0u) {
        level = cond[entry];
    } else if (!hide && code == 1u) {
        level = st.target_level;
    }
    u[idx] = table[level * p.e + src];
}
