//! Training windows over aligned episodes, and the normalisation statistics.

use crate::ensure;
use crate::error::Result;
use crate::model::Stats;

/// `[batch, steps, dim]` raw features, with the tick time (ns) of every step.
#[derive(Clone, Debug, PartialEq)]
pub struct Windows {
    pub batch: usize,
    pub steps: usize,
    pub dim: usize,
    pub data: Vec<f32>,
    /// `[batch, steps]` tick times, for writing outputs on the recording's clock.
    pub stamps: Vec<u64>,
    /// The episode (index in the dataset) of each window.
    pub episode: Vec<usize>,
}

/// Windows of `steps` consecutive ticks starting at 0, `stride`, 2·`stride`, …
/// in each episode; a window never spans two episodes and a tail shorter than
/// `steps` is left out.
pub fn windows<'a>(
    episodes: impl IntoIterator<Item = (&'a [u64], &'a [f32])>,
    dim: usize,
    steps: usize,
    stride: usize,
) -> Result<Windows> {
    ensure!(steps > 0, "window length must be positive");
    ensure!(stride > 0, "window stride must be positive");
    let mut w = Windows {
        batch: 0,
        steps,
        dim,
        data: vec![],
        stamps: vec![],
        episode: vec![],
    };
    for (e, (ticks, data)) in episodes.into_iter().enumerate() {
        let mut start = 0;
        while start + steps <= ticks.len() {
            w.data
                .extend_from_slice(&data[start * dim..(start + steps) * dim]);
            w.stamps.extend_from_slice(&ticks[start..start + steps]);
            w.episode.push(e);
            w.batch += 1;
            start += stride;
        }
    }
    ensure!(
        w.batch > 0,
        "no episode has {steps} aligned steps for a window"
    );
    Ok(w)
}

/// A standard deviation below this is treated as a constant feature, and its
/// std is set to 1 (as scikit-learn's StandardScaler does): the feature is
/// centred but not scaled, instead of being blown up by 1/0.
pub const STD_FLOOR: f64 = 1e-6;

/// Per-feature mean and population standard deviation (numpy's default,
/// ddof 0) over all aligned steps of all episodes, accumulated in f64.
pub fn stats<'a>(rows: impl IntoIterator<Item = &'a [f32]>, dim: usize) -> Stats {
    let mut n = 0u64;
    let mut sum = vec![0f64; dim];
    let mut sq = vec![0f64; dim];
    let rows: Vec<&[f32]> = rows.into_iter().collect();
    for data in &rows {
        for row in data.chunks_exact(dim) {
            n += 1;
            for (s, &v) in sum.iter_mut().zip(row) {
                *s += v as f64;
            }
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n.max(1) as f64).collect();
    // A second pass around the mean avoids the cancellation of E[x²] − E[x]²
    // on features with a large offset (positions in metres far from 0).
    for data in &rows {
        for row in data.chunks_exact(dim) {
            for ((q, &v), m) in sq.iter_mut().zip(row).zip(&mean) {
                *q += (v as f64 - m).powi(2);
            }
        }
    }
    let std = sq
        .iter()
        .map(|q| {
            let s = (q / n.max(1) as f64).sqrt();
            if s < STD_FLOOR {
                1.0
            } else {
                s as f32
            }
        })
        .collect();
    Stats {
        mean: mean.iter().map(|&m| m as f32).collect(),
        std,
    }
}
