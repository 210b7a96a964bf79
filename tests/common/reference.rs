//! An independent, naive f64 implementation of SPEC §2–§4, written from the
//! spec alone: it reads parameters by tensor name from checkpoint bytes and
//! shares no code with the engine beyond the config struct.

use forcing::config::{Config, Prediction};
use safetensors::SafeTensors;
use std::collections::HashMap;

pub struct RefModel {
    pub cfg: Config,
    t: HashMap<String, Vec<f64>>,
}

impl RefModel {
    /// Parses `denoiser/1` bytes by name.
    pub fn from_bytes(bytes: &[u8]) -> RefModel {
        let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
        let cfg_text = meta.metadata().as_ref().unwrap()["forcing.config"].clone();
        let cfg: Config = serde_json::from_str(&cfg_text).unwrap();
        let st = SafeTensors::deserialize(bytes).unwrap();
        let mut t = HashMap::new();
        for (name, view) in st.tensors() {
            let v: Vec<f64> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect();
            t.insert(name, v);
        }
        RefModel { cfg, t }
    }

    fn p(&self, name: &str) -> &[f64] {
        &self.t[name]
    }

    /// y = x Wᵀ + b, W stored [out, in].
    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let w = self.p(&format!("{name}.weight"));
        let b = self.p(&format!("{name}.bias"));
        let out = b.len();
        let inp = w.len() / out;
        let rows = x.len() / inp;
        let mut y = vec![0.0; rows * out];
        for r in 0..rows {
            for o in 0..out {
                let mut s = b[o];
                for i in 0..inp {
                    s += x[r * inp + i] * w[o * inp + i];
                }
                y[r * out + o] = s;
            }
        }
        y
    }

    fn layer_norm(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let g = self.p(&format!("{name}.weight"));
        let b = self.p(&format!("{name}.bias"));
        let d = g.len();
        let mut y = vec![0.0; x.len()];
        for (xr, yr) in x.chunks(d).zip(y.chunks_mut(d)) {
            let mean = xr.iter().sum::<f64>() / d as f64;
            let var = xr.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
            for i in 0..d {
                yr[i] = (xr[i] - mean) / (var + 1e-5).sqrt() * g[i] + b[i];
            }
        }
        y
    }

    /// The head output o for x [B,T,D] and levels [B,T,M].
    pub fn forward(&self, x: &[f64], levels: &[u32], batch: usize, steps: usize) -> Vec<f64> {
        let c = &self.cfg;
        let (d, e, m_count, dx) = (
            c.d_model,
            c.level_embed_dim,
            c.modalities.len(),
            c.feature_dim(),
        );
        let half = e / 2;
        let mut u = Vec::new();
        for bt in 0..batch * steps {
            let mut off = 0;
            for (m, md) in c.modalities.iter().enumerate() {
                u.extend_from_slice(&x[bt * dx + off..bt * dx + off + md.dim]);
                off += md.dim;
                // diffusers' get_timestep_embedding forms the exponent, the
                // frequency and k·f in f32 (SPEC §3 follows it); the rest is f64.
                let k = levels[bt * m_count + m] as f32;
                let f = |i: usize| {
                    let exponent = -(10000f64.ln()) as f32 * i as f32 / half as f32;
                    (exponent as f64).exp() as f32
                };
                let arg = |i: usize| (k * f(i)) as f64;
                u.extend((0..half).map(|i| arg(i).sin()));
                u.extend((0..half).map(|i| arg(i).cos()));
            }
        }
        let gelu = |v: f64| {
            0.5 * v
                * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh())
        };
        let mut h: Vec<f64> = self.linear("embed.fc1", &u).into_iter().map(gelu).collect();
        h = self.linear("embed.fc2", &h);
        let pos = self.p("embed.pos");
        for bt in 0..batch * steps {
            let t = bt % steps;
            for j in 0..d {
                h[bt * d + j] += pos[t * d + j];
            }
        }
        let heads = c.n_heads;
        let dh = d / heads;
        for l in 0..c.n_layers {
            let pre = format!("blocks.{l}");
            let qkv = self.linear(
                &format!("{pre}.attn.qkv"),
                &self.layer_norm(&format!("{pre}.norm1"), &h),
            );
            let mut att = vec![0.0; batch * steps * d];
            for b in 0..batch {
                for hd in 0..heads {
                    for i in 0..steps {
                        let q = |t: usize, j: usize| qkv[(b * steps + t) * 3 * d + hd * dh + j];
                        let k = |t: usize, j: usize| qkv[(b * steps + t) * 3 * d + d + hd * dh + j];
                        let v =
                            |t: usize, j: usize| qkv[(b * steps + t) * 3 * d + 2 * d + hd * dh + j];
                        let s: Vec<f64> = (0..steps)
                            .map(|t| {
                                (0..dh).map(|j| q(i, j) * k(t, j)).sum::<f64>() / (dh as f64).sqrt()
                            })
                            .collect();
                        let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        let z: f64 = s.iter().map(|v| (v - mx).exp()).sum();
                        for j in 0..dh {
                            att[(b * steps + i) * d + hd * dh + j] =
                                (0..steps).map(|t| (s[t] - mx).exp() / z * v(t, j)).sum();
                        }
                    }
                }
            }
            let a = self.linear(&format!("{pre}.attn.proj"), &att);
            for (hv, av) in h.iter_mut().zip(&a) {
                *hv += av;
            }
            let m1: Vec<f64> = self
                .linear(
                    &format!("{pre}.mlp.fc1"),
                    &self.layer_norm(&format!("{pre}.norm2"), &h),
                )
                .into_iter()
                .map(gelu)
                .collect();
            let m2 = self.linear(&format!("{pre}.mlp.fc2"), &m1);
            for (hv, mv) in h.iter_mut().zip(&m2) {
                *hv += mv;
            }
        }
        self.linear("head.out", &self.layer_norm("head.norm", &h))
    }
}

/// ᾱ over 0..=K from the SPEC §2 formulas in f64, with β_j held in f32 as
/// diffusers holds it (the golden schedule is exact only so; docs/spec-notes.md).
pub fn abar(k_levels: usize) -> Vec<f64> {
    let k = k_levels as f64;
    let f = |s: f64| {
        (((s + 0.008) / 1.008) * std::f64::consts::PI / 2.0)
            .cos()
            .powi(2)
    };
    let mut out = vec![1.0];
    let mut acp = 1.0;
    for j in 0..k_levels {
        let beta = (1.0 - f((j + 1) as f64 / k) / f(j as f64 / k)).min(0.999) as f32;
        acp *= (1.0 - beta) as f64;
        out.push(acp);
    }
    out
}

/// (x̂0, ε̂) of SPEC §3 at ᾱ = a.
pub fn x0_eps(p: Prediction, a: f64, x: f64, o: f64) -> (f64, f64) {
    let (sa, s1) = (a.sqrt(), (1.0 - a).sqrt());
    match p {
        Prediction::Epsilon => ((x - s1 * o) / sa, o),
        Prediction::VPrediction => (sa * x - s1 * o, s1 * x + sa * o),
        Prediction::Sample => (o, if s1 == 0.0 { 0.0 } else { (x - sa * o) / s1 }),
    }
}
