//! The point cloud tokenizer of SPEC §5 (Luo & Hu 2021, "Diffusion
//! Probabilistic Models for 3D Point Cloud Generation", as an autoencoder):
//! a PointNet encoder maps a cloud to a latent `z`; a conditional point
//! diffusion decoder turns `z` back into points by DDPM sampling. Point
//! cloud modalities enter the MDF denoiser as these latents.
//! `end_to_end` trains the encoder with a denoiser's loss instead of
//! freezing it.
//!
//! Points are `[B, N, 3]` row-major f32 in raw (dataset) units; the stored
//! per-axis affine maps them to model units before the networks see them,
//! and decoded points are mapped back. `docs/tokenizer.md` has the details.

pub mod chamfer;
pub mod config;
pub mod encoders;
pub mod end_to_end;
pub mod format;
pub mod image;
pub mod layout;
pub mod net;
pub mod ops;
pub mod schedule;
pub mod train;

pub use chamfer::chamfer;
pub use config::TokenizerConfig;
pub use encoders::Encoders;
pub use image::{ImageTokenizer, ImageTokenizerConfig};
pub use layout::TokLayout;
pub use schedule::PointSchedule;
pub use train::{LrSchedule, Supervision};

use crate::error::Result;
use crate::rng::Rng;
use crate::{bail, ensure};

/// The fixed dataset affine, per axis: `model = raw · scale + shift`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Affine {
    pub scale: [f32; 3],
    pub shift: [f32; 3],
}

impl Affine {
    pub fn identity() -> Affine {
        Affine {
            scale: [1.0; 3],
            shift: [0.0; 3],
        }
    }

    /// Raw units to model units.
    pub fn map(&self, points: &[f32]) -> Vec<f32> {
        let mut out = points.to_vec();
        self.map_in_place(&mut out);
        out
    }

    /// [`Affine::map`] in place.
    pub fn map_in_place(&self, points: &mut [f32]) {
        for p in points.chunks_exact_mut(3) {
            for ((v, &s), &h) in p.iter_mut().zip(&self.scale).zip(&self.shift) {
                *v = *v * s + h;
            }
        }
    }

    /// Model units to raw units, in place.
    pub fn unmap(&self, points: &mut [f32]) {
        for p in points.chunks_exact_mut(3) {
            for ((v, &s), &h) in p.iter_mut().zip(&self.scale).zip(&self.shift) {
                *v = (*v - h) / s;
            }
        }
    }
}

/// A tokenizer: its config, every trainable parameter in one flat buffer
/// (in `layout` order) and the dataset affine.
#[derive(Clone, Debug)]
pub struct Tokenizer {
    pub config: TokenizerConfig,
    pub layout: TokLayout,
    pub params: Vec<f32>,
    pub affine: Affine,
    pub schedule: PointSchedule,
}

/// Networks run on at most this many points at once (whole clouds, at least
/// one), so memory for activations stays bounded (about 80 MB with SPEC's
/// decoder widths) whatever the batch.
const CHUNK_POINTS: usize = 8192;

fn clouds_per_chunk(n: usize) -> usize {
    (CHUNK_POINTS / n).max(1)
}

/// Checks a `[b, n, 3]` point buffer: the length and finite values.
fn check_points(what: &str, points: &[f32], b: usize, n: usize) -> Result<()> {
    ensure!(
        b > 0 && n > 0,
        "{what}: need at least one cloud and one point, got {b} clouds of {n} points"
    );
    let want = b.checked_mul(n).and_then(|v| v.checked_mul(3));
    ensure!(
        want == Some(points.len()),
        "{what}: {} values do not make {b} clouds of {n} points × 3",
        points.len()
    );
    if let Some(i) = points.iter().position(|v| !v.is_finite()) {
        bail!("{what}: non-finite value at index {i}");
    }
    Ok(())
}

impl Tokenizer {
    /// A fresh tokenizer with PyTorch's default `nn.Linear` initialisation
    /// (weights and biases uniform in ±1/sqrt(fan_in)), drawn from `seed` in
    /// tensor order, and the identity affine.
    pub fn init(config: TokenizerConfig, seed: u64) -> Result<Tokenizer> {
        config.validate()?;
        let layout = TokLayout::new(&config);
        // `lins()` lists the linears in file order.
        let params = layout::init_linears(&layout.lins(), layout.len, seed);
        Ok(Tokenizer {
            config,
            layout,
            params,
            affine: Affine::identity(),
            schedule: PointSchedule::new(),
        })
    }

    /// Assembles a tokenizer from validated parts.
    pub fn from_parts(
        config: TokenizerConfig,
        params: Vec<f32>,
        affine: Affine,
    ) -> Result<Tokenizer> {
        config.validate()?;
        let layout = TokLayout::new(&config);
        ensure!(
            params.len() == layout.len,
            "tokenizer has {} parameters, the config needs {}",
            params.len(),
            layout.len
        );
        ensure!(
            affine.scale.iter().all(|s| s.is_finite() && *s > 0.0)
                && affine.shift.iter().all(|s| s.is_finite()),
            "tokenizer affine needs finite positive scales and finite shifts, got {affine:?}"
        );
        Ok(Tokenizer {
            config,
            layout,
            params,
            affine,
            schedule: PointSchedule::new(),
        })
    }

    /// The values of a named parameter tensor.
    pub fn tensor(&self, name: &str) -> Option<&[f32]> {
        self.layout
            .tensors
            .iter()
            .find(|s| s.name == name)
            .map(|s| &self.params[s.range()])
    }

    /// Sets the affine from training clouds `[n_clouds, n_points, 3]`, as
    /// Luo & Hu's global normalisation: shift by the per-axis mean, divide by
    /// one standard deviation pooled over the three axes (so shapes keep
    /// their aspect ratio). Model units then have zero mean and unit spread.
    pub fn fit_affine(&mut self, clouds: &[f32], n_clouds: usize, n_points: usize) -> Result<()> {
        check_points("fit_affine", clouds, n_clouds, n_points)?;
        let count = (n_clouds * n_points) as f64;
        let mut mean = [0.0f64; 3];
        for p in clouds.chunks_exact(3) {
            for a in 0..3 {
                mean[a] += p[a] as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= count);
        let mut var = 0.0f64;
        for p in clouds.chunks_exact(3) {
            for a in 0..3 {
                var += (p[a] as f64 - mean[a]).powi(2);
            }
        }
        let std = (var / (3.0 * count)).sqrt();
        ensure!(
            std > 1e-12 && std.is_finite(),
            "fit_affine: the points have no spread (std {std:e}); cannot normalise"
        );
        let scale = (1.0 / std) as f32;
        self.affine = Affine {
            scale: [scale; 3],
            shift: [0, 1, 2].map(|a| (-mean[a] / std) as f32),
        };
        Ok(())
    }

    /// Latents `[b, z]` of raw clouds `points: [b, n, 3]` (any n ≥ 1).
    pub fn encode(&self, points: &[f32], b: usize, n: usize) -> Result<Vec<f32>> {
        check_points("encode", points, b, n)?;
        let zdim = self.config.z;
        let mut z = Vec::with_capacity(b * zdim);
        let per = clouds_per_chunk(n);
        for chunk in points.chunks(per * n * 3) {
            let cb = chunk.len() / (n * 3);
            let x = self.affine.map(chunk);
            let acts = net::encoder_forward(&self.params, &self.layout, &x, cb, n);
            z.extend_from_slice(acts.z());
        }
        Ok(z)
    }

    /// Clouds `[b, n_points, 3]` in raw units sampled from latents `z: [b, z]`
    /// by DDPM: `x_200 ~ N(0, I)`, then for `t = 200 … 1`
    /// `x_{t−1} = (x_t − β_t/sqrt(1−ᾱ_t) · ε̂) / sqrt(α_t) + σ_t · ξ` with
    /// `σ_t² = β_t` and `ξ ~ N(0, I)` (`ξ = 0` at `t = 1`), then the inverse
    /// affine. The RNG of `seed` draws `x_200` first, then `ξ` of each step,
    /// every draw in `[b, n_points, 3]` order.
    pub fn decode(&self, z: &[f32], b: usize, n_points: usize, seed: u64) -> Result<Vec<f32>> {
        let zdim = self.config.z;
        ensure!(
            b > 0 && n_points > 0,
            "decode: need at least one latent and one point"
        );
        ensure!(
            b.checked_mul(zdim) == Some(z.len()),
            "decode: {} latent values do not make {b} latents of size {zdim}",
            z.len()
        );
        if let Some(i) = z.iter().position(|v| !v.is_finite()) {
            bail!("decode: non-finite latent value at index {i}");
        }
        let total = b
            .checked_mul(n_points)
            .and_then(|v| v.checked_mul(3))
            .filter(|&v| v <= isize::MAX as usize / 4);
        let Some(total) = total else {
            bail!("decode: {b} clouds of {n_points} points are too many");
        };
        let mut rng = Rng::new(seed);
        let mut x = rng.normals(total);
        let per = clouds_per_chunk(n_points);
        let sched = &self.schedule;
        let mut eps = vec![0.0f32; total];
        for t in (1..=schedule::STEPS).rev() {
            let beta = sched.beta(t);
            for (ci, xc) in x.chunks(per * n_points * 3).enumerate() {
                let cb = xc.len() / (n_points * 3);
                let zc = &z[ci * per * zdim..(ci * per + cb) * zdim];
                let ctx = net::context(&vec![beta as f32; cb], zc, zdim);
                let (e, _) =
                    net::decoder_forward(&self.params, &self.layout, xc, &ctx, cb, n_points);
                let start = ci * per * n_points * 3;
                eps[start..start + e.len()].copy_from_slice(&e);
            }
            let c0 = 1.0 / sched.alpha(t).sqrt();
            let c1 = beta / (1.0 - sched.abar(t)).sqrt();
            let sigma = beta.sqrt();
            let (c0, c1, sigma) = (c0 as f32, c1 as f32, sigma as f32);
            for (xv, &ev) in x.iter_mut().zip(&eps) {
                *xv = c0 * (*xv - c1 * ev);
            }
            if t > 1 {
                for xv in x.iter_mut() {
                    *xv += sigma * rng.normal() as f32;
                }
            }
        }
        self.affine.unmap(&mut x);
        Ok(x)
    }
}
