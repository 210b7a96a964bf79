//! The PointNet encoder of the point cloud tokenizer (SPEC §5) in plain f32
//! loops: a per-point MLP `3 → w_1 → … → w_n` (ReLU after all but the last
//! layer), max-pool over the points, then a head MLP `w_n → … → z` (ReLU
//! between layers). The reference for `shaders/pointnet.wgsl`; the
//! tokenizer loads its `encoder.mlp.{j}.*` / `encoder.head.{j}.*` tensors
//! into it.

use crate::ensure;
use crate::error::Result;
use crate::rng::Rng;

/// `y = x Wᵀ + b`, `weight [out, inp]` (PyTorch layout).
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub out: usize,
    pub inp: usize,
}

impl Dense {
    fn apply(&self, x: &[f32], relu: bool, y: &mut [f32]) {
        for (o, yv) in y.iter_mut().enumerate() {
            let w = &self.weight[o * self.inp..(o + 1) * self.inp];
            let v = self.bias[o] + x.iter().zip(w).map(|(a, b)| a * b).sum::<f32>();
            *yv = if relu { v.max(0.0) } else { v };
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct PointNetEncoder {
    pub mlp: Vec<Dense>,
    pub head: Vec<Dense>,
}

impl PointNetEncoder {
    /// Checks that the layers chain from 3 inputs to the latent.
    pub fn new(mlp: Vec<Dense>, head: Vec<Dense>) -> Result<PointNetEncoder> {
        ensure!(
            !mlp.is_empty() && !head.is_empty(),
            "pointnet: the per-point MLP and the head need at least one layer each"
        );
        ensure!(
            mlp[0].inp == 3,
            "pointnet: encoder.mlp.0 takes {} inputs, points have 3",
            mlp[0].inp
        );
        let mut prev = 0;
        for (j, (name, l)) in mlp
            .iter()
            .map(|l| ("mlp", l))
            .chain(head.iter().map(|l| ("head", l)))
            .enumerate()
        {
            ensure!(
                l.weight.len() == l.out * l.inp && l.bias.len() == l.out && l.out > 0,
                "pointnet: encoder.{name} layer {j} has weight {} / bias {} values for [{}, {}]",
                l.weight.len(),
                l.bias.len(),
                l.out,
                l.inp
            );
            ensure!(
                j == 0 || l.inp == prev,
                "pointnet: encoder.{name} layer {j} takes {} inputs, the layer before gives {prev}",
                l.inp
            );
            prev = l.out;
        }
        Ok(PointNetEncoder { mlp, head })
    }

    /// nn.Linear's default initialisation (uniform ±1/sqrt(fan_in)) for the
    /// widths `3 → mlp… ` and `→ head…`, from the documented RNG.
    pub fn init(mlp: &[usize], head: &[usize], seed: u64) -> Result<PointNetEncoder> {
        let mut rng = Rng::new(seed);
        let mut dense = |inp: usize, out: usize| {
            let bound = 1.0 / (inp as f64).sqrt();
            let mut draw = |n: usize| {
                (0..n)
                    .map(|_| ((2.0 * rng.uniform() - 1.0) * bound) as f32)
                    .collect::<Vec<f32>>()
            };
            Dense {
                weight: draw(out * inp),
                bias: draw(out),
                out,
                inp,
            }
        };
        let mut prev = 3;
        let mut layers = |widths: &[usize]| -> Vec<Dense> {
            widths
                .iter()
                .map(|&w| {
                    let l = dense(prev, w);
                    prev = w;
                    l
                })
                .collect()
        };
        let m = layers(mlp);
        let h = layers(head);
        PointNetEncoder::new(m, h)
    }

    /// z, the latent width.
    pub fn latent_dim(&self) -> usize {
        self.head.last().map_or(0, |l| l.out)
    }

    /// Latents `[clouds, z]` of `points [clouds, n_points, 3]`.
    pub fn encode(&self, points: &[f32], clouds: usize, n_points: usize) -> Result<Vec<f32>> {
        ensure!(n_points >= 1, "pointnet: a cloud needs at least one point");
        ensure!(
            points.len() == clouds * n_points * 3,
            "pointnet: {} values, expected clouds·points·3 = {}",
            points.len(),
            clouds * n_points * 3
        );
        let widest = self
            .mlp
            .iter()
            .chain(&self.head)
            .map(|l| l.out)
            .max()
            .unwrap_or(3)
            .max(3);
        let (mut a, mut b) = (vec![0f32; widest], vec![0f32; widest]);
        let last = self.mlp.len() - 1;
        let mut out = Vec::with_capacity(clouds * self.latent_dim());
        for cloud in points.chunks_exact(n_points * 3) {
            let pooled_w = self.mlp[last].out;
            let mut pooled = vec![f32::NEG_INFINITY; pooled_w];
            for p in cloud.chunks_exact(3) {
                a[..3].copy_from_slice(p);
                let mut width = 3;
                for (j, l) in self.mlp.iter().enumerate() {
                    l.apply(&a[..width], j < last, &mut b[..l.out]);
                    std::mem::swap(&mut a, &mut b);
                    width = l.out;
                }
                for (m, &v) in pooled.iter_mut().zip(&a[..pooled_w]) {
                    *m = m.max(v);
                }
            }
            a[..pooled_w].copy_from_slice(&pooled);
            let mut width = pooled_w;
            let hl = self.head.len() - 1;
            for (j, l) in self.head.iter().enumerate() {
                l.apply(&a[..width], j < hl, &mut b[..l.out]);
                std::mem::swap(&mut a, &mut b);
                width = l.out;
            }
            out.extend_from_slice(&a[..width]);
        }
        Ok(out)
    }
}
