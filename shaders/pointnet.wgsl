// PointNet encoder (SPEC §5): the last per-point layer fused with the
// max-pool over points. One thread per (cloud, channel) computes
// b + h[p] · W[channel] for every point p and keeps the maximum, so the
// [clouds, points, w_n] activation of the widest layer is never stored.
// The earlier per-point layers and the head MLP run through matmul.wgsl
// with its ReLU epilogue.

struct PoolParams {
    clouds: u32,
    points: u32,
    inp: u32,
    outd: u32,
    w_off: u32,
    b_off: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: PoolParams;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> h: array<f32>;
@group(0) @binding(3) var<storage, read_write> pooled: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 64u;
    if (idx >= p.clouds * p.outd) {
        return;
    }
    let c = idx / p.outd;
    let ch = idx % p.outd;
    let w = p.w_off + ch * p.inp;
    var best = -3.4028235e38;
    for (var q = 0u; q < p.points; q++) {
        let row = (c * p.points + q) * p.inp;
        var acc = 0.0;
        for (var k = 0u; k < p.inp; k++) {
            acc = fma(h[row + k], wts[w + k], acc);
        }
        best = max(best, acc + wts[p.b_off + ch]);
    }
    pooled[idx] = best;
}
