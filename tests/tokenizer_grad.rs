//! Gradient checks of the tokenizer: every op's hand-written f32 backward
//! against central finite differences of an f64 reference written here,
//! independent of the library code, and the whole training loss the same way.

use forcing::rng::Rng;
use forcing::tokenizer::layout::{Csl, Lin};
use forcing::tokenizer::ops;
use forcing::tokenizer::{Supervision, Tokenizer, TokenizerConfig};

mod common;

const H: f64 = 1e-5;

fn rand_vec(rng: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|_| rng.normal() * scale).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Values rounded to f32 and back, so the f64 reference sees exactly the
/// inputs the f32 code sees.
fn rounded(v: Vec<f64>) -> Vec<f64> {
    v.iter().map(|&x| x as f32 as f64).collect()
}

fn assert_close(what: &str, analytic: &[f32], numeric: &[f64]) {
    assert_eq!(analytic.len(), numeric.len(), "{what}: lengths");
    for (i, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
        let err = (a as f64 - n).abs();
        assert!(
            err <= 2e-4 + 2e-3 * n.abs(),
            "{what}[{i}]: analytic {a} vs numeric {n}"
        );
    }
}

/// Central differences of `f` with respect to every entry of `x`.
fn numeric_grad(x: &[f64], mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let v = x[i];
            x[i] = v + H;
            let up = f(&x);
            x[i] = v - H;
            let down = f(&x);
            x[i] = v;
            (up - down) / (2.0 * H)
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

// ---------------------------------------------------------------- f64 reference

/// `y = x Wᵀ + b`, `W: [out, inp]`.
fn ref_linear(
    w: &[f64],
    b: Option<&[f64]>,
    x: &[f64],
    rows: usize,
    inp: usize,
    out: usize,
) -> Vec<f64> {
    let mut y = vec![0.0; rows * out];
    for r in 0..rows {
        for o in 0..out {
            let mut s = b.map_or(0.0, |b| b[o]);
            for i in 0..inp {
                s += x[r * inp + i] * w[o * inp + i];
            }
            y[r * out + o] = s;
        }
    }
    y
}

fn ref_relu(x: &[f64]) -> Vec<f64> {
    x.iter().map(|&v| v.max(0.0)).collect()
}

fn ref_leaky(x: &[f64]) -> Vec<f64> {
    x.iter()
        .map(|&v| if v < 0.0 { 0.01 * v } else { v })
        .collect()
}

fn ref_max_pool(x: &[f64], batch: usize, n: usize, c: usize) -> Vec<f64> {
    let mut y = vec![f64::NEG_INFINITY; batch * c];
    for b in 0..batch {
        for p in 0..n {
            for ch in 0..c {
                y[b * c + ch] = y[b * c + ch].max(x[(b * n + p) * c + ch]);
            }
        }
    }
    y
}

struct RefCsl<'a> {
    lw: &'a [f64],
    lb: &'a [f64],
    gw: &'a [f64],
    gb: &'a [f64],
    hw: &'a [f64],
}

#[allow(clippy::too_many_arguments)]
fn ref_csl(
    p: &RefCsl,
    x: &[f64],
    ctx: &[f64],
    batch: usize,
    n: usize,
    inp: usize,
    out: usize,
    cd: usize,
) -> Vec<f64> {
    let l = ref_linear(p.lw, Some(p.lb), x, batch * n, inp, out);
    let g = ref_linear(p.gw, Some(p.gb), ctx, batch, cd, out);
    let h = ref_linear(p.hw, None, ctx, batch, cd, out);
    let mut y = vec![0.0; batch * n * out];
    for b in 0..batch {
        for q in 0..n {
            for o in 0..out {
                let s = 1.0 / (1.0 + (-g[b * out + o]).exp());
                y[(b * n + q) * out + o] = l[(b * n + q) * out + o] * s + h[b * out + o];
            }
        }
    }
    y
}

// ---------------------------------------------------------------- op checks

fn check_linear(bias: bool) {
    let mut rng = Rng::new(if bias { 1 } else { 2 });
    let (rows, inp, out) = (7, 5, 4);
    let w = rounded(rand_vec(&mut rng, out * inp, 0.5));
    let b = rounded(rand_vec(&mut rng, out, 0.5));
    let x = rounded(rand_vec(&mut rng, rows * inp, 1.0));
    let dy = rounded(rand_vec(&mut rng, rows * out, 1.0));
    // Flat params as the library lays them out: W then b.
    let mut params = f32s(&w);
    if bias {
        params.extend(f32s(&b));
    }
    let l = Lin {
        w: 0,
        b: bias.then_some(out * inp),
        out,
        inp,
    };
    let bref = bias.then_some(b.as_slice());
    let mut y = vec![0.0f32; rows * out];
    ops::linear(&params, l, &f32s(&x), &mut y, rows);
    assert_close(
        "linear forward",
        &y,
        &ref_linear(&w, bref, &x, rows, inp, out),
    );

    let mut grad = vec![0.0f32; params.len()];
    let mut dx = vec![0.0f32; rows * inp];
    ops::linear_backward(
        &params,
        l,
        &f32s(&x),
        &f32s(&dy),
        rows,
        &mut grad,
        Some(&mut dx),
    );
    let nw = numeric_grad(&w, |w| dot(&dy, &ref_linear(w, bref, &x, rows, inp, out)));
    assert_close("linear dW", &grad[..out * inp], &nw);
    if bias {
        let nb = numeric_grad(&b, |b| {
            dot(&dy, &ref_linear(&w, Some(b), &x, rows, inp, out))
        });
        assert_close("linear db", &grad[out * inp..], &nb);
    }
    let nx = numeric_grad(&x, |x| dot(&dy, &ref_linear(&w, bref, x, rows, inp, out)));
    assert_close("linear dx", &dx, &nx);
}

#[test]
fn linear_backward_matches_finite_differences() {
    check_linear(true);
}

#[test]
fn linear_without_bias_backward_matches_finite_differences() {
    check_linear(false);
}

/// Inputs kept away from the kink at 0, where finite differences straddle it.
fn away_from_zero(rng: &mut Rng, n: usize) -> Vec<f64> {
    rounded(
        rand_vec(rng, n, 1.0)
            .into_iter()
            .map(|v| {
                if v.abs() < 0.05 {
                    v.signum() * 0.05 + v
                } else {
                    v
                }
            })
            .collect(),
    )
}

#[test]
fn relu_backward_matches_finite_differences() {
    let mut rng = Rng::new(3);
    let x = away_from_zero(&mut rng, 40);
    let dy = rounded(rand_vec(&mut rng, 40, 1.0));
    let mut y = f32s(&x);
    ops::relu(&mut y);
    assert_close("relu forward", &y, &ref_relu(&x));
    let mut dx = f32s(&dy);
    ops::relu_backward(&y, &mut dx);
    assert_close(
        "relu dx",
        &dx,
        &numeric_grad(&x, |x| dot(&dy, &ref_relu(x))),
    );
}

#[test]
fn leaky_relu_backward_matches_finite_differences() {
    let mut rng = Rng::new(4);
    let x = away_from_zero(&mut rng, 40);
    let dy = rounded(rand_vec(&mut rng, 40, 1.0));
    let mut y = f32s(&x);
    ops::leaky_relu(&mut y);
    assert_close("leaky forward", &y, &ref_leaky(&x));
    let mut dx = f32s(&dy);
    ops::leaky_relu_backward(&y, &mut dx);
    assert_close(
        "leaky dx",
        &dx,
        &numeric_grad(&x, |x| dot(&dy, &ref_leaky(x))),
    );
}

#[test]
fn max_pool_of_linear_backward_matches_finite_differences() {
    let mut rng = Rng::new(5);
    let (batch, n, inp, c) = (3, 6, 4, 5);
    let w = rounded(rand_vec(&mut rng, c * inp, 0.5));
    let b = rounded(rand_vec(&mut rng, c, 0.5));
    // Normal draws give distinct maxima, far apart relative to H.
    let x = rounded(rand_vec(&mut rng, batch * n * inp, 1.0));
    let dy = rounded(rand_vec(&mut rng, batch * c, 1.0));
    let mut params = f32s(&w);
    params.extend(f32s(&b));
    let l = Lin {
        w: 0,
        b: Some(c * inp),
        out: c,
        inp,
    };
    let f = |w: &[f64], b: &[f64], x: &[f64]| {
        let h = ref_linear(w, Some(b), x, batch * n, inp, c);
        dot(&dy, &ref_max_pool(&h, batch, n, c))
    };
    let mut h = vec![0.0f32; batch * n * c];
    ops::linear(&params, l, &f32s(&x), &mut h, batch * n);
    let mut y = vec![0.0f32; batch * c];
    let mut arg = vec![0u32; batch * c];
    ops::max_pool(&h, batch, n, c, &mut y, &mut arg);
    let want = ref_max_pool(
        &ref_linear(&w, Some(&b), &x, batch * n, inp, c),
        batch,
        n,
        c,
    );
    assert_close("max_pool forward", &y, &want);
    let mut grad = vec![0.0f32; params.len()];
    let mut dx = vec![0.0f32; x.len()];
    ops::linear_max_pool_backward(
        &params,
        l,
        &f32s(&x),
        &arg,
        &f32s(&dy),
        batch,
        n,
        &mut grad,
        Some(&mut dx),
    );
    assert_close(
        "pool dW",
        &grad[..c * inp],
        &numeric_grad(&w, |v| f(v, &b, &x)),
    );
    assert_close(
        "pool db",
        &grad[c * inp..],
        &numeric_grad(&b, |v| f(&w, v, &x)),
    );
    assert_close("pool dx", &dx, &numeric_grad(&x, |v| f(&w, &b, v)));
}

#[test]
fn concat_squash_backward_matches_finite_differences() {
    let mut rng = Rng::new(6);
    let (batch, n, inp, out, cd) = (2, 5, 4, 3, 6);
    let lw = rounded(rand_vec(&mut rng, out * inp, 0.5));
    let lb = rounded(rand_vec(&mut rng, out, 0.5));
    let gw = rounded(rand_vec(&mut rng, out * cd, 0.5));
    let gb = rounded(rand_vec(&mut rng, out, 0.5));
    let hw = rounded(rand_vec(&mut rng, out * cd, 0.5));
    let x = rounded(rand_vec(&mut rng, batch * n * inp, 1.0));
    let ctx = rounded(rand_vec(&mut rng, batch * cd, 1.0));
    let dy = rounded(rand_vec(&mut rng, batch * n * out, 1.0));
    // Library layout: lin.w, lin.b, gate.w, gate.b, hyper.w.
    let mut params = Vec::new();
    for part in [&lw, &lb, &gw, &gb, &hw] {
        params.extend(f32s(part));
    }
    let o_lb = out * inp;
    let o_gw = o_lb + out;
    let o_gb = o_gw + out * cd;
    let o_hw = o_gb + out;
    let c = Csl {
        lin: Lin {
            w: 0,
            b: Some(o_lb),
            out,
            inp,
        },
        gate: Lin {
            w: o_gw,
            b: Some(o_gb),
            out,
            inp: cd,
        },
        hyper: Lin {
            w: o_hw,
            b: None,
            out,
            inp: cd,
        },
    };
    let refp =
        |lw: &[f64], lb: &[f64], gw: &[f64], gb: &[f64], hw: &[f64], x: &[f64], ctx: &[f64]| {
            let p = RefCsl { lw, lb, gw, gb, hw };
            dot(&dy, &ref_csl(&p, x, ctx, batch, n, inp, out, cd))
        };
    let mut y = vec![0.0f32; batch * n * out];
    let saved = ops::concat_squash(&params, c, &f32s(&x), &f32s(&ctx), batch, n, &mut y);
    let p = RefCsl {
        lw: &lw,
        lb: &lb,
        gw: &gw,
        gb: &gb,
        hw: &hw,
    };
    assert_close(
        "csl forward",
        &y,
        &ref_csl(&p, &x, &ctx, batch, n, inp, out, cd),
    );

    let mut grad = vec![0.0f32; params.len()];
    let mut dx = vec![0.0f32; x.len()];
    let mut dctx = vec![0.0f32; ctx.len()];
    ops::concat_squash_backward(
        &params,
        c,
        &f32s(&x),
        &f32s(&ctx),
        &saved,
        &f32s(&dy),
        batch,
        n,
        &mut grad,
        Some(&mut dx),
        &mut dctx,
    );
    assert_close(
        "csl d lin.w",
        &grad[..o_lb],
        &numeric_grad(&lw, |v| refp(v, &lb, &gw, &gb, &hw, &x, &ctx)),
    );
    assert_close(
        "csl d lin.b",
        &grad[o_lb..o_gw],
        &numeric_grad(&lb, |v| refp(&lw, v, &gw, &gb, &hw, &x, &ctx)),
    );
    assert_close(
        "csl d gate.w",
        &grad[o_gw..o_gb],
        &numeric_grad(&gw, |v| refp(&lw, &lb, v, &gb, &hw, &x, &ctx)),
    );
    assert_close(
        "csl d gate.b",
        &grad[o_gb..o_hw],
        &numeric_grad(&gb, |v| refp(&lw, &lb, &gw, v, &hw, &x, &ctx)),
    );
    assert_close(
        "csl d hyper.w",
        &grad[o_hw..],
        &numeric_grad(&hw, |v| refp(&lw, &lb, &gw, &gb, v, &x, &ctx)),
    );
    assert_close(
        "csl dx",
        &dx,
        &numeric_grad(&x, |v| refp(&lw, &lb, &gw, &gb, &hw, v, &ctx)),
    );
    assert_close(
        "csl dctx",
        &dctx,
        &numeric_grad(&ctx, |v| refp(&lw, &lb, &gw, &gb, &hw, &x, v)),
    );
}

// ---------------------------------------------------------------- whole model

/// SPEC §5's schedule written out again: linear betas 1e-4 … 0.05 over 200
/// steps, ᾱ_t the running product of 1 − β.
fn ref_beta_abar(t: usize) -> (f64, f64) {
    let beta = |s: usize| 1e-4 + (0.05 - 1e-4) * (s - 1) as f64 / 199.0;
    let abar = (1..=t).map(|s| 1.0 - beta(s)).product();
    (beta(t), abar)
}

struct RefModel<'a> {
    tok: &'a Tokenizer,
}

impl RefModel<'_> {
    fn get<'p>(&self, p: &'p [f64], name: &str) -> &'p [f64] {
        let slot = self
            .tok
            .layout
            .tensors
            .iter()
            .find(|s| s.name == name)
            .expect("tensor");
        &p[slot.offset..slot.offset + slot.shape.iter().product::<usize>()]
    }

    /// The training loss of Luo & Hu, in f64, from the flat parameters,
    /// plus `weight` times the mean squared error of the first `dim` latent
    /// values against `targets: [batch, dim]` when `sup` is given.
    #[allow(clippy::too_many_arguments)]
    fn loss(
        &self,
        p: &[f64],
        x0: &[f64],
        batch: usize,
        n: usize,
        t: &[usize],
        noise: &[f64],
        sup: Option<(&[f64], usize, f64)>,
    ) -> f64 {
        let cfg = &self.tok.config;
        // Encoder: per-point MLP with ReLU after all but the last layer.
        let mut h = x0.to_vec();
        let mut w_prev = 3;
        let nm = cfg.encoder_mlp.len();
        for (j, &w) in cfg.encoder_mlp.iter().enumerate() {
            let wt = self.get(p, &format!("encoder.mlp.{j}.weight"));
            let bs = self.get(p, &format!("encoder.mlp.{j}.bias"));
            h = ref_linear(wt, Some(bs), &h, batch * n, w_prev, w);
            if j + 1 < nm {
                h = ref_relu(&h);
            }
            w_prev = w;
        }
        let mut g = ref_max_pool(&h, batch, n, w_prev);
        let widths: Vec<usize> = cfg.encoder_head.iter().copied().chain([cfg.z]).collect();
        for (j, &w) in widths.iter().enumerate() {
            let wt = self.get(p, &format!("encoder.head.{j}.weight"));
            let bs = self.get(p, &format!("encoder.head.{j}.bias"));
            g = ref_linear(wt, Some(bs), &g, batch, w_prev, w);
            if j + 1 < widths.len() {
                g = ref_relu(&g);
            }
            w_prev = w;
        }
        let z = g;
        // Decoder context [beta, sin beta, cos beta, z] and noisy points.
        let cd = 3 + cfg.z;
        let mut ctx = Vec::new();
        let mut xt = vec![0.0; batch * n * 3];
        for b in 0..batch {
            // The library rounds beta to f32 before the context; so does this.
            let (beta, abar) = ref_beta_abar(t[b]);
            let beta = beta as f32 as f64;
            ctx.extend([beta, beta.sin(), beta.cos()]);
            ctx.extend_from_slice(&z[b * cfg.z..(b + 1) * cfg.z]);
            for i in b * n * 3..(b + 1) * n * 3 {
                xt[i] = abar.sqrt() * x0[i] + (1.0 - abar).sqrt() * noise[i];
            }
        }
        let widths: Vec<usize> = cfg.decoder.iter().copied().chain([3]).collect();
        let mut a = xt.clone();
        let mut inp = 3;
        for (j, &w) in widths.iter().enumerate() {
            let pre = format!("decoder.layers.{j}");
            let c = RefCsl {
                lw: self.get(p, &format!("{pre}.lin.weight")),
                lb: self.get(p, &format!("{pre}.lin.bias")),
                gw: self.get(p, &format!("{pre}.gate.weight")),
                gb: self.get(p, &format!("{pre}.gate.bias")),
                hw: self.get(p, &format!("{pre}.hyper.weight")),
            };
            a = ref_csl(&c, &a, &ctx, batch, n, inp, w, cd);
            if j + 1 < widths.len() {
                a = ref_leaky(&a);
            }
            inp = w;
        }
        let m = (batch * n * 3) as f64;
        let reconstruction = (0..batch * n * 3)
            .map(|i| (xt[i] + a[i] - noise[i]).powi(2))
            .sum::<f64>()
            / m;
        let supervised = sup.map_or(0.0, |(y, dim, weight)| {
            let sq: f64 = (0..batch)
                .flat_map(|b| (0..dim).map(move |k| (b, k)))
                .map(|(b, k)| (z[b * cfg.z + k] - y[b * dim + k]).powi(2))
                .sum();
            weight * sq / (batch * dim) as f64
        });
        reconstruction + supervised
    }
}

/// The training loss and its gradient against the f64 reference, computed
/// by `loss_and_grad` (`parts = None`) or by `split_loss_and_grad` with the
/// batch of 3 split into that many parts; `sup` adds a supervised latent
/// term of that width and weight, on targets from a fresh seed.
fn check_training_loss(
    encoder_mlp: Vec<usize>,
    encoder_head: Vec<usize>,
    parts: Option<usize>,
    sup: Option<(usize, f32)>,
) {
    let cfg = TokenizerConfig {
        encoder_mlp,
        encoder_head,
        z: 4,
        points: 5,
        decoder: vec![8, 6],
    };
    let mut tok = Tokenizer::init(cfg, 11).unwrap();
    // Larger weights than the default init make every path matter.
    tok.params.iter_mut().for_each(|v| *v *= 1.5);
    let (batch, n) = (3, 5);
    let mut rng = Rng::new(12);
    let x0 = rounded(rand_vec(&mut rng, batch * n * 3, 1.0));
    let noise = rounded(rand_vec(&mut rng, batch * n * 3, 1.0));
    let t = [37, 180, 95];
    let targets = sup.map_or(vec![], |(dim, _)| {
        let mut r = Rng::new(common::fresh_seed("supervised latent targets"));
        rounded(rand_vec(&mut r, batch * dim, 1.0))
    });
    let targetsf = f32s(&targets);
    let s = sup.map(|(dim, weight)| Supervision {
        targets: &targetsf,
        dim,
        weight,
    });
    let ref_sup = sup.map(|(dim, weight)| (&targets[..], dim, weight as f64));
    let mut grad = vec![0.0f32; tok.params.len()];
    let (x0f, noisef) = (f32s(&x0), f32s(&noise));
    let loss = match parts {
        None => tok.loss_and_grad(&x0f, batch, n, &t, &noisef, s, &mut grad),
        Some(k) => {
            // Scratch poisoned: the split must overwrite every part.
            let mut scratch = vec![vec![f32::NAN; tok.params.len()]; k];
            tok.split_loss_and_grad(&x0f, batch, n, &t, &noisef, s, &mut scratch, &mut grad)
        }
    }
    .unwrap();
    let p: Vec<f64> = tok.params.iter().map(|&v| v as f64).collect();
    let r = RefModel { tok: &tok };
    let want = r.loss(&p, &x0, batch, n, &t, &noise, ref_sup);
    assert!(
        (loss as f64 - want).abs() < 1e-5 * want.max(1.0),
        "loss {loss} vs reference {want}"
    );
    let num = numeric_grad(&p, |p| r.loss(p, &x0, batch, n, &t, &noise, ref_sup));
    for slot in &tok.layout.tensors {
        assert_close(&slot.name, &grad[slot.range()], &num[slot.range()]);
    }
    // Every tensor receives gradient (none is cut off by a wiring mistake).
    for slot in &tok.layout.tensors {
        assert!(
            grad[slot.range()].iter().any(|&g| g != 0.0),
            "no gradient reaches {}",
            slot.name
        );
    }
}

#[test]
fn training_loss_gradient_matches_finite_differences() {
    check_training_loss(vec![8, 6], vec![5], None, None);
}

/// One per-point layer (the pooled linear sees the points) and one head layer.
#[test]
fn training_loss_gradient_with_shallow_encoder_matches_finite_differences() {
    check_training_loss(vec![7], vec![], None, None);
}

/// Training splits its batch across threads: uneven parts (1 + 2 clouds),
/// one cloud each, and more parts than clouds give the whole batch's loss.
#[test]
fn split_batch_loss_gradient_matches_finite_differences() {
    for parts in [2, 3, 5] {
        check_training_loss(vec![8, 6], vec![5], Some(parts), None);
    }
}

/// The supervised latent term (`Supervision`) on three of the four latent
/// values with a weight that makes it dominate, whole and split (uneven
/// parts slice the targets with their clouds).
#[test]
fn supervised_latent_gradient_matches_finite_differences() {
    for parts in [None, Some(2), Some(3)] {
        check_training_loss(vec![8, 6], vec![5], parts, Some((3, 2.5)));
    }
}
