//! Every training op's backward, and the whole model's gradient, against
//! central finite differences of an independent f64 copy of the forward
//! written here (not the f32 code under test).

use forcing::config::{Config, Modality, Prediction, Role};
use forcing::model::{Denoiser, Layout, Linear, Norm};
use forcing::rng::Rng;
use forcing::train::ops::{self, AttnShape, HeadCache};
use forcing::train::{loss_and_grad, Workspace};

mod common;
use common::{check_isa_cap, fresh_seed, on_narrower_isas};

// ---------- f64 reference ops ----------

fn lin64(p: &[f64], l: Linear, x: &[f64], rows: usize) -> Vec<f64> {
    let mut y = vec![0.0; rows * l.out];
    for r in 0..rows {
        for o in 0..l.out {
            let mut s = p[l.b + o];
            for i in 0..l.inp {
                s += x[r * l.inp + i] * p[l.w + o * l.inp + i];
            }
            y[r * l.out + o] = s;
        }
    }
    y
}

fn ln64(p: &[f64], n: Norm, x: &[f64]) -> Vec<f64> {
    let d = n.dim;
    let mut y = vec![0.0; x.len()];
    for (xr, yr) in x.chunks(d).zip(y.chunks_mut(d)) {
        let m = xr.iter().sum::<f64>() / d as f64;
        let v = xr.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / d as f64;
        for i in 0..d {
            yr[i] = (xr[i] - m) / (v + 1e-5).sqrt() * p[n.w + i] + p[n.b + i];
        }
    }
    y
}

fn gelu64(x: &[f64]) -> Vec<f64> {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    x.iter()
        .map(|&v| 0.5 * v * (1.0 + (c * (v + 0.044715 * v * v * v)).tanh()))
        .collect()
}

fn attn64(qkv: &[f64], s: AttnShape) -> Vec<f64> {
    let (t, d, h) = (s.steps, s.d, s.heads);
    let dh = d / h;
    let mut out = vec![0.0; s.batch * t * d];
    for b in 0..s.batch {
        let at = |i: usize, c: usize| qkv[(b * t + i) * 3 * d + c];
        for hh in 0..h {
            for i in 0..t {
                let sc: Vec<f64> = (0..t)
                    .map(|j| {
                        (0..dh)
                            .map(|c| at(i, hh * dh + c) * at(j, d + hh * dh + c))
                            .sum::<f64>()
                            / (dh as f64).sqrt()
                    })
                    .collect();
                let mx = sc.iter().cloned().fold(f64::MIN, f64::max);
                let e: Vec<f64> = sc.iter().map(|v| (v - mx).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..dh {
                    out[(b * t + i) * d + hh * dh + c] =
                        (0..t).map(|j| e[j] / z * at(j, 2 * d + hh * dh + c)).sum();
                }
            }
        }
    }
    out
}

fn fusion64(
    table: &[f32],
    e: usize,
    spans: &[std::ops::Range<usize>],
    x: &[f64],
    levels: &[u32],
) -> Vec<f64> {
    let dx: usize = spans.iter().map(|s| s.len()).sum();
    let mut u = Vec::new();
    for (xr, lr) in x.chunks(dx).zip(levels.chunks(spans.len())) {
        for (sp, &l) in spans.iter().zip(lr) {
            u.extend_from_slice(&xr[sp.clone()]);
            u.extend(
                table[l as usize * e..(l as usize + 1) * e]
                    .iter()
                    .map(|&v| v as f64),
            );
        }
    }
    u
}

/// The whole denoiser in f64 (SPEC §3).
#[allow(clippy::too_many_arguments)]
fn model64(
    cfg: &Config,
    l: &Layout,
    p: &[f64],
    table: &[f32],
    x: &[f64],
    levels: &[u32],
    batch: usize,
    steps: usize,
) -> Vec<f64> {
    let rows = batch * steps;
    let d = cfg.d_model;
    let u = fusion64(table, cfg.level_embed_dim, &cfg.spans(), x, levels);
    let mut h = lin64(
        p,
        l.embed_fc2,
        &gelu64(&lin64(p, l.embed_fc1, &u, rows)),
        rows,
    );
    for r in 0..rows {
        for c in 0..d {
            h[r * d + c] += p[l.pos + (r % steps) * d + c];
        }
    }
    let s = AttnShape {
        batch,
        steps,
        d,
        heads: cfg.n_heads,
    };
    for blk in &l.blocks {
        let a = lin64(
            p,
            blk.proj,
            &attn64(&lin64(p, blk.qkv, &ln64(p, blk.norm1, &h), rows), s),
            rows,
        );
        h.iter_mut().zip(&a).for_each(|(x, y)| *x += y);
        let m = lin64(
            p,
            blk.fc2,
            &gelu64(&lin64(p, blk.fc1, &ln64(p, blk.norm2, &h), rows)),
            rows,
        );
        h.iter_mut().zip(&m).for_each(|(x, y)| *x += y);
    }
    lin64(p, l.head_out, &ln64(p, l.head_norm, &h), rows)
}

// ---------- helpers ----------

fn randn(rng: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|_| rng.normal() * scale).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&a| a as f32).collect()
}

/// Central differences of `f` at `theta` in f64.
fn fd(theta: &[f64], f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let h = 1e-5;
    let mut t = theta.to_vec();
    (0..theta.len())
        .map(|i| {
            let v = t[i];
            t[i] = v + h;
            let up = f(&t);
            t[i] = v - h;
            let dn = f(&t);
            t[i] = v;
            (up - dn) / (2.0 * h)
        })
        .collect()
}

fn dotr(a: &[f64], r: &[f64]) -> f64 {
    a.iter().zip(r).map(|(x, y)| x * y).sum()
}

fn assert_close(name: &str, got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let num: f64 = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = want.iter().map(|w| w * w).sum::<f64>().sqrt();
    assert!(
        den > 0.0,
        "{name}: the reference gradient is zero, the check would be vacuous"
    );
    let rel = num / den;
    assert!(rel < tol, "{name}: relative error {rel:e} ≥ {tol:e}");
}

const TOL: f64 = 2e-4;

// ---------- per-op checks ----------

#[test]
fn linear_backward_matches_fd() {
    let mut rng = Rng::new(1);
    let (rows, inp, out) = (5, 7, 4);
    let l = Linear {
        w: 0,
        b: out * inp,
        out,
        inp,
    };
    let p = randn(&mut rng, out * inp + out, 0.5);
    let x = randn(&mut rng, rows * inp, 1.0);
    let r = randn(&mut rng, rows * out, 1.0);
    let mut g = vec![0.0f32; p.len()];
    let mut dx = vec![0.0f32; x.len()];
    ops::linear_backward(
        &f32s(&p),
        &mut g,
        l,
        &f32s(&x),
        &f32s(&r),
        Some(&mut dx),
        rows,
    );
    assert_close(
        "linear dW,db",
        &g,
        &fd(&p, |p| dotr(&lin64(p, l, &x, rows), &r)),
        TOL,
    );
    assert_close(
        "linear dx",
        &dx,
        &fd(&x, |x| dotr(&lin64(&p, l, x, rows), &r)),
        TOL,
    );
    // The forward agrees with the reference too.
    let mut y = vec![0.0f32; rows * out];
    ops::linear_forward(&f32s(&p), l, &f32s(&x), &mut y, rows);
    assert_close("linear forward", &y, &lin64(&p, l, &x, rows), 1e-6);
}

#[test]
fn layer_norm_backward_matches_fd() {
    let mut rng = Rng::new(2);
    let (rows, d) = (4, 9);
    let n = Norm { w: 0, b: d, dim: d };
    let mut p = randn(&mut rng, 2 * d, 0.3);
    p[..d].iter_mut().for_each(|v| *v += 1.0);
    let x: Vec<f64> = randn(&mut rng, rows * d, 2.0)
        .iter()
        .map(|v| v + 0.7)
        .collect();
    let r = randn(&mut rng, rows * d, 1.0);
    let (p32, x32) = (f32s(&p), f32s(&x));
    let (mut y, mut mean, mut rstd) = (
        vec![0.0f32; rows * d],
        vec![0.0f32; rows],
        vec![0.0f32; rows],
    );
    ops::layer_norm_forward(&p32, n, &x32, &mut y, &mut mean, &mut rstd);
    assert_close("layer norm forward", &y, &ln64(&p, n, &x), 1e-5);
    let mut g = vec![0.0f32; p.len()];
    // dx accumulates: start from a known value and subtract it afterwards.
    let mut dx = vec![1.0f32; x.len()];
    ops::layer_norm_backward(&p32, &mut g, n, &x32, &mean, &rstd, &f32s(&r), &mut dx);
    dx.iter_mut().for_each(|v| *v -= 1.0);
    assert_close(
        "layer norm dw,db",
        &g,
        &fd(&p, |p| dotr(&ln64(p, n, &x), &r)),
        TOL,
    );
    assert_close(
        "layer norm dx",
        &dx,
        &fd(&x, |x| dotr(&ln64(&p, n, x), &r)),
        1e-3,
    );
}

/// The GELU kernels against the f64 tanh-GELU, value by value: the one
/// inference and training run (16 lanes at a time on AVX-512, its last
/// ones masked, the division a refined reciprocal) and the plain loop the
/// other ISAs run, on ragged lengths and large inputs of both signs (where
/// e^(−2u) is clamped).
#[test]
fn inference_gelu_matches_f64_value_by_value() {
    let mut rng = Rng::new(fresh_seed("inference_gelu_matches_f64_value_by_value"));
    for n in [1, 15, 16, 17, 40, 333] {
        let mut x = randn(&mut rng, n, 4.0);
        x[0] = if n % 2 == 0 { 60.0 } else { -60.0 };
        // The reference at the f32 inputs: near −3 an input's rounding
        // alone moves GELU by 1e-6 of its value.
        let exact: Vec<f64> = f32s(&x).iter().map(|&v| v as f64).collect();
        let want = gelu64(&exact);
        let mut fast = f32s(&x);
        forcing::cpu::ops::gelu(&mut fast);
        let mut plain = f32s(&x);
        forcing::cpu::simd::gelu_lanes(&mut plain);
        for (kernel, got) in [("gelu", &fast), ("gelu_lanes", &plain)] {
            for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                let err = (g as f64 - w).abs();
                assert!(
                    err <= 1e-6 * w.abs().max(1e-3),
                    "{kernel}({}) of {n} values, index {i}: {g} against {w}",
                    x[i]
                );
            }
        }
    }
}

#[test]
fn gelu_backward_matches_fd() {
    let mut rng = Rng::new(3);
    let x = randn(&mut rng, 64, 2.5);
    let r = randn(&mut rng, 64, 1.0);
    let mut y = vec![0.0f32; 64];
    ops::gelu_forward(&f32s(&x), &mut y);
    assert_close("gelu forward", &y, &gelu64(&x), 1e-6);
    let want = fd(&x, |x| dotr(&gelu64(x), &r));
    // The input gradient accumulates: a second call adds it again.
    let mut d = vec![0.0f32; 64];
    ops::gelu_backward(&f32s(&x), &f32s(&r), &mut d);
    assert_close("gelu dx", &d, &want, TOL);
    ops::gelu_backward(&f32s(&x), &f32s(&r), &mut d);
    let twice: Vec<f64> = want.iter().map(|v| 2.0 * v).collect();
    assert_close("gelu dx, accumulated", &d, &twice, TOL);
}

/// The attention forward (training's and inference's) on windows shorter
/// than, equal to and longer than a vector of lanes, with head widths of
/// whole and ragged lanes, against the f64 reference; outputs and
/// probabilities are poisoned first, so every value must be written.
#[test]
fn attention_forward_matches_f64_across_lane_edges() {
    let mut rng = Rng::new(fresh_seed(
        "attention_forward_matches_f64_across_lane_edges",
    ));
    for (batch, steps, d, heads) in [
        (1, 1, 64, 2),
        (3, 10, 128, 4),
        (9, 16, 40, 2),
        (2, 17, 96, 3),
        (1, 33, 6, 3),
    ] {
        let s = AttnShape {
            batch,
            steps,
            d,
            heads,
        };
        let qkv = randn(&mut rng, batch * steps * 3 * d, 2.0);
        let mut out = vec![f32::NAN; batch * steps * d];
        let mut probs = vec![f32::NAN; s.probs_len()];
        ops::attention_forward(&f32s(&qkv), &mut out, &mut probs, s);
        let name = format!("attention forward B{batch} T{steps} d{d} h{heads}");
        assert_close(&name, &out, &attn64(&qkv, s), 1e-5);
        for row in probs.chunks(steps) {
            let total: f32 = row.iter().sum();
            assert!(
                (total - 1.0).abs() < 1e-5 && row.iter().all(|p| *p >= 0.0),
                "{name}: a probability row sums to {total}"
            );
        }
    }
}

#[test]
fn attention_backward_matches_fd() {
    // batch 9 also runs the threaded path (it starts at 8 sequences); d_head
    // 32 and 20 and 17 steps run whole and ragged vector lanes.
    for (batch, steps, d, heads, seed) in [
        (2, 3, 8, 2, 4),
        (9, 4, 6, 3, 5),
        (1, 17, 64, 2, 6),
        (2, 10, 60, 3, 7),
    ] {
        let mut rng = Rng::new(seed);
        let s = AttnShape {
            batch,
            steps,
            d,
            heads,
        };
        let qkv = randn(&mut rng, batch * steps * 3 * d, 1.0);
        let r = randn(&mut rng, batch * steps * d, 1.0);
        let q32 = f32s(&qkv);
        let mut out = vec![0.0f32; batch * steps * d];
        let mut probs = vec![0.0f32; s.probs_len()];
        ops::attention_forward(&q32, &mut out, &mut probs, s);
        assert_close("attention forward", &out, &attn64(&qkv, s), 1e-5);
        // The input gradient accumulates: a second call adds it again.
        let mut dqkv = vec![0.0f32; qkv.len()];
        let mut scratch = vec![0.0f32; s.probs_len()];
        let want = fd(&qkv, |q| dotr(&attn64(q, s), &r));
        ops::attention_backward(&q32, &probs, &f32s(&r), &mut dqkv, &mut scratch, s);
        assert_close("attention dqkv", &dqkv, &want, TOL);
        ops::attention_backward(&q32, &probs, &f32s(&r), &mut dqkv, &mut scratch, s);
        let twice: Vec<f64> = want.iter().map(|v| 2.0 * v).collect();
        assert_close("attention dqkv, accumulated", &dqkv, &twice, TOL);
    }
}

#[test]
fn fusion_and_pos_backward_match_fd() {
    let mut rng = Rng::new(6);
    let e = 4;
    let table = forcing::cpu::ops::level_embedding_table(20, e);
    let spans = vec![0..3, 3..5, 5..6];
    let rows = 4;
    let x = randn(&mut rng, rows * 6, 1.0);
    let levels: Vec<u32> = (0..rows * 3).map(|_| rng.below(21) as u32).collect();
    let din = 6 + 3 * e;
    let r = randn(&mut rng, rows * din, 1.0);
    let mut u = vec![0.0f32; rows * din];
    ops::fusion_forward(&table, e, &spans, &f32s(&x), &levels, &mut u);
    assert_close(
        "fusion forward",
        &u,
        &fusion64(&table, e, &spans, &x, &levels),
        1e-7,
    );
    let mut dx = vec![0.0f32; x.len()];
    ops::fusion_backward(e, &spans, &f32s(&r), &mut dx);
    assert_close(
        "fusion dx",
        &dx,
        &fd(&x, |x| dotr(&fusion64(&table, e, &spans, x, &levels), &r)),
        1e-6,
    );

    // Positional embedding: h[b,t] += pos[t] with max_len 5 > T = 3.
    let (batch, steps, d, max_len) = (2, 3, 4, 5);
    let pos = randn(&mut rng, max_len * d, 1.0);
    let h = randn(&mut rng, batch * steps * d, 1.0);
    let r = randn(&mut rng, h.len(), 1.0);
    let pos_ref = |pos: &[f64]| -> f64 {
        (0..h.len())
            .map(|i| (h[i] + pos[(i / d) % steps * d + i % d]) * r[i])
            .sum()
    };
    let mut hh = f32s(&h);
    ops::pos_forward(&f32s(&pos), &mut hh, steps, d);
    let want: Vec<f64> = (0..h.len())
        .map(|i| h[i] + pos[(i / d) % steps * d + i % d])
        .collect();
    assert_close("pos forward", &hh, &want, 1e-7);
    let mut dpos = vec![0.0f32; pos.len()];
    ops::pos_backward(&f32s(&r), &mut dpos, steps, d);
    assert_close("pos dpos", &dpos, &fd(&pos, pos_ref), 1e-6);
}

#[test]
fn head_backward_matches_fd() {
    let mut rng = Rng::new(7);
    let (rows, d, out) = (5, 6, 3);
    let n = Norm { w: 0, b: d, dim: d };
    let l = Linear {
        w: 2 * d,
        b: 2 * d + out * d,
        out,
        inp: d,
    };
    let mut p = randn(&mut rng, 2 * d + out * d + out, 0.4);
    p[..d].iter_mut().for_each(|v| *v += 1.0);
    let h = randn(&mut rng, rows * d, 1.0);
    let r = randn(&mut rng, rows * out, 1.0);
    let head = |p: &[f64], h: &[f64]| lin64(p, l, &ln64(p, n, h), rows);
    let (p32, h32) = (f32s(&p), f32s(&h));
    let (mut hn, mut mean, mut rstd, mut o) = (
        vec![0.0f32; rows * d],
        vec![0.0f32; rows],
        vec![0.0f32; rows],
        vec![0.0f32; rows * out],
    );
    ops::head_forward(
        &p32, n, l, &h32, &mut hn, &mut mean, &mut rstd, &mut o, rows,
    );
    assert_close("head forward", &o, &head(&p, &h), 1e-5);
    let mut g = vec![0.0f32; p.len()];
    let mut dhn = vec![0.0f32; rows * d];
    let mut dh = vec![0.0f32; rows * d];
    let cache = HeadCache {
        hn: &hn,
        mean: &mean,
        rstd: &rstd,
    };
    ops::head_backward(
        &p32,
        &mut g,
        n,
        l,
        &h32,
        cache,
        &f32s(&r),
        &mut dhn,
        &mut dh,
        rows,
    );
    assert_close("head params", &g, &fd(&p, |p| dotr(&head(p, &h), &r)), TOL);
    assert_close("head dh", &dh, &fd(&h, |h| dotr(&head(&p, h), &r)), 1e-3);
}

// ---------- whole model ----------

fn tiny_config(prediction: Prediction) -> Config {
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    Config {
        modalities: vec![
            m("obs", 3, Role::Observation),
            m("act", 2, Role::Action),
            m("rew", 1, Role::Reward),
        ],
        d_model: 8,
        n_layers: 2,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 4,
        max_len: 5,
        levels: 20,
        prediction: Some(prediction),
        fusion: None,
        extra: Default::default(),
    }
}

/// The SPEC §3 loss in f64 on the reference model.
#[allow(clippy::too_many_arguments)]
fn loss64(
    model: &Denoiser,
    p: &[f64],
    table: &[f32],
    x: &[f64],
    levels: &[u32],
    x0: &[f64],
    noise: &[f64],
    batch: usize,
    steps: usize,
) -> f64 {
    let c = &model.config;
    let o = model64(c, &model.layout, p, table, x, levels, batch, steps);
    let (dx, mc) = (c.feature_dim(), c.n_modalities());
    let (mut sum, mut count) = (0.0, 0usize);
    for bt in 0..batch * steps {
        for (m, sp) in c.spans().iter().enumerate() {
            let k = levels[bt * mc + m] as usize;
            if k == 0 {
                continue;
            }
            let a = model.schedule.abar[k] as f64;
            for i in sp.clone() {
                let j = bt * dx + i;
                let t = match c.prediction() {
                    Prediction::Epsilon => noise[j],
                    Prediction::VPrediction => a.sqrt() * noise[j] - (1.0 - a).sqrt() * x0[j],
                    Prediction::Sample => x0[j],
                };
                sum += (o[j] - t).powi(2);
                count += 1;
            }
        }
    }
    sum / count as f64
}

/// A tiny model moved off its init (norms at exactly 1/0 would leave parts
/// of the LayerNorm gradient untested) and a batch noised at the levels
/// `level(rng, entry)` draws: the inputs of the whole-model checks.
struct Case {
    model: Denoiser,
    p: Vec<f64>,
    table: Vec<f32>,
    x: Vec<f32>,
    x0: Vec<f32>,
    noise: Vec<f32>,
    levels: Vec<u32>,
}

fn case(
    prediction: Prediction,
    seed: u64,
    batch: usize,
    steps: usize,
    mut level: impl FnMut(&mut Rng, usize) -> u32,
) -> Case {
    let mut model = Denoiser::init(tiny_config(prediction), seed).unwrap();
    let mut rng = Rng::new(seed + 100);
    for v in model.params.iter_mut() {
        *v += (0.2 * rng.normal()) as f32;
    }
    let p: Vec<f64> = model.params.iter().map(|&v| v as f64).collect();
    let c = model.config.clone();
    let table = forcing::cpu::ops::level_embedding_table(c.levels, c.level_embed_dim);
    let n = batch * steps * c.feature_dim();
    let x0 = f32s(&randn(&mut rng, n, 1.0));
    let noise = f32s(&randn(&mut rng, n, 1.0));
    let levels: Vec<u32> = (0..batch * steps * c.n_modalities())
        .map(|i| level(&mut rng, i))
        .collect();
    let mut x = vec![0.0f32; n];
    forcing::train::objective::noise_batch(&c, &model.schedule, &x0, &noise, &levels, &mut x);
    Case {
        model,
        p,
        table,
        x,
        x0,
        noise,
        levels,
    }
}

#[test]
fn whole_model_gradient_matches_fd() {
    for (prediction, seed) in [
        (Prediction::VPrediction, 11),
        (Prediction::Epsilon, 12),
        (Prediction::Sample, 13),
    ] {
        let (batch, steps) = (2, 3);
        // One clean entry per row at least, so the level-0 mask is exercised.
        let Case {
            model,
            p,
            table,
            x,
            x0,
            noise,
            levels,
        } = case(prediction, seed, batch, steps, |rng, i| {
            if i % 3 == 1 {
                0
            } else {
                1 + rng.below(20) as u32
            }
        });
        let (c, n) = (model.config.clone(), x.len());
        let mut ws = Workspace::new(&c, batch, steps);
        let mut grads = vec![0.0f32; p.len()];
        let mut d_out = vec![0.0f32; n];
        let loss = loss_and_grad(
            &model, &table, &mut ws, &x, &levels, &x0, &noise, &mut d_out, &mut grads,
        );
        let w64 = |v: &[f32]| v.iter().map(|&a| a as f64).collect::<Vec<f64>>();
        let (x64, x064, n64) = (w64(&x), w64(&x0), w64(&noise));
        let f = |p: &[f64]| loss64(&model, p, &table, &x64, &levels, &x064, &n64, batch, steps);
        let want_loss = f(&p);
        assert!(
            ((loss as f64) - want_loss).abs() < 1e-5 * want_loss,
            "{prediction:?}: loss {loss} vs {want_loss}"
        );
        assert_close(
            &format!("{prediction:?} model gradient"),
            &grads,
            &fd(&p, f),
            1e-3,
        );

        // The input gradient through fusion, from the same backward.
        let net = forcing::train::Net::of(&model, &table);
        net.forward(&mut ws, &x, &levels);
        let mut g2 = vec![0.0f32; p.len()];
        let mut dx = vec![0.0f32; n];
        net.backward(&mut ws, &d_out, &mut g2, Some(&mut dx));
        assert_eq!(
            g2, grads,
            "asking for dx must not change the parameter gradient"
        );
        let fx = |xv: &[f64]| loss64(&model, &p, &table, xv, &levels, &x064, &n64, batch, steps);
        assert_close(
            &format!("{prediction:?} input gradient"),
            &dx,
            &fd(&x64, fx),
            1e-3,
        );
    }
}

/// Training splits its batch across threads (`train::split`): with parts of
/// uneven size and uneven counts of noisy entries, the split loss and
/// gradient are the whole batch's, against the f64 reference and its finite
/// differences, and against one part with a modality hidden.
#[test]
fn split_batch_gradient_matches_fd_and_the_whole_batch() {
    use forcing::train::{split, trainer::split_loss_and_grad};
    let (batch, steps) = (5, 3);
    // Half the entries clean, so the parts count different numbers of values.
    let Case {
        model,
        p,
        table,
        x,
        x0,
        noise,
        levels,
    } = case(Prediction::VPrediction, 31, batch, steps, |rng, _| {
        if rng.uniform() < 0.5 {
            0
        } else {
            1 + rng.below(20) as u32
        }
    });
    let c = model.config.clone();
    let w64 = |v: &[f32]| v.iter().map(|&a| a as f64).collect::<Vec<f64>>();
    let (x64, x064, n64) = (w64(&x), w64(&x0), w64(&noise));
    let f = |p: &[f64]| loss64(&model, p, &table, &x64, &levels, &x064, &n64, batch, steps);
    let want_loss = f(&p);
    let want_grad = fd(&p, f);
    let run = |count: usize, hidden: &[bool]| {
        let mut parts = split::parts(&c, p.len(), batch, steps, count);
        assert_eq!(parts.len(), count.min(batch));
        for part in &mut parts {
            part.grads.fill(f32::NAN);
        }
        let mut grads = vec![0.0f32; p.len()];
        let mut dx = vec![0.0f32; x.len()];
        let loss = split_loss_and_grad(
            &model,
            &table,
            &mut parts,
            &x,
            &levels,
            &x0,
            &noise,
            hidden,
            &mut grads,
            Some(&mut dx),
        );
        (loss, grads, dx)
    };
    for count in [2, 3, 8] {
        let (loss, grads, _) = run(count, &[]);
        assert!(
            ((loss as f64) - want_loss).abs() < 1e-5 * want_loss,
            "{count} parts: loss {loss} vs {want_loss}"
        );
        assert_close(
            &format!("{count} parts: gradient"),
            &grads,
            &want_grad,
            1e-3,
        );
    }
    let hidden = [false, true, false];
    let (whole_loss, whole, whole_dx) = run(1, &hidden);
    let (loss, grads, dx) = run(3, &hidden);
    // The input gradient of the parts, each weighted by its share, is the
    // whole batch's.
    let dx_scale = whole_dx.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    assert!(dx_scale > 0.0, "no input gradient");
    for (i, (a, b)) in dx.iter().zip(&whole_dx).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5 * dx_scale,
            "hidden: input gradient {i}: {a} vs {b}"
        );
    }
    assert!(
        (loss - whole_loss).abs() <= 1e-6 * whole_loss,
        "hidden: {loss} vs {whole_loss}"
    );
    let scale = whole.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    for (i, (a, b)) in grads.iter().zip(&whole).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5 * scale,
            "hidden: gradient {i}: {a} vs {b}"
        );
    }
}

/// Every check above again with the AVX2 and the scalar kernels.
#[test]
fn gradients_on_narrower_isas() {
    on_narrower_isas(&[
        "the_isa_is_capped",
        "linear_backward_matches_fd",
        "layer_norm_backward_matches_fd",
        "inference_gelu_matches_f64_value_by_value",
        "gelu_backward_matches_fd",
        "attention_forward_matches_f64_across_lane_edges",
        "attention_backward_matches_fd",
        "fusion_and_pos_backward_match_fd",
        "head_backward_matches_fd",
        "whole_model_gradient_matches_fd",
        "split_batch_gradient_matches_fd_and_the_whole_batch",
    ]);
}

#[test]
fn the_isa_is_capped() {
    check_isa_cap();
}
