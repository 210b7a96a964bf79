//! The trunk's backward from the activations its training forward kept.
//! Parameter gradients are accumulated into a buffer laid out like the
//! parameters, input gradients into their buffers (`cpu::grad`'s rule), so
//! each scratch buffer is zeroed before the op that fills it; a frozen part
//! (`g = None`) passes gradients to its inputs and forms no parameter
//! gradient.

use super::{zeros, Dims, Head, HeadActs, TrainActs, Trunk};
use crate::cpu::{grad as ops, kernels};
use crate::model::{Linear, Norm};

/// Backward scratch of one trunk for one (batch, steps) shape.
pub struct Back {
    pub dims: Dims,
    /// The stream gradient `[rows, d]`: going into a block, ∂/∂ its output;
    /// coming out, ∂/∂ its input.
    pub dh: Vec<f32>,
    /// `[rows, d]`: ∂/∂ a LayerNorm's output.
    dhn: Vec<f32>,
    /// `[rows, d]`: ∂/∂ the attention output.
    datt: Vec<f32>,
    /// `[rows, max(hidden, 3d)]`: ∂/∂ the MLP's activations, then ∂/∂ qkv.
    dwide: Vec<f32>,
    /// `[rows, max(hidden, d)]`: ∂/∂ a GELU's input (the MLP's or the
    /// embedding's).
    dpre: Vec<f32>,
    /// `[batch, heads, steps, steps]`: ∂/∂ the attention scores.
    dscores: Vec<f32>,
    /// `[rows, d]`: ∂/∂ the embedding's activations.
    de: Vec<f32>,
    /// `[2d]`: where a frozen LayerNorm's parameter gradients land and are
    /// dropped (they cost O(rows·d), unlike a linear's weight gradient, so
    /// no input-only kernel is worth having).
    dwb: Vec<f32>,
}

impl Back {
    pub fn new(dims: Dims) -> Back {
        let (rows, d) = (dims.rows(), dims.d);
        Back {
            dims,
            dh: zeros(rows * d),
            dhn: zeros(rows * d),
            datt: zeros(rows * d),
            dwide: zeros(rows * dims.hidden.max(3 * d)),
            dpre: zeros(rows * dims.hidden.max(d)),
            dscores: zeros(dims.attn().probs_len()),
            de: zeros(rows * d),
            dwb: zeros(2 * d),
        }
    }
}

/// Linear backward (`dx += dy W`); without `g` (a frozen linear) nothing else.
fn lin_back(
    p: &[f32],
    g: Option<&mut [f32]>,
    lin: Linear,
    x: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    rows: usize,
) {
    match g {
        Some(g) => ops::linear_backward(p, g, lin, x, dy, Some(dx), rows),
        None => ops::linear_backward_input(p, lin, dy, dx, rows),
    }
}

/// LayerNorm backward (`dx += …`); without `g` the parameter gradients go
/// to the scratch `dwb`.
#[allow(clippy::too_many_arguments)]
fn ln_back(
    p: &[f32],
    g: Option<&mut [f32]>,
    norm: Norm,
    x: &[f32],
    (mean, rstd): (&[f32], &[f32]),
    dy: &[f32],
    dx: &mut [f32],
    dwb: &mut [f32],
) {
    match g {
        Some(g) => ops::layer_norm_backward(p, g, norm, x, mean, rstd, dy, dx),
        None => {
            let w = &p[norm.w..norm.w + norm.dim];
            kernels::layer_norm_backward(x, w, mean, rstd, dy, dx, dwb);
        }
    }
}

impl Trunk<'_> {
    /// Backward of block `i` in place on the stream gradient `bk.dh`.
    pub fn block_backward(
        &self,
        i: usize,
        a: &TrainActs,
        mut g: Option<&mut [f32]>,
        bk: &mut Back,
    ) {
        let (p, blk, s) = (self.p, self.blocks[i], a.dims.attn());
        let (rows, d, hid) = (a.dims.rows(), a.dims.d, a.dims.hidden);
        let (b, h_in) = (&a.blocks[i], a.h_in(i));
        let dh = &mut bk.dh;
        // h_out = h_mid + fc2(gelu(fc1(norm2(h_mid)))): dh reaches h_mid
        // unchanged and through the MLP.
        let dm = &mut bk.dwide[..rows * hid];
        dm.fill(0.0);
        lin_back(p, g.as_deref_mut(), blk.fc2, &b.m_act, dh, dm, rows);
        let dpre = &mut bk.dpre[..rows * hid];
        dpre.fill(0.0);
        ops::gelu_backward(&b.m_pre, dm, dpre);
        bk.dhn.fill(0.0);
        lin_back(
            p,
            g.as_deref_mut(),
            blk.fc1,
            &b.hn2,
            dpre,
            &mut bk.dhn,
            rows,
        );
        let st2 = (&b.mean2[..], &b.rstd2[..]);
        ln_back(
            p,
            g.as_deref_mut(),
            blk.norm2,
            &b.h_mid,
            st2,
            &bk.dhn,
            dh,
            &mut bk.dwb,
        );
        // h_mid = h_in + proj(attn(norm1(h_in))).
        bk.datt.fill(0.0);
        lin_back(
            p,
            g.as_deref_mut(),
            blk.proj,
            &b.att,
            dh,
            &mut bk.datt,
            rows,
        );
        let dqkv = &mut bk.dwide[..rows * 3 * d];
        dqkv.fill(0.0);
        ops::attention_backward(&b.qkv, &b.probs, &bk.datt, dqkv, &mut bk.dscores, s);
        bk.dhn.fill(0.0);
        lin_back(
            p,
            g.as_deref_mut(),
            blk.qkv,
            &b.hn1,
            dqkv,
            &mut bk.dhn,
            rows,
        );
        let st1 = (&b.mean1[..], &b.rstd1[..]);
        ln_back(p, g, blk.norm1, h_in, st1, &bk.dhn, dh, &mut bk.dwb);
    }

    /// Backward of the embedding from `bk.dh` (∂/∂h0); with `du` the token
    /// gradient `[rows, token]` is added to it too.
    pub fn embed_backward(
        &self,
        a: &TrainActs,
        g: &mut [f32],
        bk: &mut Back,
        du: Option<&mut [f32]>,
    ) {
        let (p, rows, steps, d) = (self.p, a.dims.rows(), a.dims.steps, a.dims.d);
        ops::pos_backward(&bk.dh, &mut g[self.pos..self.pos + steps * d], steps, d);
        bk.de.fill(0.0);
        ops::linear_backward(
            p,
            g,
            self.embed_fc2,
            &a.e_act,
            &bk.dh,
            Some(&mut bk.de),
            rows,
        );
        let dpre = &mut bk.dpre[..rows * d];
        dpre.fill(0.0);
        ops::gelu_backward(&a.e_pre, &bk.de, dpre);
        ops::linear_backward(p, g, self.embed_fc1, &a.u, dpre, du, rows);
    }

    /// Backward of a learning trunk's blocks and embedding from `bk.dh`
    /// (∂/∂ the last block's output).
    pub fn backward(&self, a: &TrainActs, g: &mut [f32], bk: &mut Back, du: Option<&mut [f32]>) {
        for i in (0..self.blocks.len()).rev() {
            self.block_backward(i, a, Some(&mut *g), bk);
        }
        self.embed_backward(a, g, bk, du);
    }
}

impl Head {
    /// Backward of `forward` on `h` for `d_out`: `bk.dh += ∂/∂h`; with `g`
    /// the head's parameter gradients are accumulated.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        h: &[f32],
        a: &HeadActs,
        d_out: &[f32],
        bk: &mut Back,
    ) {
        let rows = a.mean.len();
        match g {
            Some(g) => {
                let cache = ops::HeadCache {
                    hn: &a.hn,
                    mean: &a.mean,
                    rstd: &a.rstd,
                };
                let (norm, out) = (self.norm, self.out);
                ops::head_backward(
                    p,
                    g,
                    norm,
                    out,
                    h,
                    cache,
                    d_out,
                    &mut bk.dhn,
                    &mut bk.dh,
                    rows,
                );
            }
            None => {
                bk.dhn.fill(0.0);
                ops::linear_backward_input(p, self.out, d_out, &mut bk.dhn, rows);
                let st = (&a.mean[..], &a.rstd[..]);
                ln_back(p, None, self.norm, h, st, &bk.dhn, &mut bk.dh, &mut bk.dwb);
            }
        }
    }
}
