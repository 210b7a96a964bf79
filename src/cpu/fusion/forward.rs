//! The fused token (SPEC §9) for a batch of windows, keeping what the
//! backward needs. The same forward serves inference (`CpuDenoiser`) and
//! training (`train::Net`), so the two cannot drift apart.

use super::ops;
use crate::config::Config;
use crate::cpu::grad::{gelu_forward, linear_forward};
use crate::model::FusionSlots;

/// Activations of one sense over all B·T rows.
pub(super) struct SenseActs {
    /// The sense's input `[R, d_m]`.
    pub x: Vec<f32>,
    /// Expert pre-activations and GELU outputs of the three hidden layers.
    pub e_pre: [Vec<f32>; 3],
    pub e_act: [Vec<f32>; 3],
    /// The expert latent `f_m(x)`, `[R, z]`.
    pub latent: Vec<f32>,
    pub g_pre: [Vec<f32>; 2],
    pub g_act: [Vec<f32>; 2],
    /// The reconstruction `g_m(f_m(x))`, `[R, d_m]`.
    pub rec: Vec<f32>,
    /// `P_m(f_m(x))`, `[R, a]`.
    pub z: Vec<f32>,
}

/// Everything the fusion forward keeps for one (batch, steps) shape.
pub struct Cache {
    pub(super) batch: usize,
    pub(super) steps: usize,
    pub(super) senses: Vec<SenseActs>,
    /// The anchor's input `[R, d_anchor]` and `c = P_x(x)`, `[R, a]`.
    pub(super) xa: Vec<f32>,
    pub(super) c: Vec<f32>,
    /// `c̄` per window, `[B, a]`, and which steps it averages.
    pub(super) cbar: Vec<f32>,
    pub(super) in_cbar: Vec<bool>,
    /// `[R, S]`: level below K.
    pub(super) present: Vec<bool>,
    /// `[R]`: some sense present.
    pub(super) any: Vec<bool>,
    /// Anchored features `[R, S, a]` and their fusion weights `[R, S, a]`.
    pub(super) za: Vec<f32>,
    pub(super) w: Vec<f32>,
    /// Fused `y` and `y'`, `[R, F]`, and per (row, block) whether it projected.
    pub(super) y: Vec<f32>,
    pub(super) yp: Vec<f32>,
    pub(super) projected: Vec<bool>,
    /// Per (row, block) the residual of its L_NORM term.
    pub(super) norm_r: Vec<f32>,
    pub(super) norm_count: usize,
    pub(super) ssl_count: usize,
    /// L_SSL and L_NORM of the last forward (means, before the λ's).
    pub ssl: f32,
    pub norm: f32,
}

impl Cache {
    pub fn new(slots: &FusionSlots, cfg: &Config, batch: usize, steps: usize) -> Cache {
        let f = &slots.fusion;
        let rows = batch * steps;
        let (h, zl, a, s) = (f.spec.hidden, f.spec.latent, f.dim(), f.senses.len());
        let z = |n: usize| vec![0.0f32; n];
        let senses = f
            .senses
            .iter()
            .map(|&m| {
                let d = cfg.modalities[m].dim;
                SenseActs {
                    x: z(rows * d),
                    e_pre: [z(rows * h), z(rows * h), z(rows * h)],
                    e_act: [z(rows * h), z(rows * h), z(rows * h)],
                    latent: z(rows * zl),
                    g_pre: [z(rows * h), z(rows * h)],
                    g_act: [z(rows * h), z(rows * h)],
                    rec: z(rows * d),
                    z: z(rows * a),
                }
            })
            .collect();
        let nb = f.blocks();
        Cache {
            batch,
            steps,
            senses,
            xa: z(rows * cfg.modalities[f.anchor].dim),
            c: z(rows * a),
            cbar: z(batch * a),
            in_cbar: vec![false; rows],
            present: vec![false; rows * s],
            any: vec![false; rows],
            za: z(rows * s * a),
            w: z(rows * s * a),
            y: z(rows * f.width()),
            yp: z(rows * f.width()),
            projected: vec![false; rows * nb],
            norm_r: z(rows * nb),
            norm_count: 0,
            ssl_count: 0,
            ssl: 0.0,
            norm: 0.0,
        }
    }

    /// Per (row, sense) whether the sense was present, `[B·T, S]`.
    pub fn present(&self) -> &[bool] {
        &self.present
    }

    /// The fusion weights of the last forward, `[B·T, S, a]`: softmax
    /// weights over the present senses, 0 for an absent one.
    pub fn weights(&self) -> &[f32] {
        &self.w
    }

    /// `λ1·L_diffusion + λ2·L_SSL + λ3·L_NORM` for the diffusion loss `mse`
    /// of the last forward, scaling its gradient `d_out` by λ1 in place.
    pub fn total_loss(&self, lambda: [f32; 3], mse: f32, d_out: &mut [f32]) -> f32 {
        d_out.iter_mut().for_each(|g| *g *= lambda[0]);
        lambda[0] * mse + lambda[1] * self.ssl + lambda[2] * self.norm
    }
}

/// `x: [R, D]` rows of modality `m` into `out: [R, d_m]`.
fn gather(x: &[f32], dx: usize, span: std::ops::Range<usize>, out: &mut [f32]) {
    for (xr, o) in x.chunks_exact(dx).zip(out.chunks_exact_mut(span.len())) {
        o.copy_from_slice(&xr[span.clone()]);
    }
}

/// Builds the tokens `u: [B·T, D_in]` from `x: [B, T, D]` at `levels:
/// [B, T, M]` (levels already checked to be ≤ K), filling `cache`.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    p: &[f32],
    slots: &FusionSlots,
    cfg: &Config,
    table: &[f32],
    x: &[f32],
    levels: &[u32],
    cache: &mut Cache,
    u: &mut [f32],
) {
    let f = &slots.fusion;
    let (batch, steps) = (cache.batch, cache.steps);
    let rows = batch * steps;
    let (dx, mc, e, k) = (
        cfg.feature_dim(),
        cfg.n_modalities(),
        cfg.level_embed_dim,
        cfg.levels as u32,
    );
    let (a, s_count, nb) = (f.dim(), f.senses.len(), f.blocks());
    let width = f.width();
    let spans = cfg.spans();

    // Experts, decoders and projections on every row; an absent sense's
    // rows are computed but never used.
    let mut ssl = 0.0f64;
    cache.ssl_count = 0;
    for (si, &m) in f.senses.iter().enumerate() {
        let sa = &mut cache.senses[si];
        gather(x, dx, spans[m].clone(), &mut sa.x);
        let ex = &slots.experts[si];
        linear_forward(p, ex[0], &sa.x, &mut sa.e_pre[0], rows);
        gelu_forward(&sa.e_pre[0], &mut sa.e_act[0]);
        for j in 1..3 {
            let (prev, cur) = sa.e_act.split_at_mut(j);
            linear_forward(p, ex[j], &prev[j - 1], &mut sa.e_pre[j], rows);
            gelu_forward(&sa.e_pre[j], &mut cur[0]);
        }
        linear_forward(p, ex[3], &sa.e_act[2], &mut sa.latent, rows);
        let g = &slots.decoders[si];
        linear_forward(p, g[0], &sa.latent, &mut sa.g_pre[0], rows);
        gelu_forward(&sa.g_pre[0], &mut sa.g_act[0]);
        let (g0, g1) = sa.g_act.split_at_mut(1);
        linear_forward(p, g[1], &g0[0], &mut sa.g_pre[1], rows);
        gelu_forward(&sa.g_pre[1], &mut g1[0]);
        linear_forward(p, g[2], &sa.g_act[1], &mut sa.rec, rows);
        linear_forward(p, slots.proj[si], &sa.latent, &mut sa.z, rows);
        let d = spans[m].len();
        for r in 0..rows {
            let here = levels[r * mc + m] < k;
            cache.present[r * s_count + si] = here;
            if here {
                cache.ssl_count += d;
                for i in r * d..(r + 1) * d {
                    let diff = (sa.rec[i] - sa.x[i]) as f64;
                    ssl += diff * diff;
                }
            }
        }
    }
    cache.ssl = if cache.ssl_count > 0 {
        (ssl / cache.ssl_count as f64) as f32
    } else {
        0.0
    };

    // The anchor: c_t on every step, c̄ over the clean steps of each window.
    gather(x, dx, spans[f.anchor].clone(), &mut cache.xa);
    linear_forward(p, slots.anchor, &cache.xa, &mut cache.c, rows);
    for b in 0..batch {
        let clean = (0..steps).any(|t| levels[(b * steps + t) * mc + f.anchor] == 0);
        let cb = &mut cache.cbar[b * a..(b + 1) * a];
        cb.fill(0.0);
        let mut n = 0usize;
        for t in 0..steps {
            let r = b * steps + t;
            let use_it = !clean || levels[r * mc + f.anchor] == 0;
            cache.in_cbar[r] = use_it;
            if use_it {
                n += 1;
                cb.iter_mut()
                    .zip(&cache.c[r * a..(r + 1) * a])
                    .for_each(|(o, &v)| *o += v);
            }
        }
        cb.iter_mut().for_each(|v| *v /= n as f32);
    }

    // Anchoring, fusion and interaction, row by row.
    let mut scratch = vec![0.0f32; a];
    let mut norm = 0.0f64;
    cache.norm_count = 0;
    for r in 0..rows {
        let (b, t) = (r / steps, r % steps);
        let cbar = &cache.cbar[b * a..(b + 1) * a];
        let za = &mut cache.za[r * s_count * a..(r + 1) * s_count * a];
        for (si, sa) in cache.senses.iter().enumerate() {
            ops::anchor_forward(
                cbar,
                &sa.z[r * a..(r + 1) * a],
                &mut za[si * a..(si + 1) * a],
                &mut scratch,
            );
        }
        let present = &cache.present[r * s_count..(r + 1) * s_count];
        let any = present.iter().any(|&q| q);
        cache.any[r] = any;
        let y = &mut cache.y[r * width..(r + 1) * width];
        let yp = &mut cache.yp[r * width..(r + 1) * width];
        let w = &mut cache.w[r * s_count * a..(r + 1) * s_count * a];
        if !any {
            y.fill(0.0);
            yp.fill(0.0);
            w.fill(0.0);
            continue;
        }
        ops::fuse_forward(f.spec.fuse, za, present, y, w);
        let ct = &cache.c[r * a..(r + 1) * a];
        let prev_r = if t == 0 { r } else { r - 1 };
        let prev = &cache.c[prev_r * a..(prev_r + 1) * a];
        for blk in 0..nb {
            let (ys, yps) = (&y[blk * a..(blk + 1) * a], &mut yp[blk * a..(blk + 1) * a]);
            cache.projected[r * nb + blk] =
                ops::interact_forward(f.spec.interaction, ys, prev, yps);
            let (term, res) = ops::norm_term(yps, ct, prev);
            cache.norm_r[r * nb + blk] = res;
            norm += term as f64;
            cache.norm_count += 1;
        }
    }
    cache.norm = if cache.norm_count > 0 {
        (norm / cache.norm_count as f64) as f32
    } else {
        0.0
    };

    // Tokens: the non-sense modalities raw in config order, then the fused part.
    let din = f.token_dim(cfg);
    for r in 0..rows {
        let (xr, lr) = (&x[r * dx..(r + 1) * dx], &levels[r * mc..(r + 1) * mc]);
        let ur = &mut u[r * din..(r + 1) * din];
        let mut at = 0;
        for (m, span) in spans.iter().enumerate() {
            if f.is_sense[m] {
                continue;
            }
            ur[at..at + span.len()].copy_from_slice(&xr[span.clone()]);
            at += span.len();
            let lv = lr[m] as usize;
            ur[at..at + e].copy_from_slice(&table[lv * e..(lv + 1) * e]);
            at += e;
        }
        ur[at..at + width].copy_from_slice(&cache.yp[r * width..(r + 1) * width]);
        at += width;
        let lv = if cache.any[r] { 0 } else { k as usize };
        ur[at..at + e].copy_from_slice(&table[lv * e..(lv + 1) * e]);
    }
}
