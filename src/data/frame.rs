//! Point clouds relative to the end effector. A policy acts on where the
//! hole is *from the tip*; with clouds in the world frame the model has to
//! subtract the tip's position (proprioception) from the block's (the
//! latent) itself, each known only to millimetres. Subtracting the tip from
//! every point before the tokenizer sees the cloud hands it that offset
//! directly (docs/benchmarks.md: 84% → 90% closed-loop on the task). Only
//! the translation is removed; the axes stay the world's.

/// Subtracts `origin`'s first three values (x y z) from every point of
/// `points` (x y z triples).
pub fn relative_to(points: &mut [f32], origin: &[f32]) {
    for p in points.chunks_exact_mut(3) {
        for (v, o) in p.iter_mut().zip(origin) {
            *v -= o;
        }
    }
}
