//! The image tokenizer: a patch autoencoder that maps a camera frame to a
//! latent `z` and back (docs/tokenizer.md, "Image tokenizer"). Image
//! modalities enter the MDF denoiser as these latents, as point clouds enter
//! through the point cloud tokenizer: the encoder is frozen while the
//! denoiser trains.
//!
//! Frames are `[B, C, H, W]` row-major f32 as the data layer reads them
//! (bytes / 255, depth in metres); per-channel statistics of the training
//! frames map them to zero mean and unit spread before the networks.

pub mod config;
pub mod format;
pub mod metrics;
pub mod net;
pub mod train;

pub use config::ImageTokenizerConfig;
pub use net::ImageLayout;

use crate::error::Result;
use crate::{bail, ensure};

/// Per-channel normalisation, `model = (raw − mean) / std`.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelNorm {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// A channel whose spread is below this (a blank plane) keeps std 1, so its
/// constant value maps to a constant instead of dividing by nearly zero.
const MIN_STD: f64 = 1e-3;

/// An image tokenizer: its config, every trainable parameter in one flat
/// buffer (in `layout` order) and the channel statistics.
#[derive(Clone, Debug)]
pub struct ImageTokenizer {
    pub config: ImageTokenizerConfig,
    pub layout: ImageLayout,
    pub params: Vec<f32>,
    pub norm: ChannelNorm,
}

/// Frames decoded or encoded at once, so activation memory stays bounded
/// whatever the count.
const CHUNK_FRAMES: usize = 256;

impl ImageTokenizer {
    /// A fresh tokenizer with PyTorch's default `nn.Linear` initialisation
    /// drawn from `seed` in file order, and the identity normalisation.
    pub fn init(config: ImageTokenizerConfig, seed: u64) -> Result<ImageTokenizer> {
        config.validate()?;
        let layout = ImageLayout::new(&config);
        let params = crate::tokenizer::layout::init_linears(&layout.lins(), layout.len, seed);
        let c = config.channels;
        Ok(ImageTokenizer {
            config,
            layout,
            params,
            norm: ChannelNorm {
                mean: vec![0.0; c],
                std: vec![1.0; c],
            },
        })
    }

    /// Assembles a tokenizer from validated parts.
    pub fn from_parts(
        config: ImageTokenizerConfig,
        params: Vec<f32>,
        norm: ChannelNorm,
    ) -> Result<ImageTokenizer> {
        config.validate()?;
        let layout = ImageLayout::new(&config);
        ensure!(
            params.len() == layout.len,
            "image tokenizer has {} parameters, the config needs {}",
            params.len(),
            layout.len
        );
        ensure!(
            norm.mean.len() == config.channels && norm.std.len() == config.channels,
            "image tokenizer statistics cover {} channels, the frames have {}",
            norm.mean.len(),
            config.channels
        );
        ensure!(
            norm.std.iter().all(|s| s.is_finite() && *s > 0.0)
                && norm.mean.iter().all(|m| m.is_finite()),
            "image tokenizer needs finite means and finite positive stds, got {norm:?}"
        );
        Ok(ImageTokenizer {
            config,
            layout,
            params,
            norm,
        })
    }

    /// Checks `b` frames: the length and finite values.
    pub fn check_frames(&self, what: &str, frames: &[f32], b: usize) -> Result<()> {
        let c = &self.config;
        ensure!(b > 0, "{what}: need at least one frame");
        ensure!(
            b.checked_mul(c.frame_dim()) == Some(frames.len()),
            "{what}: {} values do not make {b} frames of {} × {} × {}",
            frames.len(),
            c.channels,
            c.height,
            c.width
        );
        if let Some(i) = frames.iter().position(|v| !v.is_finite()) {
            bail!("{what}: non-finite value at index {i}");
        }
        Ok(())
    }

    /// Sets the statistics from training frames `[n, C, H, W]`: per channel,
    /// the mean and standard deviation over every pixel of every frame.
    pub fn fit_norm(&mut self, frames: &[f32], n: usize) -> Result<()> {
        self.check_frames("fit_norm", frames, n)?;
        let plane = self.config.height * self.config.width;
        let ch = self.config.channels;
        let (mut mean, mut std) = (Vec::with_capacity(ch), Vec::with_capacity(ch));
        for c in 0..ch {
            let planes = || {
                frames
                    .chunks_exact(plane)
                    .skip(c)
                    .step_by(ch)
                    .flatten()
                    .map(|&v| v as f64)
            };
            let count = (n * plane) as f64;
            let m = planes().sum::<f64>() / count;
            let var = planes().map(|v| (v - m).powi(2)).sum::<f64>() / count;
            let s = var.sqrt();
            mean.push(m as f32);
            std.push(if s < MIN_STD { 1.0 } else { s as f32 });
        }
        self.norm = ChannelNorm { mean, std };
        Ok(())
    }

    /// Raw frames to model units.
    pub fn map(&self, frames: &[f32]) -> Vec<f32> {
        let plane = self.config.height * self.config.width;
        let ch = self.config.channels;
        let mut out = frames.to_vec();
        for (i, p) in out.chunks_exact_mut(plane).enumerate() {
            let (m, s) = (self.norm.mean[i % ch], self.norm.std[i % ch]);
            p.iter_mut().for_each(|v| *v = (*v - m) / s);
        }
        out
    }

    /// Model units to raw frames, in place.
    pub fn unmap(&self, frames: &mut [f32]) {
        let plane = self.config.height * self.config.width;
        let ch = self.config.channels;
        for (i, p) in frames.chunks_exact_mut(plane).enumerate() {
            let (m, s) = (self.norm.mean[i % ch], self.norm.std[i % ch]);
            p.iter_mut().for_each(|v| *v = *v * s + m);
        }
    }

    /// Latents `[b, z]` of raw frames `[b, C, H, W]`.
    pub fn encode(&self, frames: &[f32], b: usize) -> Result<Vec<f32>> {
        self.check_frames("encode", frames, b)?;
        let c = &self.config;
        let mut z = Vec::with_capacity(b * c.z);
        for chunk in frames.chunks(CHUNK_FRAMES * c.frame_dim()) {
            let cb = chunk.len() / c.frame_dim();
            let acts = net::encoder_forward(&self.params, &self.layout, c, &self.map(chunk), cb);
            z.extend_from_slice(&acts.z);
        }
        Ok(z)
    }

    /// Raw frames `[b, C, H, W]` decoded from latents `z: [b, z]`.
    pub fn decode(&self, z: &[f32], b: usize) -> Result<Vec<f32>> {
        let c = &self.config;
        ensure!(b > 0, "decode: need at least one latent");
        ensure!(
            b.checked_mul(c.z) == Some(z.len()),
            "decode: {} latent values do not make {b} latents of size {}",
            z.len(),
            c.z
        );
        if let Some(i) = z.iter().position(|v| !v.is_finite()) {
            bail!("decode: non-finite latent value at index {i}");
        }
        let mut frames = Vec::with_capacity(b * c.frame_dim());
        for chunk in z.chunks(CHUNK_FRAMES * c.z) {
            let cb = chunk.len() / c.z;
            let acts = net::decoder_forward(&self.params, &self.layout, c, chunk, cb);
            frames.extend(net::unpatchify(c, &acts.patches, cb));
        }
        self.unmap(&mut frames);
        Ok(frames)
    }
}
