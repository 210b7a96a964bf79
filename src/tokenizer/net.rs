//! The two networks of SPEC §5 on flat buffers: the PointNet encoder
//! (per-point MLP, max-pool, head MLP) and the ConcatSquash decoder, each a
//! forward that keeps what its backward needs and a backward that
//! accumulates parameter gradients.

use super::layout::TokLayout;
use super::ops::{self, CslSaved};

/// Activations of one encoder forward, and the backward's scratch. A
/// trainer keeps one and runs `encoder_forward_into` on it every step: the
/// per-point buffers are tens of megabytes, and allocating them afresh
/// each step costs more in page faults than the products themselves.
#[derive(Default)]
pub struct EncoderActs {
    /// Output of every per-point layer, `[batch·n, w_j]` (after its ReLU).
    pub mlp: Vec<Vec<f32>>,
    /// Winning point per cloud and channel of the max-pool.
    pub arg: Vec<u32>,
    /// The pooled features, `[batch, w_n]`.
    pub pooled: Vec<f32>,
    /// Output of every head layer, `[batch, ·]`; the last is `z`.
    pub head: Vec<Vec<f32>>,
    /// The backward's per-point gradients, two buffers used in turn.
    back: [Vec<f32>; 2],
}

impl EncoderActs {
    pub fn z(&self) -> &[f32] {
        self.head.last().expect("the head has at least one layer")
    }
}

/// `buf` holding `len` values, reusing its allocation; the values are the
/// caller's to overwrite.
fn sized(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    buf.resize(len, 0.0);
    &mut buf[..len]
}

/// Encodes affine-mapped points `x: [batch, n, 3]`.
pub fn encoder_forward(
    params: &[f32],
    lay: &TokLayout,
    x: &[f32],
    batch: usize,
    n: usize,
) -> EncoderActs {
    let mut acts = EncoderActs::default();
    encoder_forward_into(params, lay, x, batch, n, &mut acts);
    acts
}

/// [`encoder_forward`] into the buffers of `acts`.
pub fn encoder_forward_into(
    params: &[f32],
    lay: &TokLayout,
    x: &[f32],
    batch: usize,
    n: usize,
    acts: &mut EncoderActs,
) {
    let rows = batch * n;
    let EncoderActs {
        mlp,
        arg,
        pooled,
        head,
        ..
    } = acts;
    mlp.resize_with(lay.mlp.len(), Vec::new);
    for (j, &l) in lay.mlp.iter().enumerate() {
        let (done, rest) = mlp.split_at_mut(j);
        let input = if j == 0 { x } else { &done[j - 1][..] };
        let y = sized(&mut rest[0], rows * l.out);
        ops::linear(params, l, input, y, rows);
        if j + 1 < lay.mlp.len() {
            ops::relu(y);
        }
    }
    let c = lay.mlp.last().expect("at least one mlp layer").out;
    let pooled = sized(pooled, batch * c);
    arg.resize(batch * c, 0);
    ops::max_pool(
        mlp.last().expect("at least one mlp layer"),
        batch,
        n,
        c,
        pooled,
        &mut arg[..batch * c],
    );
    head.resize_with(lay.head.len(), Vec::new);
    for (j, &l) in lay.head.iter().enumerate() {
        let (done, rest) = head.split_at_mut(j);
        let input = if j == 0 {
            &pooled[..]
        } else {
            &done[j - 1][..]
        };
        let y = sized(&mut rest[0], batch * l.out);
        ops::linear(params, l, input, y, batch);
        if j + 1 < lay.head.len() {
            ops::relu(y);
        }
    }
}

/// Backward of [`encoder_forward`] from `dz: [batch, z]`.
#[allow(clippy::too_many_arguments)]
pub fn encoder_backward(
    params: &[f32],
    lay: &TokLayout,
    x: &[f32],
    acts: &mut EncoderActs,
    dz: &[f32],
    batch: usize,
    n: usize,
    grad: &mut [f32],
) {
    let mut dy = dz.to_vec();
    for j in (0..lay.head.len()).rev() {
        let l = lay.head[j];
        if j + 1 < lay.head.len() {
            ops::relu_backward(&acts.head[j], &mut dy);
        }
        let input = if j == 0 {
            &acts.pooled
        } else {
            &acts.head[j - 1]
        };
        let mut dx = vec![0.0; batch * l.inp];
        ops::linear_backward(params, l, input, &dy, batch, grad, Some(&mut dx));
        dy = dx;
    }
    let rows = batch * n;
    let last = lay.mlp.len() - 1;
    let EncoderActs { mlp, arg, back, .. } = acts;
    let input = if last == 0 { x } else { &mlp[last - 1][..] };
    if last == 0 {
        // The points are data: their gradient is not needed.
        ops::linear_max_pool_backward(params, lay.mlp[0], input, arg, &dy, batch, n, grad, None);
        return;
    }
    let [a, b] = back;
    let (mut dpt, mut next) = (a, b);
    let d = sized(dpt, rows * lay.mlp[last].inp);
    d.fill(0.0);
    ops::linear_max_pool_backward(
        params,
        lay.mlp[last],
        input,
        arg,
        &dy,
        batch,
        n,
        grad,
        Some(d),
    );
    for j in (0..last).rev() {
        let l = lay.mlp[j];
        let d = &mut dpt[..rows * l.out];
        ops::relu_backward(&mlp[j], d);
        let input = if j == 0 { x } else { &mlp[j - 1][..] };
        if j == 0 {
            ops::linear_backward(params, l, input, d, rows, grad, None);
        } else {
            let dx = sized(next, rows * l.inp);
            dx.fill(0.0);
            ops::linear_backward(params, l, input, &dpt[..rows * l.out], rows, grad, Some(dx));
            std::mem::swap(&mut dpt, &mut next);
        }
    }
}

/// Activations of one decoder forward.
pub struct DecoderActs {
    pub layers: Vec<CslSaved>,
    /// Output of every layer, `[batch·n, out_j]`, after its LeakyReLU (the
    /// last layer has none).
    pub out: Vec<Vec<f32>>,
}

/// The decoder's ε̂ for noisy points `x: [batch, n, 3]` and context
/// `ctx: [batch, 3 + z]`: `ε̂ = x + net(x, ctx)`.
pub fn decoder_forward(
    params: &[f32],
    lay: &TokLayout,
    x: &[f32],
    ctx: &[f32],
    batch: usize,
    n: usize,
) -> (Vec<f32>, DecoderActs) {
    let rows = batch * n;
    let mut layers = Vec::with_capacity(lay.decoder.len());
    let mut out: Vec<Vec<f32>> = Vec::with_capacity(lay.decoder.len());
    for (j, &c) in lay.decoder.iter().enumerate() {
        let input = if j == 0 { x } else { &out[j - 1] };
        let mut y = vec![0.0; rows * c.lin.out];
        layers.push(ops::concat_squash(params, c, input, ctx, batch, n, &mut y));
        if j + 1 < lay.decoder.len() {
            ops::leaky_relu(&mut y);
        }
        out.push(y);
    }
    let mut eps = x.to_vec();
    crate::cpu::simd::add_assign(&mut eps, out.last().expect("at least one decoder layer"));
    (eps, DecoderActs { layers, out })
}

/// Backward of [`decoder_forward`] from `deps: [batch, n, 3]`; `dctx +=`.
#[allow(clippy::too_many_arguments)]
pub fn decoder_backward(
    params: &[f32],
    lay: &TokLayout,
    x: &[f32],
    ctx: &[f32],
    acts: &DecoderActs,
    deps: &[f32],
    batch: usize,
    n: usize,
    grad: &mut [f32],
    dctx: &mut [f32],
) {
    let rows = batch * n;
    // The residual's gradient goes to x, which is data: only `out` matters.
    let mut dy = deps.to_vec();
    for j in (0..lay.decoder.len()).rev() {
        let c = lay.decoder[j];
        if j + 1 < lay.decoder.len() {
            ops::leaky_relu_backward(&acts.out[j], &mut dy);
        }
        let input = if j == 0 { x } else { &acts.out[j - 1] };
        if j == 0 {
            ops::concat_squash_backward(
                params,
                c,
                input,
                ctx,
                &acts.layers[j],
                &dy,
                batch,
                n,
                grad,
                None,
                dctx,
            );
        } else {
            let mut dx = vec![0.0; rows * c.lin.inp];
            ops::concat_squash_backward(
                params,
                c,
                input,
                ctx,
                &acts.layers[j],
                &dy,
                batch,
                n,
                grad,
                Some(&mut dx),
                dctx,
            );
            dy = dx;
        }
    }
}

/// The decoder context of SPEC §5, `[beta, sin beta, cos beta, z]` per cloud.
pub fn context(betas: &[f32], z: &[f32], zdim: usize) -> Vec<f32> {
    let mut ctx = Vec::with_capacity(betas.len() * (3 + zdim));
    for (b, &beta) in betas.iter().enumerate() {
        ctx.extend([beta, beta.sin(), beta.cos()]);
        ctx.extend_from_slice(&z[b * zdim..(b + 1) * zdim]);
    }
    ctx
}
