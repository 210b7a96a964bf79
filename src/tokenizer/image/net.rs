//! The patch autoencoder's two networks on flat buffers, each a forward that
//! keeps what its backward needs and a backward that accumulates parameter
//! gradients (the ops of `tokenizer::ops`).
//!
//! Encoder: the frame cut into `P` patches of `C·p·p` values, one shared
//! linear per patch (a convolution whose stride is its kernel) and ReLU,
//! the `P·e` patch features flattened into a linear to `hidden` and ReLU,
//! then a linear to `z`. Decoder: the mirror, `z → hidden → P·e` (ReLU after
//! each) and one shared linear from each patch's features back to its
//! `C·p·p` values (a transposed convolution of the same stride).

use super::config::ImageTokenizerConfig;
use crate::model::TensorSlot;
use crate::tokenizer::layout::{Builder, Lin};
use crate::tokenizer::ops;

/// Where every parameter lives in the flat buffer, in file order.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageLayout {
    /// `encoder.patch`: `C·p·p → e`, per patch.
    pub patch: Lin,
    /// `encoder.fc`: `P·e → hidden`.
    pub fc: Lin,
    /// `encoder.z`: `hidden → z`.
    pub z: Lin,
    /// `decoder.fc`: `z → hidden`.
    pub dfc: Lin,
    /// `decoder.grid`: `hidden → P·e`.
    pub grid: Lin,
    /// `decoder.patch`: `e → C·p·p`, per patch.
    pub dpatch: Lin,
    pub tensors: Vec<TensorSlot>,
    pub len: usize,
}

impl ImageLayout {
    pub fn new(c: &ImageTokenizerConfig) -> ImageLayout {
        let mut b = Builder::new();
        let (pd, pe) = (c.patch_dim(), c.patches() * c.embed);
        let patch = b.lin("encoder.patch", c.embed, pd, true);
        let fc = b.lin("encoder.fc", c.hidden, pe, true);
        let z = b.lin("encoder.z", c.z, c.hidden, true);
        let dfc = b.lin("decoder.fc", c.hidden, c.z, true);
        let grid = b.lin("decoder.grid", pe, c.hidden, true);
        let dpatch = b.lin("decoder.patch", pd, c.embed, true);
        ImageLayout {
            patch,
            fc,
            z,
            dfc,
            grid,
            dpatch,
            tensors: b.tensors,
            len: b.len,
        }
    }

    /// Every linear in file order, for initialisation.
    pub fn lins(&self) -> [Lin; 6] {
        [
            self.patch,
            self.fc,
            self.z,
            self.dfc,
            self.grid,
            self.dpatch,
        ]
    }
}

/// Frames `[b, C, H, W]` as patch rows `[b·P, C·p·p]`: patches in raster
/// order, each patch's values channel first, then row, then column.
pub fn patchify(c: &ImageTokenizerConfig, frames: &[f32], b: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; frames.len()];
    for_patch_values(c, b, |patch_at, frame_at| out[patch_at] = frames[frame_at]);
    out
}

/// The inverse of [`patchify`]: patch rows back to frames `[b, C, H, W]`.
pub fn unpatchify(c: &ImageTokenizerConfig, rows: &[f32], b: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; rows.len()];
    for_patch_values(c, b, |patch_at, frame_at| out[frame_at] = rows[patch_at]);
    out
}

/// Calls `f(index in patch rows, index in frames)` for every value.
fn for_patch_values(c: &ImageTokenizerConfig, b: usize, mut f: impl FnMut(usize, usize)) {
    let (p, h, w) = (c.patch, c.height, c.width);
    let (gw, pd) = (w / p, c.patch_dim());
    let mut at = 0;
    for frame in 0..b {
        for patch in 0..c.patches() {
            let (y0, x0) = ((patch / gw) * p, (patch % gw) * p);
            for ch in 0..c.channels {
                for dy in 0..p {
                    let row = ((frame * c.channels + ch) * h + y0 + dy) * w + x0;
                    for dx in 0..p {
                        f(at, row + dx);
                        at += 1;
                    }
                }
            }
        }
        debug_assert_eq!(at, (frame + 1) * c.patches() * pd);
    }
}

/// Activations of one encoder forward of `b` frames.
pub struct EncoderActs {
    /// The frames as patch rows `[b·P, C·p·p]`.
    pub patches: Vec<f32>,
    /// Patch features after ReLU, `[b·P, e]` = `[b, P·e]`.
    pub feat: Vec<f32>,
    /// `[b, hidden]` after ReLU.
    pub hidden: Vec<f32>,
    /// `[b, z]`.
    pub z: Vec<f32>,
}

/// A linear (and ReLU) over `rows` rows.
fn layer(params: &[f32], l: Lin, x: &[f32], rows: usize, relu: bool) -> Vec<f32> {
    let mut y = vec![0.0f32; rows * l.out];
    ops::linear(params, l, x, &mut y, rows);
    if relu {
        ops::relu(&mut y);
    }
    y
}

/// Encodes normalised frames `[b, C, H, W]`.
pub fn encoder_forward(
    params: &[f32],
    lay: &ImageLayout,
    c: &ImageTokenizerConfig,
    frames: &[f32],
    b: usize,
) -> EncoderActs {
    let patches = patchify(c, frames, b);
    let feat = layer(params, lay.patch, &patches, b * c.patches(), true);
    let hidden = layer(params, lay.fc, &feat, b, true);
    let z = layer(params, lay.z, &hidden, b, false);
    EncoderActs {
        patches,
        feat,
        hidden,
        z,
    }
}

/// Backward of [`encoder_forward`] from `dz: [b, z]` (the frames are data:
/// no input gradient).
pub fn encoder_backward(
    params: &[f32],
    lay: &ImageLayout,
    acts: &EncoderActs,
    dz: &[f32],
    b: usize,
    grad: &mut [f32],
) {
    let mut dh = vec![0.0f32; b * lay.z.inp];
    ops::linear_backward(params, lay.z, &acts.hidden, dz, b, grad, Some(&mut dh));
    ops::relu_backward(&acts.hidden, &mut dh);
    let mut df = vec![0.0f32; b * lay.fc.inp];
    ops::linear_backward(params, lay.fc, &acts.feat, &dh, b, grad, Some(&mut df));
    ops::relu_backward(&acts.feat, &mut df);
    let rows = acts.patches.len() / lay.patch.inp;
    ops::linear_backward(params, lay.patch, &acts.patches, &df, rows, grad, None);
}

/// Activations of one decoder forward of `b` latents.
pub struct DecoderActs {
    /// `[b, hidden]` after ReLU.
    pub hidden: Vec<f32>,
    /// Patch features after ReLU, `[b, P·e]` = `[b·P, e]`.
    pub feat: Vec<f32>,
    /// The reconstruction as patch rows `[b·P, C·p·p]` (normalised units).
    pub patches: Vec<f32>,
}

/// Decodes latents `z: [b, z]`.
pub fn decoder_forward(
    params: &[f32],
    lay: &ImageLayout,
    c: &ImageTokenizerConfig,
    z: &[f32],
    b: usize,
) -> DecoderActs {
    let hidden = layer(params, lay.dfc, z, b, true);
    let feat = layer(params, lay.grid, &hidden, b, true);
    let patches = layer(params, lay.dpatch, &feat, b * c.patches(), false);
    DecoderActs {
        hidden,
        feat,
        patches,
    }
}

/// Backward of [`decoder_forward`] from the gradient of its patch rows;
/// returns `dz: [b, z]`.
pub fn decoder_backward(
    params: &[f32],
    lay: &ImageLayout,
    z: &[f32],
    acts: &DecoderActs,
    dpatches: &[f32],
    b: usize,
    grad: &mut [f32],
) -> Vec<f32> {
    let rows = dpatches.len() / lay.dpatch.out;
    let mut df = vec![0.0f32; rows * lay.dpatch.inp];
    ops::linear_backward(
        params,
        lay.dpatch,
        &acts.feat,
        dpatches,
        rows,
        grad,
        Some(&mut df),
    );
    ops::relu_backward(&acts.feat, &mut df);
    let mut dh = vec![0.0f32; b * lay.grid.inp];
    ops::linear_backward(params, lay.grid, &acts.hidden, &df, b, grad, Some(&mut dh));
    ops::relu_backward(&acts.hidden, &mut dh);
    let mut dz = vec![0.0f32; b * lay.dfc.inp];
    ops::linear_backward(params, lay.dfc, z, &dh, b, grad, Some(&mut dz));
    dz
}
