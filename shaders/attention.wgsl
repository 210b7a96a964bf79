// Fused bidirectional attention for short windows: one 64-thread workgroup
// per (batch element, head) computes the T×T scores, the row softmax and the
// product with V, keeping the scores in workgroup memory (T ≤ 48, so T² fits
// the 16 KiB every device offers). qkv: [B·T, 3d] as [q | k | v], heads are
// contiguous d_head slices; out: [B·T, d], heads concatenated.

struct AttentionParams {
    batch: u32,
    steps: u32,
    d: u32,
    heads: u32,
    dh: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
}

const MAX_T: u32 = 48u;

@group(0) @binding(0) var<uniform> p: AttentionParams;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read_write> o: array<f32>;

var<workgroup> s: array<f32, 2304>; // MAX_T²

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let bh = wg.x + wg.y * nwg.x;
    if (bh >= p.batch * p.heads) {
        return;
    }
    let b = bh / p.heads;
    let h = bh % p.heads;
    let t_len = p.steps;
    let stride = 3u * p.d;
    let base = b * t_len * stride + h * p.dh;
    for (var e = lid.x; e < t_len * t_len; e += 64u) {
        let i = e / t_len;
        let j = e % t_len;
        var acc = 0.0;
        for (var c = 0u; c < p.dh; c++) {
            acc = fma(qkv[base + i * stride + c], qkv[base + j * stride + p.d + c], acc);
        }
        s[e] = acc * p.scale;
    }
    workgroupBarrier();
    for (var i = lid.x; i < t_len; i += 64u) {
        var mx = s[i * t_len];
        for (var j = 1u; j < t_len; j++) {
            mx = max(mx, s[i * t_len + j]);
        }
        var sum = 0.0;
        for (var j = 0u; j < t_len; j++) {
            let v = exp(s[i * t_len + j] - mx);
            s[i * t_len + j] = v;
            sum += v;
        }
        let inv = 1.0 / sum;
        for (var j = 0u; j < t_len; j++) {
            s[i * t_len + j] *= inv;
        }
    }
    workgroupBarrier();
    for (var e = lid.x; e < t_len * p.dh; e += 64u) {
        let i = e / p.dh;
        let c = e % p.dh;
        var acc = 0.0;
        for (var j = 0u; j < t_len; j++) {
            acc = fma(s[i * t_len + j], qkv[base + j * stride + 2u * p.d + c], acc);
        }
        o[(b * t_len + i) * p.d + h * p.dh + c] = acc;
    }
}
