//! Data parallelism over a batch: its windows split into one part per
//! thread, each with its own activations and gradient. On the small
//! products of these models (hundreds of rows, widths of 128–1024) faer
//! splitting every product over two threads gains 1.3× on a 2-core EPYC;
//! running whole parts side by side keeps each thread's products, its
//! element-wise work and its attention to itself (`cpu::gemm::par_for`
//! keeps a part's products on its thread).
//!
//! A loss that is a mean over counted values, with nothing else mixing
//! windows, splits exactly: each part's mean and gradient weighted by its
//! share of the counted values sum to the whole batch's. Only the order of
//! the gradient's sums changes, so a run depends on the number of threads
//! (as on the instruction set), not on their timing.

pub use crate::cpu::gemm::count_for;

use super::net::Workspace;
use crate::config::Config;
use std::ops::Range;

/// One part of a batch: its windows, activations, loss gradient at the head
/// output and parameter gradient.
pub struct Part {
    pub windows: Range<usize>,
    pub ws: Workspace,
    pub d_out: Vec<f32>,
    pub grads: Vec<f32>,
}

/// `count` parts (at most one per window, at least one) of a batch of
/// `batch` windows of `steps` rows for a model of `n_params` parameters, as
/// even as the windows allow (`count_for` says how many pay).
pub fn parts(c: &Config, n_params: usize, batch: usize, steps: usize, count: usize) -> Vec<Part> {
    let count = count.clamp(1, batch.max(1));
    (0..count)
        .map(|i| {
            let windows = i * batch / count..(i + 1) * batch / count;
            let n = windows.len();
            Part {
                ws: Workspace::new(c, n, steps),
                d_out: vec![0.0; n * steps * c.feature_dim()],
                // A single part writes straight into the caller's gradient.
                grads: if count > 1 {
                    vec![0.0; n_params]
                } else {
                    Vec::new()
                },
                windows,
            }
        })
        .collect()
}

/// `grads += Σ_p share[p]·parts[p]` over parameter gradients, split over
/// the threads by parameter range; every value sums its parts in order.
pub fn combine(parts: &[&[f32]], shares: &[f32], grads: &mut [f32]) {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    grads
        .par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(i, out)| {
            let span = i * CHUNK..i * CHUNK + out.len();
            for (p, &w) in parts.iter().zip(shares) {
                for (o, &g) in out.iter_mut().zip(&p[span.clone()]) {
                    *o += w * g;
                }
            }
        });
}

/// The parameter gradients of `parts`, for `combine`.
pub fn grads_of(parts: &[Part]) -> Vec<&[f32]> {
    parts.iter().map(|p| &p.grads[..]).collect()
}
