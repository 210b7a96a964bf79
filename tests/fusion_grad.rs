//! The backward of every fusion op, and the gradient of the whole fused
//! model and its loss `λ1·L_diffusion + λ2·L_SSL + λ3·L_NORM`, against
//! central finite differences of f64 code written here and in `fusion_ref`.

mod fusion_ref;

use forcing::cpu::ops::level_embedding_table;
use forcing::fusion::ops;
use forcing::fusion::{Fuse, Interaction};
use forcing::rng::Rng;
use forcing::train::objective::noise_batch;
use forcing::train::{loss_and_grad, Net, Workspace};
use fusion_ref::{config, f64s, levels, model, randn, rel_err, Ref, SENSES};
use serde_json::json;

/// Central differences of `f` at `theta`.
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

fn check(name: &str, got: &[f32], want: &[f64], tol: f64) {
    let e = rel_err(got, want);
    assert!(e < tol, "{name}: relative error {e:e} ≥ {tol:e}");
}

const TOL: f64 = 1e-3;
const A: usize = 5;

// ---------- f64 copies of the ops ----------

fn anchor64(cbar: &[f64], z: &[f64]) -> Vec<f64> {
    (0..z.len())
        .map(|j| {
            let s: f64 = cbar
                .iter()
                .map(|&ci| {
                    let den: f64 = z.iter().map(|&zl| (ci * zl).exp()).sum();
                    (ci * z[j]).exp() / den
                })
                .sum();
            z[j] * s
        })
        .collect()
}

fn fuse64(kind: Fuse, v: &[f64], present: &[bool]) -> Vec<f64> {
    let a = v.len() / present.len();
    let here: Vec<usize> = (0..present.len()).filter(|&m| present[m]).collect();
    if kind == Fuse::Concat {
        return (0..v.len())
            .map(|i| if present[i / a] { v[i] } else { 0.0 })
            .collect();
    }
    (0..a)
        .map(|j| {
            let col: Vec<f64> = here.iter().map(|&m| v[m * a + j]).collect();
            match kind {
                Fuse::Softmax => {
                    let den: f64 = col.iter().map(|c| c.exp()).sum();
                    col.iter().map(|c| c.exp() / den * c).sum()
                }
                Fuse::Mean => col.iter().sum::<f64>() / col.len() as f64,
                _ => col.iter().cloned().fold(f64::MIN, f64::max),
            }
        })
        .collect()
}

fn interact64(kind: Interaction, y: &[f64], c: &[f64]) -> Vec<f64> {
    let yc = dotr(y, c);
    let n2 = dotr(c, c);
    let project = match kind {
        Interaction::Relaxed => yc < 0.0,
        Interaction::Hard => true,
        Interaction::Off => false,
    };
    if project {
        y.iter().zip(c).map(|(a, b)| a - yc / n2 * b).collect()
    } else {
        y.to_vec()
    }
}

fn norm64(yp: &[f64], c: &[f64], prev: &[f64]) -> f64 {
    let ny = dotr(yp, yp).sqrt();
    let nd = c
        .iter()
        .zip(prev)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    (ny - nd).powi(2)
}

fn split(v: &[f64], at: usize) -> (Vec<f64>, Vec<f64>) {
    (v[..at].to_vec(), v[at..].to_vec())
}

// ---------- per-op checks ----------

#[test]
fn anchoring_backward_matches_fd() {
    let mut rng = Rng::new(1);
    let (cbar, z) = (randn(&mut rng, A, 0.8), randn(&mut rng, A, 1.0));
    let r = f64s(&randn(&mut rng, A, 1.0));
    let mut za = vec![0.0f32; A];
    ops::anchor_forward(&cbar, &z, &mut za, &mut [0.0; A]);
    check(
        "anchor forward",
        &za,
        &anchor64(&f64s(&cbar), &f64s(&z)),
        1e-6,
    );
    let (mut dz, mut dc) = (vec![0.0f32; A], vec![0.0f32; A]);
    let dza: Vec<f32> = r.iter().map(|&v| v as f32).collect();
    ops::anchor_backward(&cbar, &z, &dza, &mut dz, &mut dc, &mut [0.0; 2 * A]);
    let both: Vec<f64> = f64s(&cbar).into_iter().chain(f64s(&z)).collect();
    let want = fd(&both, |v| {
        let (c, z) = split(v, A);
        dotr(&anchor64(&c, &z), &r)
    });
    check("anchor dcbar", &dc, &want[..A], TOL);
    check("anchor dz", &dz, &want[A..], TOL);
}

#[test]
fn fusion_backward_matches_fd_for_every_kind() {
    let present = [true, false, true, true];
    let s = present.len();
    for kind in [Fuse::Softmax, Fuse::Mean, Fuse::Max, Fuse::Concat] {
        let mut rng = Rng::new(2);
        let v = randn(&mut rng, s * A, 1.0);
        let width = if kind == Fuse::Concat { s * A } else { A };
        let r = f64s(&randn(&mut rng, width, 1.0));
        let (mut y, mut w) = (vec![0.0f32; width], vec![0.0f32; s * A]);
        ops::fuse_forward(kind, &v, &present, &mut y, &mut w);
        check(
            &format!("{kind:?} forward"),
            &y,
            &fuse64(kind, &f64s(&v), &present),
            1e-6,
        );
        let dy: Vec<f32> = r.iter().map(|&x| x as f32).collect();
        let mut dv = vec![0.0f32; s * A];
        ops::fuse_backward(kind, &v, &y, &w, &dy, &mut dv);
        let want = fd(&f64s(&v), |v| dotr(&fuse64(kind, v, &present), &r));
        check(&format!("{kind:?} dv"), &dv, &want, TOL);
        assert!(
            dv[A..2 * A].iter().all(|&g| g == 0.0),
            "{kind:?}: an absent sense got a gradient"
        );
    }
}

#[test]
fn interaction_backward_matches_fd_on_both_sides_of_the_hyperplane() {
    for (kind, sign, projects) in [
        (Interaction::Relaxed, -1.0, true),
        (Interaction::Relaxed, 1.0, false),
        (Interaction::Hard, 1.0, true),
        (Interaction::Off, -1.0, false),
    ] {
        let mut rng = Rng::new(3);
        let c = randn(&mut rng, A, 1.0);
        let mut y = randn(&mut rng, A, 1.0);
        // Put y on the wanted side of the hyperplane normal to c.
        let yc: f32 = y.iter().zip(&c).map(|(a, b)| a * b).sum();
        if yc * sign < 0.0 {
            y.iter_mut().for_each(|v| *v = -*v);
        }
        let r = f64s(&randn(&mut rng, A, 1.0));
        let mut yp = vec![0.0f32; A];
        let did = ops::interact_forward(kind, &y, &c, &mut yp);
        assert_eq!(did, projects, "{kind:?} {sign}");
        check(
            &format!("{kind:?} forward"),
            &yp,
            &interact64(kind, &f64s(&y), &f64s(&c)),
            1e-6,
        );
        let g: Vec<f32> = r.iter().map(|&v| v as f32).collect();
        let (mut dy, mut dc) = (vec![0.0f32; A], vec![0.0f32; A]);
        ops::interact_backward(did, &y, &c, &g, &mut dy, &mut dc);
        let both: Vec<f64> = f64s(&y).into_iter().chain(f64s(&c)).collect();
        let want = fd(&both, |v| {
            let (y, c) = split(v, A);
            dotr(&interact64(kind, &y, &c), &r)
        });
        check(&format!("{kind:?} {sign} dy"), &dy, &want[..A], TOL);
        if projects {
            check(&format!("{kind:?} dc"), &dc, &want[A..], TOL);
        } else {
            assert!(dc.iter().all(|&v| v == 0.0) && want[A..].iter().all(|v| v.abs() < 1e-8));
        }
    }
}

#[test]
fn norm_loss_backward_matches_fd() {
    let mut rng = Rng::new(4);
    let (yp, c, prev) = (
        randn(&mut rng, A, 1.0),
        randn(&mut rng, A, 1.0),
        randn(&mut rng, A, 1.0),
    );
    let (term, res) = ops::norm_term(&yp, &c, &prev);
    let want = norm64(&f64s(&yp), &f64s(&c), &f64s(&prev));
    assert!(
        (term as f64 - want).abs() < 1e-6 * want.max(1.0),
        "{term} vs {want}"
    );
    let scale = 0.7f32;
    let (mut dy, mut dc, mut dp) = (vec![0.0f32; A], vec![0.0f32; A], vec![0.0f32; A]);
    ops::norm_backward(&yp, &c, &prev, res, scale, &mut dy, &mut dc, &mut dp);
    let all: Vec<f64> = f64s(&yp)
        .into_iter()
        .chain(f64s(&c))
        .chain(f64s(&prev))
        .collect();
    let want = fd(&all, |v| 0.7 * norm64(&v[..A], &v[A..2 * A], &v[2 * A..]));
    check("norm dy'", &dy, &want[..A], TOL);
    check("norm dc", &dc, &want[A..2 * A], TOL);
    check("norm dprev", &dp, &want[2 * A..], TOL);
}

// ---------- the whole fused model ----------

#[test]
fn whole_fused_model_gradient_matches_fd() {
    let (batch, steps) = (2, 4);
    for (i, v) in [
        json!({}),
        json!({"fuse": "concat", "interaction": "hard", "lambda": [2.0, 0.5, 3.0]}),
        json!({"fuse": "max", "interaction": "none"}),
    ]
    .into_iter()
    .enumerate()
    {
        let m = model(config(&SENSES, v.clone()), 60 + i as u64);
        let c = m.config.clone();
        let mut rng = Rng::new(70 + i as u64);
        let n = batch * steps * c.feature_dim();
        let x0 = randn(&mut rng, n, 1.0);
        let noise = randn(&mut rng, n, 1.0);
        let mut lv = levels(&c, &mut rng, batch, steps);
        let mc = c.n_modalities();
        // Senses clean or dropped, as the trainer feeds them: grip dropped in
        // window 1, every sense dropped at step 2 of window 0.
        for r in 0..batch * steps {
            for m in [1, 3, 4] {
                lv[r * mc + m] = 0;
            }
        }
        for t in 0..steps {
            lv[(steps + t) * mc + 4] = c.levels as u32;
        }
        for m in [1, 3, 4] {
            lv[2 * mc + m] = c.levels as u32;
        }
        let mut x = vec![0.0f32; n];
        noise_batch(&c, &m.schedule, &x0, &noise, &lv, &mut x);
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        let mut ws = Workspace::new(&c, batch, steps);
        let mut grads = vec![0.0f32; m.params.len()];
        let mut d_out = vec![0.0f32; n];
        let loss = loss_and_grad(
            &m, &table, &mut ws, &x, &lv, &x0, &noise, &mut d_out, &mut grads,
        );
        let (x64, x064, n64) = (f64s(&x), f64s(&x0), f64s(&noise));
        let f = |p: &[f64]| {
            Ref::new(&m.layout, &c, p).loss(&m.schedule.abar, &x64, &lv, &x064, &n64, batch, steps)
        };
        let p = f64s(&m.params);
        let want = f(&p);
        assert!(
            ((loss as f64) - want).abs() < 1e-5 * want,
            "{v}: loss {loss} vs {want}"
        );
        let g = fd(&p, f);
        check(&format!("{v}: model gradient"), &grads, &g, TOL);
        // Every fusion tensor learns something.
        let fs = m.layout.fusion.as_ref().unwrap();
        for lin in fs.linears() {
            let gw = &g[lin.w..lin.w + lin.out * lin.inp];
            assert!(
                gw.iter().any(|v| v.abs() > 1e-9),
                "{v}: a fusion weight gets no gradient"
            );
        }

        // The input gradient from the same backward.
        let net = Net::of(&m, &table);
        net.forward(&mut ws, &x, &lv);
        let mut g2 = vec![0.0f32; p.len()];
        let mut dx = vec![0.0f32; n];
        net.backward(&mut ws, &d_out, &mut g2, Some(&mut dx));
        assert_eq!(
            g2, grads,
            "asking for dx must not change the parameter gradient"
        );
        let fx = |xv: &[f64]| {
            Ref::new(&m.layout, &c, &p).loss(&m.schedule.abar, xv, &lv, &x064, &n64, batch, steps)
        };
        check(&format!("{v}: input gradient"), &dx, &fd(&x64, fx), TOL);
    }
}
