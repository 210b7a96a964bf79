// Tiled matmul with fused epilogues: y (+)= act(x · Wᵀ + b) (+ pos[t]).
// x: rows of inp values, W: [out, inp] (PyTorch layout) inside the flat
// weight buffer at w_off, b at b_off. x and y may be column ranges of wider
// rows (x_off, x_stride; y_off, y_stride): the fusion experts read their
// sense's span of x in place and the projections write their slot of z.
// One 16×16 workgroup computes a 32×64 tile of y (2×4 values per thread),
// stepping through inp in slices of 16 staged in workgroup memory, so each
// x and W value is read from global memory once per tile instead of once
// per output.

struct MatmulParams {
    rows: u32,
    inp: u32,
    outd: u32,
    w_off: u32,
    b_off: u32,
    flags: u32,
    // Window length T and the offset of `embed.pos` [max_len, out], for POS.
    steps: u32,
    pos_off: u32,
    // Value (r, k) of x is x[x_off + r * x_stride + k]; (r, c) of y likewise.
    x_off: u32,
    x_stride: u32,
    y_off: u32,
    y_stride: u32,
}

const BIAS: u32 = 1u;
const GELU: u32 = 2u;
const RELU: u32 = 4u;
// Adds pos[row % steps] after the activation (the embedding's h = fc2(..) + pos).
const POS: u32 = 8u;
// Adds the value y already holds (the transformer's residual stream).
const RESIDUAL: u32 = 16u;

@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

const BM: u32 = 32u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> xs: array<f32, 512>;  // [BM][BK]
var<workgroup> ws: array<f32, 1024>; // [BN][BK]

// tanh-GELU as x / (1 + e^(−2u)): the same function without tanh, whose
// large-argument behaviour differs between drivers. Clamped like the CPU exp.
fn gelu(v: f32) -> f32 {
    let u = 0.7978846 * (v + 0.044715 * v * v * v);
    return v / (1.0 + exp(clamp(-2.0 * u, -87.0, 88.0)));
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    var acc: array<f32, 8>;
    for (var k0 = 0u; k0 < p.inp; k0 += BK) {
        // Consecutive threads read consecutive k: coalesced loads.
        for (var i = 0u; i < 2u; i++) {
            let e = tid + i * 256u;
            let gr = row0 + e / BK;
            let gk = k0 + e % BK;
            var v = 0.0;
            if (gr < p.rows && gk < p.inp) {
                v = x[p.x_off + gr * p.x_stride + gk];
            }
            xs[e] = v;
        }
        for (var i = 0u; i < 4u; i++) {
            let e = tid + i * 256u;
            let gn = col0 + e / BK;
            let gk = k0 + e % BK;
            var v = 0.0;
            if (gn < p.outd && gk < p.inp) {
                v = wts[p.w_off + gn * p.inp + gk];
            }
            ws[e] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let a0 = xs[(lid.y * 2u) * BK + kk];
            let a1 = xs[(lid.y * 2u + 1u) * BK + kk];
            for (var j = 0u; j < 4u; j++) {
                let w = ws[(lid.x + 16u * j) * BK + kk];
                acc[j] = fma(a0, w, acc[j]);
                acc[4u + j] = fma(a1, w, acc[4u + j]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 2u; i++) {
        let r = row0 + lid.y * 2u + i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x + 16u * j;
            if (r < p.rows && c < p.outd) {
                let at = p.y_off + r * p.y_stride + c;
                var v = acc[i * 4u + j];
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
                if ((p.flags & RESIDUAL) != 0u) {
                    v += y[at];
                }
                y[at] = v;
            }
        }
    }
}
