//! An independent, naive f64 implementation of the composed FDP model of
//! SPEC §8 (and the §3 pieces it is made of), written from the spec: it reads
//! every tensor by its `fdp/1` name and shares no code with the engine
//! beyond the config struct. Plus random FDP models for the tests.
#![allow(dead_code)]

use forcing::config::{Config, Prediction};
use forcing::fdp::{Fdp, ResidualConfig};
use forcing::rng::Rng;
use safetensors::SafeTensors;
use std::collections::HashMap;

pub struct RefFdp {
    /// The base config (all modalities).
    pub cfg: Config,
    pub hidden: Vec<String>,
    /// Residual widths: d_model, n_heads, mlp_ratio.
    pub dr: usize,
    pub heads_r: usize,
    pub t: HashMap<String, Vec<f64>>,
}

fn gelu(v: f64) -> f64 {
    0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh())
}

impl RefFdp {
    /// Parses `fdp/1` bytes by tensor name.
    pub fn from_bytes(bytes: &[u8]) -> RefFdp {
        let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
        let meta = meta.metadata().as_ref().unwrap();
        assert_eq!(meta["forcing.format"], "fdp/1");
        let json: serde_json::Value = serde_json::from_str(&meta["forcing.config"]).unwrap();
        let cfg: Config = serde_json::from_value(json.clone()).unwrap();
        let fdp = &json["fdp"];
        let hidden = fdp["hidden"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect();
        let dr = fdp["residual"]["d_model"].as_u64().unwrap() as usize;
        let heads_r = fdp["residual"]["n_heads"].as_u64().unwrap() as usize;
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
        RefFdp {
            cfg,
            hidden,
            dr,
            heads_r,
            t,
        }
    }

    fn p(&self, name: &str) -> &[f64] {
        self.t
            .get(name)
            .unwrap_or_else(|| panic!("no tensor {name}"))
    }

    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let w = self.p(&format!("{name}.weight"));
        let b = self.p(&format!("{name}.bias"));
        let out = b.len();
        let inp = w.len() / out;
        let rows = x.len() / inp;
        let mut y = vec![0.0; rows * out];
        for r in 0..rows {
            for o in 0..out {
                y[r * out + o] = b[o]
                    + (0..inp)
                        .map(|i| x[r * inp + i] * w[o * inp + i])
                        .sum::<f64>();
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

    /// SPEC §3.1–3 under `prefix` ("base." or "residual.").
    fn embed(&self, prefix: &str, x: &[f64], levels: &[u32], steps: usize) -> Vec<f64> {
        let c = &self.cfg;
        let (e, dx, m_count) = (c.level_embed_dim, c.feature_dim(), c.n_modalities());
        let half = e / 2;
        let rows = x.len() / dx;
        let mut u = Vec::new();
        for r in 0..rows {
            let mut off = 0;
            for (m, md) in c.modalities.iter().enumerate() {
                u.extend_from_slice(&x[r * dx + off..r * dx + off + md.dim]);
                off += md.dim;
                let k = levels[r * m_count + m] as f64;
                let f = |i: usize| (-(10000f64.ln()) * i as f64 / half as f64).exp();
                u.extend((0..half).map(|i| (k * f(i)).sin()));
                u.extend((0..half).map(|i| (k * f(i)).cos()));
            }
        }
        let h1: Vec<f64> = self
            .linear(&format!("{prefix}embed.fc1"), &u)
            .into_iter()
            .map(gelu)
            .collect();
        let mut h = self.linear(&format!("{prefix}embed.fc2"), &h1);
        let pos = self.p(&format!("{prefix}embed.pos"));
        let d = h.len() / rows;
        for r in 0..rows {
            for j in 0..d {
                h[r * d + j] += pos[(r % steps) * d + j];
            }
        }
        h
    }

    /// One SPEC §3.4 block `{prefix}blocks.{i}` on `h`.
    fn block(&self, prefix: &str, i: usize, h: &[f64], heads: usize, steps: usize) -> Vec<f64> {
        let pre = format!("{prefix}blocks.{i}");
        let d = self.p(&format!("{pre}.norm1.weight")).len();
        let rows = h.len() / d;
        let batch = rows / steps;
        let dh = d / heads;
        let qkv = self.linear(
            &format!("{pre}.attn.qkv"),
            &self.layer_norm(&format!("{pre}.norm1"), h),
        );
        let mut att = vec![0.0; rows * d];
        for b in 0..batch {
            for hd in 0..heads {
                let at = |t: usize, part: usize, j: usize| {
                    qkv[(b * steps + t) * 3 * d + part * d + hd * dh + j]
                };
                for i in 0..steps {
                    let s: Vec<f64> = (0..steps)
                        .map(|t| {
                            (0..dh).map(|j| at(i, 0, j) * at(t, 1, j)).sum::<f64>()
                                / (dh as f64).sqrt()
                        })
                        .collect();
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = s.iter().map(|v| (v - mx).exp()).sum();
                    for j in 0..dh {
                        att[(b * steps + i) * d + hd * dh + j] = (0..steps)
                            .map(|t| (s[t] - mx).exp() / z * at(t, 2, j))
                            .sum();
                    }
                }
            }
        }
        let mut out: Vec<f64> = h.to_vec();
        for (o, a) in out
            .iter_mut()
            .zip(self.linear(&format!("{pre}.attn.proj"), &att))
        {
            *o += a;
        }
        let m1: Vec<f64> = self
            .linear(
                &format!("{pre}.mlp.fc1"),
                &self.layer_norm(&format!("{pre}.norm2"), &out),
            )
            .into_iter()
            .map(gelu)
            .collect();
        for (o, m) in out
            .iter_mut()
            .zip(self.linear(&format!("{pre}.mlp.fc2"), &m1))
        {
            *o += m;
        }
        out
    }

    /// The composed head output `o` of SPEC §8 for `x [B,T,D]`, `levels [B,T,M]`.
    pub fn forward(&self, x: &[f64], levels: &[u32], steps: usize) -> Vec<f64> {
        let c = &self.cfg;
        let (dx, m_count) = (c.feature_dim(), c.n_modalities());
        // Base view: hidden features 0, hidden levels K.
        let mut xb = x.to_vec();
        let mut lb = levels.to_vec();
        for r in 0..x.len() / dx {
            let mut off = 0;
            for (m, md) in c.modalities.iter().enumerate() {
                if self.hidden.contains(&md.name) {
                    xb[r * dx + off..r * dx + off + md.dim].fill(0.0);
                    lb[r * m_count + m] = c.levels as u32;
                }
                off += md.dim;
            }
        }
        let mut h = self.embed("base.", &xb, &lb, steps);
        let mut r = self.embed("residual.", x, levels, steps);
        for i in 0..c.n_layers {
            r = self.block("residual.", i, &r, self.heads_r, steps);
            h = self.block("base.", i, &h, c.n_heads, steps);
            let z = self.linear(&format!("residual.zero.{i}"), &r);
            for (hv, zv) in h.iter_mut().zip(z) {
                *hv += zv;
            }
        }
        self.linear("base.head.out", &self.layer_norm("base.head.norm", &h))
    }

    /// The MDF loss of SPEC §3 on the composed output, over every entry at
    /// level ≥ 1, with `abar` the schedule.
    pub fn loss(
        &self,
        x: &[f64],
        levels: &[u32],
        x0: &[f64],
        eps: &[f64],
        steps: usize,
        abar: &[f32],
    ) -> f64 {
        let o = self.forward(x, levels, steps);
        let c = &self.cfg;
        let (dx, m_count) = (c.feature_dim(), c.n_modalities());
        let (mut sum, mut count) = (0.0, 0usize);
        for r in 0..x.len() / dx {
            let mut off = 0;
            for (m, md) in c.modalities.iter().enumerate() {
                let k = levels[r * m_count + m] as usize;
                if k >= 1 {
                    let a = abar[k] as f64;
                    for i in off..off + md.dim {
                        let j = r * dx + i;
                        let target = match c.prediction() {
                            Prediction::Epsilon => eps[j],
                            Prediction::VPrediction => a.sqrt() * eps[j] - (1.0 - a).sqrt() * x0[j],
                            Prediction::Sample => x0[j],
                        };
                        sum += (o[j] - target).powi(2);
                        count += 1;
                    }
                }
                off += md.dim;
            }
        }
        sum / count.max(1) as f64
    }
}

/// A random FDP model over a random base (`common::random_model`): a random
/// residual width and nonzero `Z_i` and LayerNorm affines when `nonzero`.
pub fn random_fdp(base: forcing::model::Denoiser, rng: &mut Rng, nonzero: bool) -> Fdp {
    let m = base.config.n_modalities();
    // Hide a random non-empty proper subset when there are two or more
    // modalities; with one modality nothing can be hidden.
    assert!(m >= 2);
    let mut hidden: Vec<String> = Vec::new();
    while hidden.is_empty() || hidden.len() == m {
        hidden = base
            .config
            .modalities
            .iter()
            .filter(|_| rng.uniform() < 0.5)
            .map(|md| md.name.clone())
            .collect();
    }
    let heads = 1 + rng.below(3) as usize;
    let residual = ResidualConfig {
        d_model: heads * (2 + rng.below(5) as usize),
        n_heads: heads,
        mlp_ratio: (1 + rng.below(3)) as f64,
    };
    let mut f = Fdp::init(base, &hidden, residual, rng.next_u64()).unwrap();
    if nonzero {
        for z in f.layout.zero.clone() {
            for v in &mut f.params[z.w..z.w + z.out * z.inp] {
                *v = (0.3 * rng.normal()) as f32;
            }
            for v in &mut f.params[z.b..z.b + z.out] {
                *v = (0.3 * rng.normal()) as f32;
            }
        }
        for n in f.layout.norms() {
            for v in &mut f.params[n.w..n.w + 2 * n.dim] {
                *v += (0.3 * rng.normal()) as f32;
            }
        }
    }
    f
}
