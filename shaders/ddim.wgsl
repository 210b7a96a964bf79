// One fused DDIM step (SPEC §4) over x [B, T, D], one thread per value:
// only target entries move (masked by their block code), from level k to k'.
//   x0 = x̂0(x, o, k) (clamped when clipping is on), ε̂ = ε̂(x, o, k) unclipped,
//   x' = sqrt(ᾱ(k'))·x0 + sqrt(1 − ᾱ(k') − σ²)·ε̂ + σ·z.
// The per-step coefficients are computed on the host in f64 exactly as the
// CPU sampler does and bound at a dynamic offset (one slot per step).

struct DdimParams {
    n: u32,
    dx: u32,
    m: u32,
    // 0 epsilon, 1 v_prediction, 2 sample.
    prediction: u32,
    clip_on: u32,
    clip: f32,
    _pad0: u32,
    _pad1: u32,
}

// Step is in prelude.wgsl.
@group(0) @binding(0) var<uniform> p: DdimParams;
@group(0) @binding(1) var<uniform> st: Step;
@group(0) @binding(2) var<storage, read> featmod: array<u32>;
@group(0) @binding(3) var<storage, read> codes: array<u32>;
@group(0) @binding(4) var<storage, read> o: array<f32>;
@group(0) @binding(5) var<storage, read> z: array<f32>;
@group(0) @binding(6) var<storage, read_write> cur: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.x + gid.y * nwg.x * 256u;
    if (idx >= p.n) {
        return;
    }
    let row = idx / p.dx;
    if (codes[row * p.m + featmod[idx % p.dx]] != 1u) {
        return;
    }
    let xv = cur[idx];
    let ov = o[idx];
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
    cur[idx] = next;
}
