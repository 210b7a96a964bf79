//! A naive f64 implementation of the fused denoiser, written from SPEC §3
//! and §9 alone: parameters by tensor name, the fusion block read from the
//! config JSON, nothing shared with the engine's fusion code. Also the
//! small fused configs and helpers the fusion tests share.
#![allow(dead_code)]

use forcing::config::{Config, Modality, Role};
use forcing::model::{Denoiser, Layout};
use forcing::rng::Rng;
use serde_json::{json, Value};
use std::collections::HashMap;

pub struct Ref {
    pub cfg: Config,
    t: HashMap<String, Vec<f64>>,
}

/// What the front-end produced, for the tests to look at.
pub struct Front {
    /// Tokens `[B·T, D_in]`.
    pub u: Vec<f64>,
    /// Softmax (or other) weights `[B·T, S, a]`, 0 for an absent sense.
    pub w: Vec<f64>,
    pub ssl: f64,
    pub norm: f64,
}

fn gelu(v: f64) -> f64 {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    0.5 * v * (1.0 + (c * (v + 0.044715 * v * v * v)).tanh())
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Ref {
    pub fn new(layout: &Layout, cfg: &Config, p: &[f64]) -> Ref {
        let t = layout
            .tensors
            .iter()
            .map(|s| (s.name.clone(), p[s.range()].to_vec()))
            .collect();
        Ref {
            cfg: cfg.clone(),
            t,
        }
    }

    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let w = &self.t[&format!("{name}.weight")];
        let b = &self.t[&format!("{name}.bias")];
        let (out, inp) = (b.len(), w.len() / b.len());
        let mut y = Vec::with_capacity(x.len() / inp * out);
        for xr in x.chunks(inp) {
            for o in 0..out {
                y.push(b[o] + dot(xr, &w[o * inp..(o + 1) * inp]));
            }
        }
        y
    }

    fn mlp(&self, prefix: &str, n: usize, x: &[f64]) -> Vec<f64> {
        let mut h = x.to_vec();
        for j in 0..n {
            h = self.linear(&format!("{prefix}.{j}"), &h);
            if j + 1 < n {
                h.iter_mut().for_each(|v| *v = gelu(*v));
            }
        }
        h
    }

    fn layer_norm(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let g = &self.t[&format!("{name}.weight")];
        let b = &self.t[&format!("{name}.bias")];
        let d = g.len();
        let mut y = Vec::with_capacity(x.len());
        for xr in x.chunks(d) {
            let m = xr.iter().sum::<f64>() / d as f64;
            let v = xr.iter().map(|a| (a - m).powi(2)).sum::<f64>() / d as f64;
            for i in 0..d {
                y.push((xr[i] - m) / (v + 1e-5).sqrt() * g[i] + b[i]);
            }
        }
        y
    }

    fn emb(&self, k: u32) -> Vec<f64> {
        let e = self.cfg.level_embed_dim;
        let half = e / 2;
        let mut v = vec![0.0; e];
        for i in 0..half {
            let f = (-(10000f64.ln()) * i as f64 / half as f64).exp();
            v[i] = (k as f64 * f).sin();
            v[half + i] = (k as f64 * f).cos();
        }
        v
    }

    fn fusion(&self) -> Value {
        serde_json::to_value(self.cfg.fusion.as_ref().unwrap()).unwrap()
    }

    /// SPEC §9: the fused tokens and the auxiliary losses.
    pub fn front(&self, x: &[f64], levels: &[u32], batch: usize, steps: usize) -> Front {
        let c = &self.cfg;
        let fz = self.fusion();
        let senses: Vec<String> = fz["senses"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect();
        let anchor = fz["anchor"].as_str().unwrap();
        let a = fz["dim"].as_u64().unwrap() as usize;
        let fuse = fz.get("fuse").and_then(|v| v.as_str()).unwrap_or("softmax");
        let inter = fz
            .get("interaction")
            .and_then(|v| v.as_str())
            .unwrap_or("relaxed");
        let k = c.levels as u32;
        let mc = c.modalities.len();
        let dx = c.feature_dim();
        let idx = |n: &str| c.modalities.iter().position(|m| m.name == n).unwrap();
        let spans = c.spans();
        let rows = batch * steps;
        let s_n = senses.len();
        let col = |name: &str| -> Vec<f64> {
            let sp = spans[idx(name)].clone();
            (0..rows)
                .flat_map(|r| x[r * dx + sp.start..r * dx + sp.end].to_vec())
                .collect()
        };
        // Per sense z_{t,m} = P_m(f_m(x)), and the reconstruction loss.
        let mut z = vec![vec![0.0; rows * a]; s_n];
        let (mut ssl, mut ssl_n) = (0.0, 0usize);
        let present = |r: usize, s: usize| levels[r * mc + idx(&senses[s])] < k;
        for (s, name) in senses.iter().enumerate() {
            let xs = col(name);
            let lat = self.mlp(&format!("fusion.expert.{name}"), 4, &xs);
            let rec = self.mlp(&format!("fusion.decoder.{name}"), 3, &lat);
            z[s] = self.linear(&format!("fusion.proj.{name}"), &lat);
            let d = c.modalities[idx(name)].dim;
            for r in 0..rows {
                if present(r, s) {
                    for i in 0..d {
                        ssl += (rec[r * d + i] - xs[r * d + i]).powi(2);
                        ssl_n += 1;
                    }
                }
            }
        }
        let cc = self.linear("fusion.anchor", &col(anchor));
        let ai = idx(anchor);
        let width = if fuse == "concat" { s_n * a } else { a };
        let mut w = vec![0.0; rows * s_n * a];
        let (mut norm, mut norm_n) = (0.0, 0usize);
        let mut yps = vec![vec![0.0; width]; rows];
        for b in 0..batch {
            let clean: Vec<usize> = (0..steps)
                .filter(|&t| levels[(b * steps + t) * mc + ai] == 0)
                .collect();
            let used: Vec<usize> = if clean.is_empty() {
                (0..steps).collect()
            } else {
                clean
            };
            let cbar: Vec<f64> = (0..a)
                .map(|i| {
                    used.iter()
                        .map(|&t| cc[(b * steps + t) * a + i])
                        .sum::<f64>()
                        / used.len() as f64
                })
                .collect();
            for t in 0..steps {
                let r = b * steps + t;
                let here: Vec<usize> = (0..s_n).filter(|&s| present(r, s)).collect();
                if here.is_empty() {
                    continue;
                }
                // Eq. 1.
                let zs: Vec<Vec<f64>> = (0..s_n)
                    .map(|s| {
                        let zr = &z[s][r * a..(r + 1) * a];
                        (0..a)
                            .map(|j| {
                                let f: f64 = (0..a)
                                    .map(|i| {
                                        let den: f64 =
                                            (0..a).map(|l| (cbar[i] * zr[l]).exp()).sum();
                                        (cbar[i] * zr[j]).exp() / den
                                    })
                                    .sum();
                                zr[j] * f
                            })
                            .collect()
                    })
                    .collect();
                // Eq. 2 and the ablations.
                let mut y = vec![0.0; width];
                for j in 0..a {
                    match fuse {
                        "softmax" => {
                            let den: f64 = here.iter().map(|&s| zs[s][j].exp()).sum();
                            for &s in &here {
                                let ww = zs[s][j].exp() / den;
                                w[(r * s_n + s) * a + j] = ww;
                                y[j] += ww * zs[s][j];
                            }
                        }
                        "mean" => {
                            for &s in &here {
                                w[(r * s_n + s) * a + j] = 1.0 / here.len() as f64;
                                y[j] += zs[s][j] / here.len() as f64;
                            }
                        }
                        "max" => {
                            let best = here
                                .iter()
                                .copied()
                                .reduce(|p, q| if zs[q][j] > zs[p][j] { q } else { p })
                                .unwrap();
                            w[(r * s_n + best) * a + j] = 1.0;
                            y[j] = zs[best][j];
                        }
                        "concat" => {
                            for &s in &here {
                                w[(r * s_n + s) * a + j] = 1.0;
                                y[s * a + j] = zs[s][j];
                            }
                        }
                        other => panic!("fuse {other}"),
                    }
                }
                // Eq. 4 (or 3, or none) per a-wide block, c_{−1} = c_0.
                let tp = if t == 0 { r } else { r - 1 };
                let prev = &cc[tp * a..(tp + 1) * a];
                let cur = &cc[r * a..(r + 1) * a];
                for blk in y.chunks(a).enumerate() {
                    let (bi, yb) = blk;
                    let nrm = dot(prev, prev).sqrt();
                    let proj = match inter {
                        "relaxed" => dot(yb, prev) < 0.0,
                        "hard" => true,
                        _ => false,
                    };
                    let out: Vec<f64> = if proj && nrm > 1e-12 {
                        let s = dot(yb, prev) / nrm;
                        yb.iter().zip(prev).map(|(v, p)| v - s * p / nrm).collect()
                    } else {
                        yb.to_vec()
                    };
                    let dn: f64 = cur
                        .iter()
                        .zip(prev)
                        .map(|(p, q)| (p - q).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    norm += (dot(&out, &out).sqrt() - dn).powi(2);
                    norm_n += 1;
                    yps[r][bi * a..(bi + 1) * a].copy_from_slice(&out);
                }
            }
        }
        let mut u = Vec::new();
        for r in 0..rows {
            for (m, sp) in spans.iter().enumerate() {
                if senses.contains(&c.modalities[m].name) {
                    continue;
                }
                u.extend_from_slice(&x[r * dx + sp.start..r * dx + sp.end]);
                u.extend(self.emb(levels[r * mc + m]));
            }
            let any = (0..s_n).any(|s| present(r, s));
            u.extend_from_slice(&yps[r]);
            u.extend(self.emb(if any { 0 } else { k }));
        }
        Front {
            u,
            w,
            ssl: if ssl_n > 0 { ssl / ssl_n as f64 } else { 0.0 },
            norm: if norm_n > 0 {
                norm / norm_n as f64
            } else {
                0.0
            },
        }
    }

    /// SPEC §3 steps 3–5 on the tokens.
    pub fn backbone(&self, u: &[f64], batch: usize, steps: usize) -> Vec<f64> {
        let c = &self.cfg;
        let d = c.d_model;
        let mut e1 = self.linear("embed.fc1", u);
        e1.iter_mut().for_each(|v| *v = gelu(*v));
        let mut h = self.linear("embed.fc2", &e1);
        let pos = &self.t["embed.pos"];
        for (r, row) in h.chunks_mut(d).enumerate() {
            row.iter_mut()
                .zip(&pos[(r % steps) * d..])
                .for_each(|(v, p)| *v += p);
        }
        let heads = c.n_heads;
        let dh = d / heads;
        for i in 0..c.n_layers {
            let p = format!("blocks.{i}");
            let qkv = self.linear(
                &format!("{p}.attn.qkv"),
                &self.layer_norm(&format!("{p}.norm1"), &h),
            );
            let mut att = vec![0.0; batch * steps * d];
            for b in 0..batch {
                let at = |t: usize, j: usize| qkv[(b * steps + t) * 3 * d + j];
                for hh in 0..heads {
                    for ti in 0..steps {
                        let s: Vec<f64> = (0..steps)
                            .map(|tj| {
                                (0..dh)
                                    .map(|q| at(ti, hh * dh + q) * at(tj, d + hh * dh + q))
                                    .sum::<f64>()
                                    / (dh as f64).sqrt()
                            })
                            .collect();
                        let den: f64 = s.iter().map(|v| v.exp()).sum();
                        for q in 0..dh {
                            att[(b * steps + ti) * d + hh * dh + q] = (0..steps)
                                .map(|tj| s[tj].exp() / den * at(tj, 2 * d + hh * dh + q))
                                .sum();
                        }
                    }
                }
            }
            let o = self.linear(&format!("{p}.attn.proj"), &att);
            h.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            let mut m = self.linear(
                &format!("{p}.mlp.fc1"),
                &self.layer_norm(&format!("{p}.norm2"), &h),
            );
            m.iter_mut().for_each(|v| *v = gelu(*v));
            let o = self.linear(&format!("{p}.mlp.fc2"), &m);
            h.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
        }
        self.linear("head.out", &self.layer_norm("head.norm", &h))
    }

    /// The fused training loss (SPEC §3 with §9): `λ1·mse + λ2·L_SSL +
    /// λ3·L_NORM`, the mse over non-sense entries with level ≥ 1, for the
    /// `v_prediction` target.
    #[allow(clippy::too_many_arguments)]
    pub fn loss(
        &self,
        abar: &[f32],
        x: &[f64],
        levels: &[u32],
        x0: &[f64],
        noise: &[f64],
        batch: usize,
        steps: usize,
    ) -> f64 {
        let c = &self.cfg;
        let fr = self.front(x, levels, batch, steps);
        let o = self.backbone(&fr.u, batch, steps);
        let fz = self.fusion();
        let senses: Vec<&str> = fz["senses"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let lam: Vec<f64> = match fz.get("lambda") {
            Some(v) => v
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect(),
            None => vec![10.0, 1.0, 0.1],
        };
        let (dx, mc) = (c.feature_dim(), c.modalities.len());
        let (mut sum, mut n) = (0.0, 0usize);
        for r in 0..batch * steps {
            for (m, sp) in c.spans().iter().enumerate() {
                let k = levels[r * mc + m] as usize;
                if k == 0 || senses.contains(&c.modalities[m].name.as_str()) {
                    continue;
                }
                let ab = abar[k] as f64;
                for i in sp.clone() {
                    let j = r * dx + i;
                    let target = ab.sqrt() * noise[j] - (1.0 - ab).sqrt() * x0[j];
                    sum += (o[j] - target).powi(2);
                    n += 1;
                }
            }
        }
        lam[0] * sum / n as f64 + lam[1] * fr.ssl + lam[2] * fr.norm
    }
}

/// A small fused config: an anchor latent, three senses, an action.
/// `senses` orders the fusion's list; `extra` adds keys to the block.
pub fn config(senses: &[&str], extra: Value) -> Config {
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    let mut fusion = json!({
        "senses": senses,
        "anchor": "cloud",
        "hidden": 6,
        "latent": 5,
        "dim": 4,
    });
    if let Value::Object(add) = extra {
        for (k, v) in add {
            fusion[k] = v;
        }
    }
    Config {
        modalities: vec![
            m("cloud", 4, Role::Observation),
            m("wrench", 3, Role::Observation),
            m("act", 2, Role::Action),
            m("joints", 2, Role::Observation),
            m("grip", 1, Role::Observation),
        ],
        d_model: 8,
        n_layers: 1,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 4,
        max_len: 6,
        levels: 20,
        prediction: Some(forcing::config::Prediction::VPrediction),
        fusion: Some(serde_json::from_value(fusion).unwrap()),
        extra: Default::default(),
    }
}

pub const SENSES: [&str; 3] = ["wrench", "joints", "grip"];

/// A model with every parameter moved off its init (so no bias sits at 0).
pub fn model(cfg: Config, seed: u64) -> Denoiser {
    let mut m = Denoiser::init(cfg, seed).unwrap();
    let mut rng = Rng::new(seed + 1000);
    for v in m.params.iter_mut() {
        *v += (0.3 * rng.normal()) as f32;
    }
    m
}

pub fn randn(rng: &mut Rng, n: usize, scale: f64) -> Vec<f32> {
    (0..n).map(|_| (rng.normal() * scale) as f32).collect()
}

pub fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&a| a as f64).collect()
}

pub fn rel_err(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "length");
    let num: f64 = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = want.iter().map(|w| w * w).sum::<f64>().sqrt();
    assert!(
        den > 0.0,
        "the reference is zero: the check would be vacuous"
    );
    num / den
}

/// Levels `[B, T, M]`: the anchor clean on the first two steps of each
/// window, everything else random below K (every sense present); the tests
/// set the absences they need.
pub fn levels(cfg: &Config, rng: &mut Rng, batch: usize, steps: usize) -> Vec<u32> {
    let mc = cfg.modalities.len();
    let k = cfg.levels as u64;
    let mut l = vec![0u32; batch * steps * mc];
    for b in 0..batch {
        for t in 0..steps {
            for m in 0..mc {
                l[(b * steps + t) * mc + m] = match m {
                    0 if t < 2 => 0,
                    _ => rng.below(k) as u32,
                };
            }
        }
    }
    l
}
