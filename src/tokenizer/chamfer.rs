//! Chamfer distance between two point clouds, to report reconstructions.

use crate::error::Result;
use crate::{bail, ensure};

/// `mean_{p∈a} min_{q∈b} |p−q|² + mean_{q∈b} min_{p∈a} |p−q|²` (squared
/// Euclidean, both directions averaged over their own points and summed, as
/// Luo & Hu's evaluation) for `a: [n_a, 3]` and `b: [n_b, 3]`. Exact, O(n_a·n_b).
pub fn chamfer(a: &[f32], n_a: usize, b: &[f32], n_b: usize) -> Result<f32> {
    ensure!(
        n_a > 0 && n_b > 0,
        "chamfer: both clouds need at least one point"
    );
    ensure!(
        a.len() == n_a * 3 && b.len() == n_b * 3,
        "chamfer: {} and {} values do not make clouds of {n_a} and {n_b} points × 3",
        a.len(),
        b.len()
    );
    if let Some(i) = a.iter().chain(b).position(|v| !v.is_finite()) {
        bail!("chamfer: non-finite value at index {i}");
    }
    let mut min_a = vec![f32::INFINITY; n_a];
    let mut min_b = vec![f32::INFINITY; n_b];
    for (i, p) in a.chunks_exact(3).enumerate() {
        for (j, q) in b.chunks_exact(3).enumerate() {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            min_a[i] = min_a[i].min(d);
            min_b[j] = min_b[j].min(d);
        }
    }
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    Ok((mean(&min_a) + mean(&min_b)) as f32)
}
