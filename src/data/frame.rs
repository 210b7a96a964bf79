//! Point clouds relative to the end effector. A policy acts on where the
//! hole is *from the tip*; with clouds in the world frame the model has to
//! subtract the tip's position (proprioception) from the block's (the
//! latent) itself, each known only to millimetres. Subtracting the tip from
//! every point before the tokenizer sees the cloud hands it that offset
//! directly (docs/benchmarks.md: 84% → 90% closed-loop on the task). Only
//! the translation is removed; the axes stay the world's.

pub use crate::config::{valid_bounds, Bounds, RelativeAxes};

/// The points of `points` (x y z triples) inside `bounds` (inclusive),
/// resampled to `count` points as the dataset reader samples a cloud
/// (`features::sample_index`): the workspace crop of the 3D Diffusion
/// Policy, which drops the table and the room before the encoder sees the
/// scene. A max-pooling encoder reads the resampled cloud as the points
/// kept, repeats or not. `None` when no point is inside.
pub fn crop(points: &[f32], bounds: &Bounds, count: usize) -> Option<Vec<f32>> {
    let kept: Vec<&[f32]> = points
        .chunks_exact(3)
        .filter(|p| (0..3).all(|a| p[a] >= bounds[0][a] && p[a] <= bounds[1][a]))
        .collect();
    if kept.is_empty() {
        return None;
    }
    let mut out = Vec::with_capacity(count * 3);
    for i in 0..count {
        out.extend_from_slice(kept[super::features::sample_index(i, count, kept.len())]);
    }
    Some(out)
}

/// Subtracts `origin`'s x y z (or x y for `RelativeAxes::Xy`) from every
/// point of `points` (x y z triples); `origin` holds at least three values.
pub fn relative_to(points: &mut [f32], origin: &[f32], axes: RelativeAxes) {
    let origin = &origin[..axes.count()];
    for p in points.chunks_exact_mut(3) {
        for (v, o) in p.iter_mut().zip(origin) {
            *v -= o;
        }
    }
}
