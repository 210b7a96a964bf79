//! The per-step operations of the fusion front-end (SPEC §9), each with its
//! backward, on one row at a time. Input gradients are accumulated (`+=`),
//! as in `cpu::grad`: the caller zeroes a buffer and every path adds to it.

use crate::config::{Fuse, Interaction};

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Softmax over `l` of `cbar_i · z_l` into `p` (one row `i` of eq. 1), with
/// the vectorised kernel: eq. 1 takes a² exponentials per sense and step, and
/// libm's `expf` made it 90% of a fused forward.
fn anchor_row(ci: f32, z: &[f32], p: &mut [f32]) {
    p.iter_mut().zip(z).for_each(|(o, &v)| *o = ci * v);
    crate::cpu::simd::softmax(p);
}

/// Channel-wise anchoring (eq. 1): `za_j = z_j · s_j`, `s_j = Σ_i
/// softmax_l(cbar_i · z_l)_j`. `p` is a-wide scratch.
pub fn anchor_forward(cbar: &[f32], z: &[f32], za: &mut [f32], p: &mut [f32]) {
    za.fill(0.0);
    for &ci in cbar {
        anchor_row(ci, z, p);
        za.iter_mut().zip(p.iter()).for_each(|(s, &v)| *s += v);
    }
    za.iter_mut().zip(z).for_each(|(s, &v)| *s *= v);
}

/// Backward of `anchor_forward` for `dza`: `dz += …`, `dcbar += …`. With
/// `s_j = Σ_i p_ij`: `dz_j += dza_j s_j`, `ds_j = dza_j z_j`, and through
/// each softmax row `dlogit_il = p_il (ds_l − Σ_k p_ik ds_k)` with
/// `logit_il = cbar_i z_l`. `scratch` holds 2a values.
pub fn anchor_backward(
    cbar: &[f32],
    z: &[f32],
    dza: &[f32],
    dz: &mut [f32],
    dcbar: &mut [f32],
    scratch: &mut [f32],
) {
    let a = z.len();
    let (p, ds) = scratch.split_at_mut(a);
    for ((d, &g), &v) in ds.iter_mut().zip(dza).zip(z) {
        *d = g * v;
    }
    for (i, &ci) in cbar.iter().enumerate() {
        anchor_row(ci, z, p);
        // dz_j picks up dza_j · p_ij here, summing to dza_j · s_j over i.
        let mean = dot(p, ds);
        let mut dci = 0.0;
        for l in 0..a {
            let dl = p[l] * (ds[l] - mean);
            dz[l] += dza[l] * p[l] + dl * ci;
            dci += dl * z[l];
        }
        dcbar[i] += dci;
    }
}

/// Fuses the anchored features `v: [S, a]` of one step over the senses
/// `present` into `y` (a wide, or S·a for `Concat`), saving the weight of
/// each value in `w: [S, a]` (0 for an absent sense). Needs one present sense.
pub fn fuse_forward(kind: Fuse, v: &[f32], present: &[bool], y: &mut [f32], w: &mut [f32]) {
    let a = v.len() / present.len();
    w.fill(0.0);
    match kind {
        Fuse::Softmax => {
            for j in 0..a {
                let max = (0..present.len())
                    .filter(|&m| present[m])
                    .map(|m| v[m * a + j])
                    .fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0;
                for m in (0..present.len()).filter(|&m| present[m]) {
                    w[m * a + j] = (v[m * a + j] - max).exp();
                    sum += w[m * a + j];
                }
                let mut acc = 0.0;
                for m in (0..present.len()).filter(|&m| present[m]) {
                    w[m * a + j] /= sum;
                    acc += w[m * a + j] * v[m * a + j];
                }
                y[j] = acc;
            }
        }
        Fuse::Mean => {
            let n = present.iter().filter(|&&p| p).count() as f32;
            y.fill(0.0);
            for m in (0..present.len()).filter(|&m| present[m]) {
                for j in 0..a {
                    w[m * a + j] = 1.0 / n;
                    y[j] += v[m * a + j] / n;
                }
            }
        }
        Fuse::Max => {
            for j in 0..a {
                // The first of equal maxima takes the gradient.
                let best = (0..present.len())
                    .filter(|&m| present[m])
                    .fold(None, |b: Option<usize>, m| match b {
                        Some(b) if v[b * a + j] >= v[m * a + j] => Some(b),
                        _ => Some(m),
                    })
                    .expect("fuse_forward needs a present sense");
                w[best * a + j] = 1.0;
                y[j] = v[best * a + j];
            }
        }
        Fuse::Concat => {
            for (m, &p) in present.iter().enumerate() {
                let f = if p { 1.0 } else { 0.0 };
                for j in 0..a {
                    w[m * a + j] = f;
                    y[m * a + j] = f * v[m * a + j];
                }
            }
        }
    }
}

/// Backward of `fuse_forward`: `dv += ∂/∂v`. For softmax
/// `∂y_j/∂v_mj = w_mj (1 + v_mj − y_j)`; the other kinds are linear in `v`
/// with the saved weights. Value `i` of `v` feeds `y[i % y.len()]` (for
/// `Concat` y is as wide as v).
pub fn fuse_backward(kind: Fuse, v: &[f32], y: &[f32], w: &[f32], dy: &[f32], dv: &mut [f32]) {
    let a = y.len();
    for (i, d) in dv.iter_mut().enumerate() {
        let j = i % a;
        *d += match kind {
            Fuse::Softmax => dy[j] * w[i] * (1.0 + v[i] - y[j]),
            _ => dy[j] * w[i],
        };
    }
}

/// Below this norm `c_{t−1}` gives no direction and nothing is projected.
const MIN_NORM: f32 = 1e-12;

/// The interaction of one a-wide block `y` with the context `prev = c_{t−1}`
/// into `yp`; returns whether it projected (`y − ⟨y, ĉ⟩ ĉ`, eq. 3/4).
pub fn interact_forward(kind: Interaction, y: &[f32], prev: &[f32], yp: &mut [f32]) -> bool {
    let n2 = dot(prev, prev);
    let yc = dot(y, prev);
    let project = match kind {
        Interaction::Off => false,
        Interaction::Hard => true,
        Interaction::Relaxed => yc < 0.0,
    } && n2.sqrt() > MIN_NORM;
    yp.copy_from_slice(y);
    if project {
        let alpha = yc / n2;
        yp.iter_mut().zip(prev).for_each(|(o, &c)| *o -= alpha * c);
    }
    project
}

/// Backward of `interact_forward`: `dy += ∂/∂y`, `dprev += ∂/∂prev`.
/// With `α = ⟨y, c⟩/‖c‖²` and `y' = y − α c`: `∂/∂y = g − (⟨g, c⟩/‖c‖²) c`
/// and `dc = −α g − (⟨g, c⟩/‖c‖²)(y − 2α c)`.
pub fn interact_backward(
    projected: bool,
    y: &[f32],
    prev: &[f32],
    dyp: &[f32],
    dy: &mut [f32],
    dprev: &mut [f32],
) {
    dy.iter_mut().zip(dyp).for_each(|(d, &g)| *d += g);
    if !projected {
        return;
    }
    let n2 = dot(prev, prev);
    let alpha = dot(y, prev) / n2;
    let beta = dot(dyp, prev) / n2;
    for i in 0..y.len() {
        dy[i] -= beta * prev[i];
        dprev[i] += -alpha * dyp[i] - beta * (y[i] - 2.0 * alpha * prev[i]);
    }
}

/// One term of L_NORM, `(‖y'‖ − ‖c − prev‖)²`, returned with its residual
/// `r = ‖y'‖ − ‖c − prev‖`.
pub fn norm_term(yp: &[f32], c: &[f32], prev: &[f32]) -> (f32, f32) {
    let ny = dot(yp, yp).sqrt();
    let nd = c
        .iter()
        .zip(prev)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        .sqrt();
    let r = ny - nd;
    (r * r, r)
}

/// Backward of `scale · norm_term`: `dyp += scale·2r·y'/‖y'‖`, `dc += −scale·2r·(c − prev)/‖c − prev‖`,
/// `dprev −=` the same. A zero norm has no direction and passes nothing
/// (at t = 0 `c − prev` is identically zero).
#[allow(clippy::too_many_arguments)]
pub fn norm_backward(
    yp: &[f32],
    c: &[f32],
    prev: &[f32],
    r: f32,
    scale: f32,
    dyp: &mut [f32],
    dc: &mut [f32],
    dprev: &mut [f32],
) {
    let g = 2.0 * r * scale;
    let ny = dot(yp, yp).sqrt();
    if ny > 0.0 {
        dyp.iter_mut().zip(yp).for_each(|(d, &v)| *d += g * v / ny);
    }
    let nd = c
        .iter()
        .zip(prev)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        .sqrt();
    if nd > 0.0 {
        for i in 0..c.len() {
            let t = g * (c[i] - prev[i]) / nd;
            dc[i] -= t;
            dprev[i] += t;
        }
    }
}
