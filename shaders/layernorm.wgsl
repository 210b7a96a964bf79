// LayerNorm over rows (eps 1e-5, biased variance, affine), one 64-thread
// workgroup per row. Two passes (mean, then squared deviations) as the CPU
// reference, so large means do not cancel. The reduction goes through
// workgroup memory rather than subgroup operations: subgroup sizes differ
// between devices (8 on lavapipe, 32 or 64 elsewhere).

struct LayerNormParams {
    rows: u32,
    dim: u32,
    w_off: u32,
    b_off: u32,
}

@group(0) @binding(0) var<uniform> p: LayerNormParams;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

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

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wg.x + wg.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let t = lid.x;
    let base = row * p.dim;
    var s = 0.0;
    for (var i = t; i < p.dim; i += 64u) {
        s += x[base + i];
    }
    let mean = reduce_sum(s, t) / f32(p.dim);
    var q = 0.0;
    for (var i = t; i < p.dim; i += 64u) {
        let dv = x[base + i] - mean;
        q += dv * dv;
    }
    let inv = 1.0 / sqrt(reduce_sum(q, t) / f32(p.dim) + 1e-5);
    for (var i = t; i < p.dim; i += 64u) {
        y[base + i] = (x[base + i] - mean) * inv * wts[p.w_off + i] + wts[p.b_off + i];
    }
}
