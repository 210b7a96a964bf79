//! The backward of the fusion front-end: from the token gradient and the
//! λ-weighted auxiliary losses to the `fusion.*` parameter gradients (and,
//! when asked, to the input `x`).

use super::forward::Cache;
use super::ops;
use crate::config::Config;
use crate::cpu::grad::{gelu_backward, linear_backward};
use crate::model::{FusionSlots, Linear};

/// Backward of the last `forward` on `cache` for the token gradient
/// `du: [B·T, D_in]`, adding `λ2·∂L_SSL` and `λ3·∂L_NORM`. Parameter
/// gradients are accumulated into `grads`; with `dx` the input gradient
/// `[B, T, D]` is added to it.
pub fn backward(
    p: &[f32],
    slots: &FusionSlots,
    cfg: &Config,
    cache: &Cache,
    du: &[f32],
    grads: &mut [f32],
    dx: Option<&mut [f32]>,
) {
    let f = &slots.fusion;
    let (batch, steps) = (cache.batch, cache.steps);
    let rows = batch * steps;
    let (dxw, e) = (cfg.feature_dim(), cfg.level_embed_dim);
    let (a, s_count, nb, width) = (f.dim(), f.senses.len(), f.blocks(), f.width());
    let [_, l_ssl, l_norm] = f.spec.lambda;
    let din = f.token_dim(cfg);
    let spans = cfg.spans();
    // Where y' sits in the token: after every non-sense [x, emb].
    let y_at = din - width - e;

    let mut dc = vec![0.0f32; rows * a];
    // ∂/∂c_{t−1} as row t used it, folded into dc at the end.
    let mut dprev = vec![0.0f32; rows * a];
    let mut dza = vec![0.0f32; rows * s_count * a];
    let mut dyp = vec![0.0f32; width];
    let mut dy = vec![0.0f32; width];
    let norm_scale = if cache.norm_count > 0 {
        l_norm / cache.norm_count as f32
    } else {
        0.0
    };
    for r in 0..rows {
        if !cache.any[r] {
            continue;
        }
        let t = r % steps;
        let prev_r = if t == 0 { r } else { r - 1 };
        let prev = &cache.c[prev_r * a..(prev_r + 1) * a];
        let ct = &cache.c[r * a..(r + 1) * a];
        dyp.copy_from_slice(&du[r * din + y_at..r * din + y_at + width]);
        dy.fill(0.0);
        let yp = &cache.yp[r * width..(r + 1) * width];
        let y = &cache.y[r * width..(r + 1) * width];
        for blk in 0..nb {
            let bs = blk * a..(blk + 1) * a;
            let (dc_r, dprev_r) = (&mut dc[r * a..(r + 1) * a], &mut dprev[r * a..(r + 1) * a]);
            ops::norm_backward(
                &yp[bs.clone()],
                ct,
                prev,
                cache.norm_r[r * nb + blk],
                norm_scale,
                &mut dyp[bs.clone()],
                dc_r,
                dprev_r,
            );
            ops::interact_backward(
                cache.projected[r * nb + blk],
                &y[bs.clone()],
                prev,
                &dyp[bs.clone()],
                &mut dy[bs.clone()],
                dprev_r,
            );
        }
        let sl = r * s_count * a..(r + 1) * s_count * a;
        ops::fuse_backward(
            f.spec.fuse,
            &cache.za[sl.clone()],
            y,
            &cache.w[sl.clone()],
            &dy,
            &mut dza[sl],
        );
    }

    // Anchoring: into each sense's z and into c̄.
    let mut dz: Vec<Vec<f32>> = (0..s_count).map(|_| vec![0.0f32; rows * a]).collect();
    let mut dcbar = vec![0.0f32; batch * a];
    let mut scratch = vec![0.0f32; 2 * a];
    for r in 0..rows {
        if !cache.any[r] {
            continue;
        }
        let b = r / steps;
        for (si, dzs) in dz.iter_mut().enumerate() {
            if !cache.present[r * s_count + si] {
                // An absent sense has weight 0 and no gradient.
                continue;
            }
            let o = (r * s_count + si) * a;
            ops::anchor_backward(
                &cache.cbar[b * a..(b + 1) * a],
                &cache.senses[si].z[r * a..(r + 1) * a],
                &dza[o..o + a],
                &mut dzs[r * a..(r + 1) * a],
                &mut dcbar[b * a..(b + 1) * a],
                &mut scratch,
            );
        }
    }
    for b in 0..batch {
        let used: Vec<usize> = (0..steps)
            .map(|t| b * steps + t)
            .filter(|&r| cache.in_cbar[r])
            .collect();
        let inv = 1.0 / used.len() as f32;
        for &r in &used {
            for i in 0..a {
                dc[r * a + i] += dcbar[b * a + i] * inv;
            }
        }
    }
    for r in 0..rows {
        let prev_r = if r % steps == 0 { r } else { r - 1 };
        for i in 0..a {
            dc[prev_r * a + i] += dprev[r * a + i];
        }
    }
    let want_dx = dx.is_some();
    let mut dxa = vec![0.0f32; if want_dx { cache.xa.len() } else { 0 }];
    linear_backward(
        p,
        grads,
        slots.anchor,
        &cache.xa,
        &dc,
        want_dx.then_some(&mut dxa[..]),
        rows,
    );

    // Per sense: projection, decoder (L_SSL) and expert.
    let mut dsense: Vec<Vec<f32>> = Vec::new();
    for (si, &m) in f.senses.iter().enumerate() {
        let sa = &cache.senses[si];
        let d = spans[m].len();
        let h = f.spec.hidden;
        let mut dlat = vec![0.0f32; rows * f.spec.latent];
        linear_backward(
            p,
            grads,
            slots.proj[si],
            &sa.latent,
            &dz[si],
            Some(&mut dlat),
            rows,
        );
        let ssl_scale = if cache.ssl_count > 0 {
            2.0 * l_ssl / cache.ssl_count as f32
        } else {
            0.0
        };
        let mut drec = vec![0.0f32; rows * d];
        for r in 0..rows {
            if cache.present[r * s_count + si] {
                let rows_of = r * d..(r + 1) * d;
                for ((o, &y), &x) in drec[rows_of.clone()]
                    .iter_mut()
                    .zip(&sa.rec[rows_of.clone()])
                    .zip(&sa.x[rows_of])
                {
                    *o = ssl_scale * (y - x);
                }
            }
        }
        let g = &slots.decoders[si];
        // ∂/∂ a hidden layer's activations (scratch) and inputs (`dp0`,
        // `dp1` in turn).
        let mut hb = Hidden {
            p,
            rows,
            da: vec![0.0f32; rows * h],
        };
        let (mut dp0, mut dp1) = (vec![0.0f32; rows * h], vec![0.0f32; rows * h]);
        hb.backward(grads, g[2], (&sa.g_act[1], &sa.g_pre[1]), &drec, &mut dp0);
        hb.backward(grads, g[1], (&sa.g_act[0], &sa.g_pre[0]), &dp0, &mut dp1);
        let ex = &slots.experts[si];
        let mut dlat2 = vec![0.0f32; dlat.len()];
        linear_backward(p, grads, g[0], &sa.latent, &dp1, Some(&mut dlat2), rows);
        dlat.iter_mut().zip(&dlat2).for_each(|(o, &v)| *o += v);
        hb.backward(grads, ex[3], (&sa.e_act[2], &sa.e_pre[2]), &dlat, &mut dp0);
        hb.backward(grads, ex[2], (&sa.e_act[1], &sa.e_pre[1]), &dp0, &mut dp1);
        hb.backward(grads, ex[1], (&sa.e_act[0], &sa.e_pre[0]), &dp1, &mut dp0);
        if want_dx {
            let mut dxs = vec![0.0f32; rows * d];
            linear_backward(p, grads, ex[0], &sa.x, &dp0, Some(&mut dxs), rows);
            // L_SSL also reads x directly: ‖rec − x‖².
            dxs.iter_mut().zip(&drec).for_each(|(o, &v)| *o -= v);
            dsense.push(dxs);
        } else {
            linear_backward(p, grads, ex[0], &sa.x, &dp0, None, rows);
        }
    }

    let Some(dx) = dx else { return };
    for r in 0..rows {
        let (ur, xr) = (&du[r * din..(r + 1) * din], &mut dx[r * dxw..(r + 1) * dxw]);
        let mut at = 0;
        for (m, span) in spans.iter().enumerate() {
            if f.is_sense[m] {
                continue;
            }
            let xs = &mut xr[span.clone()];
            xs.iter_mut().zip(&ur[at..]).for_each(|(o, &v)| *o += v);
            at += span.len() + e;
        }
        let da = spans[f.anchor].len();
        for (o, &v) in xr[spans[f.anchor].clone()]
            .iter_mut()
            .zip(&dxa[r * da..(r + 1) * da])
        {
            *o += v;
        }
        for (si, &m) in f.senses.iter().enumerate() {
            let d = spans[m].len();
            let xs = &mut xr[spans[m].clone()];
            xs.iter_mut()
                .zip(&dsense[si][r * d..])
                .for_each(|(o, &v)| *o += v);
        }
    }
}

/// The backward through one hidden layer of an expert or decoder,
/// `act = gelu(pre)` read by `lin`.
struct Hidden<'a> {
    p: &'a [f32],
    rows: usize,
    /// ∂/∂act, scratch.
    da: Vec<f32>,
}

impl Hidden<'_> {
    /// From `dy = ∂/∂ lin(act)`: `lin`'s parameter gradients into `grads`
    /// and `∂/∂pre` into `dp`, which is zeroed first (nothing else flows
    /// into a hidden layer).
    fn backward(
        &mut self,
        grads: &mut [f32],
        lin: Linear,
        (act, pre): (&[f32], &[f32]),
        dy: &[f32],
        dp: &mut [f32],
    ) {
        self.da.fill(0.0);
        linear_backward(self.p, grads, lin, act, dy, Some(&mut self.da), self.rows);
        dp.fill(0.0);
        gelu_backward(pre, &self.da, dp);
    }
}
