//! The image tokenizer's encoder (docs/tokenizer.md, "Image tokenizer") on
//! the GPU: the patch embedding, the flattening layer and the latent layer,
//! each one `matmul.wgsl` dispatch (ReLU epilogues on the first two). The
//! frame is normalised and cut into patch rows on the CPU as it is
//! uploaded (a reordering, no arithmetic but the per-channel affine); the
//! patch features `[b·P, e]` are the flattened `[b, P·e]` rows in memory, so
//! the second layer reads the first's output as it is. Weights are uploaded
//! once; the buffers and bind groups of the last frame count are kept.

use super::pointnet::dense;
use super::{flags as fl, Dispatch, Gpu};
use crate::error::Result;
use crate::model::Linear;
use crate::tokenizer::image::net::patchify;
use crate::tokenizer::ImageTokenizer;
use std::sync::Arc;

struct Shape {
    frames: usize,
    input: wgpu::Buffer,
    output: wgpu::Buffer,
    readback: wgpu::Buffer,
    dispatches: Vec<Dispatch>,
}

pub struct GpuImageEncoder {
    gpu: Arc<Gpu>,
    tok: ImageTokenizer,
    weights: wgpu::Buffer,
    /// The patch, flattening and latent layers in the uploaded weights.
    layers: [Linear; 3],
    shape: Option<Shape>,
}

impl GpuImageEncoder {
    pub fn new(tok: &ImageTokenizer, gpu: Arc<Gpu>) -> Result<GpuImageEncoder> {
        let lay = &tok.layout;
        let mut flat = Vec::new();
        let mut place = |l: crate::tokenizer::layout::Lin| {
            let w = flat.len();
            flat.extend_from_slice(&tok.params[l.w..l.w + l.out * l.inp]);
            let b = flat.len();
            match l.b {
                Some(at) => flat.extend_from_slice(&tok.params[at..at + l.out]),
                None => flat.extend(std::iter::repeat_n(0.0, l.out)),
            }
            Linear {
                w,
                b,
                out: l.out,
                inp: l.inp,
            }
        };
        let layers = [place(lay.patch), place(lay.fc), place(lay.z)];
        gpu.check_size("the image encoder weights", (flat.len() * 4) as u64)?;
        Ok(GpuImageEncoder {
            weights: gpu.upload("image encoder weights", bytemuck::cast_slice(&flat)),
            gpu,
            tok: tok.clone(),
            layers,
            shape: None,
        })
    }

    fn build(&self, frames: usize) -> Result<Shape> {
        let g = &self.gpu;
        let c = &self.tok.config;
        let [patch, fc, z] = self.layers;
        let rows = frames * c.patches();
        g.check_size(
            &format!(
                "{frames} frames of {} × {} × {}",
                c.channels, c.height, c.width
            ),
            (rows * patch.inp.max(patch.out) * 4) as u64,
        )?;
        let input = g.scratch("patches", rows * patch.inp);
        let feat = g.scratch("patch features", rows * patch.out);
        let hidden = g.scratch("image hidden", frames * fc.out);
        let output = g.scratch("image latents", frames * z.out);
        let w = &self.weights;
        let dispatches = vec![
            dense(g, w, patch, fl::BIAS | fl::RELU, rows, &input, &feat),
            dense(g, w, fc, fl::BIAS | fl::RELU, frames, &feat, &hidden),
            dense(g, w, z, fl::BIAS, frames, &hidden, &output),
        ];
        Ok(Shape {
            frames,
            input,
            readback: g.staging((frames * z.out * 4) as u64),
            output,
            dispatches,
        })
    }

    /// Latents `[b, z]` of raw frames `[b, C, H, W]`, as
    /// [`ImageTokenizer::encode`].
    pub fn encode(&mut self, frames: &[f32], b: usize) -> Result<Vec<f32>> {
        self.tok.check_frames("encode", frames, b)?;
        if self.shape.as_ref().is_none_or(|s| s.frames != b) {
            self.shape = Some(self.build(b)?);
        }
        let g = &self.gpu;
        let s = self.shape.as_ref().expect("the shape was just built");
        let rows = patchify(&self.tok.config, &self.tok.map(frames), b);
        g.queue
            .write_buffer(&s.input, 0, bytemuck::cast_slice(&rows));
        let mut enc = g.encoder();
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            g.record(&mut pass, &s.dispatches, 0);
        }
        let bytes = (b * self.tok.config.z * 4) as u64;
        let out = g.finish_and_read(enc, &s.output, &s.readback, bytes)?;
        Ok(bytemuck::pod_collect_to_vec(&out))
    }
}
