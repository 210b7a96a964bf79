//! From a dataset to the model's feature space: point cloud and camera
//! modalities are encoded by frozen tokenizers into latents (SPEC §5: "the
//! encoder is frozen while the denoiser trains"), every other modality
//! passes through.
//! Normalisation by the checkpoint's statistics happens after this.

use crate::config::{Config, Modality, Role};
use crate::data::OutKind;
use crate::data::{Dataset, Windows};
use crate::ensure;
use crate::error::Result;
use crate::model::Stats;
use crate::rng::Rng;
use crate::tokenizer::end_to_end::WindowClouds;
use crate::tokenizer::Encoders;

/// The modalities the model sees: a point cloud becomes `z` latent features
/// when a point cloud tokenizer is given, and stays raw xyz (3 · points)
/// otherwise; a camera frame becomes the image tokenizer's `z` latents (no
/// longer a frame layout) when one is given, and stays C × H × W otherwise.
pub fn model_modalities(ds: &Dataset, enc: &Encoders) -> Vec<Modality> {
    ds.modalities()
        .into_iter()
        .zip(ds.out_modalities())
        .map(|(mut m, out)| {
            match (out.kind, &enc.cloud, &enc.image) {
                (OutKind::Points, Some(t), _) => m.dim = t.config.z,
                (OutKind::Image(_), _, Some(t)) => {
                    m.dim = t.config.z;
                    m.image = None;
                }
                _ => {}
            }
            m
        })
        .collect()
}

/// Whether `enc` turns a dataset modality of this kind into latents.
fn encodes(kind: OutKind, enc: &Encoders) -> bool {
    match kind {
        OutKind::Points => enc.cloud.is_some(),
        OutKind::Image(_) => enc.image.is_some(),
        OutKind::Vector => false,
    }
}

/// `[N, T, D_model]` features of dataset windows (raw units, latents as
/// encoded). Overlapping windows share steps (stride 1 repeats every step T
/// times), so each distinct (episode, tick) cloud is encoded once, in one
/// batch per modality (the encoder treats clouds independently, so only f32
/// rounding of the batched matmuls can differ).
pub fn features(ds: &Dataset, w: &Windows, enc: &Encoders) -> Result<Vec<f32>> {
    encode(ds, w, enc, true)
}

/// [`features`] with every window's observed point clouds translated by
/// one N(0, `sigma`²) draw per axis (metres; the window's steps share it,
/// as a camera calibration error is shared by an episode's steps, like
/// `task eval --pc-noise`). The labels stay the expert's, so the model has
/// to place the hole by what else the cloud shows (the peg, held at the
/// tip). Privileged clouds are ground truth and stay put. Each shifted
/// cloud is encoded on its own: windows no longer share steps.
pub fn shifted_features(
    ds: &Dataset,
    w: &Windows,
    enc: &Encoders,
    sigma: f32,
    seed: u64,
) -> Result<Vec<f32>> {
    let mut w = w.clone();
    let mut rng = Rng::new(seed);
    let spans: Vec<_> = ds
        .spans()
        .into_iter()
        .zip(ds.out_modalities().iter().zip(ds.modalities()))
        .filter(|(_, (o, m))| o.is_points() && m.role == Role::Observation)
        .map(|(span, _)| span)
        .collect();
    for window in w.data.chunks_exact_mut(w.steps * w.dim) {
        let shift = [rng.normal(), rng.normal(), rng.normal()].map(|v| v as f32 * sigma);
        for row in window.chunks_exact_mut(w.dim) {
            for span in &spans {
                for p in row[span.clone()].chunks_exact_mut(3) {
                    for (v, s) in p.iter_mut().zip(shift) {
                        *v += s;
                    }
                }
            }
        }
    }
    encode(ds, &w, enc, false)
}

/// The features of `w`; with `share`, each distinct (episode, tick) cloud
/// or frame is encoded once.
fn encode(ds: &Dataset, w: &Windows, enc: &Encoders, share: bool) -> Result<Vec<f32>> {
    let outs = ds.out_modalities();
    if !outs.iter().any(|o| encodes(o.kind, enc)) {
        return Ok(w.data.clone());
    }
    let model = model_modalities(ds, enc);
    let d_model: usize = model.iter().map(|m| m.dim).sum();
    let rows = w.batch * w.steps;
    let (first_row, unique_of) = distinct_rows(w, share);
    let mut out = vec![0.0f32; rows * d_model];
    let (mut src, mut dst) = (0, 0);
    for (o, m) in outs.iter().zip(&model) {
        let inputs = || {
            let mut v = Vec::with_capacity(first_row.len() * o.dim);
            for &r in &first_row {
                v.extend_from_slice(&w.data[r * w.dim + src..r * w.dim + src + o.dim]);
            }
            v
        };
        let n = first_row.len();
        let z = match (o.kind, &enc.cloud, &enc.image) {
            (OutKind::Points, Some(t), _) => Some(t.encode(&inputs(), n, o.dim / 3)?),
            (OutKind::Image(_), _, Some(t)) => {
                ensure!(
                    t.config.frame_dim() == o.dim,
                    "modality '{}': frames of {} values, the image tokenizer reads {} × {} × {}",
                    o.name,
                    o.dim,
                    t.config.channels,
                    t.config.height,
                    t.config.width
                );
                Some(t.encode(&inputs(), n)?)
            }
            _ => None,
        };
        match z {
            Some(z) => {
                for (r, &u) in unique_of.iter().enumerate() {
                    out[r * d_model + dst..r * d_model + dst + m.dim]
                        .copy_from_slice(&z[u * m.dim..(u + 1) * m.dim]);
                }
            }
            None => {
                for r in 0..rows {
                    out[r * d_model + dst..r * d_model + dst + m.dim]
                        .copy_from_slice(&w.data[r * w.dim + src..r * w.dim + src + o.dim]);
                }
            }
        }
        src += o.dim;
        dst += m.dim;
    }
    Ok(out)
}

/// The distinct steps among the rows of `w` (with `share`, one per
/// (episode, tick); without, every row its own): the first row of each, and
/// which one each row is.
fn distinct_rows(w: &Windows, share: bool) -> (Vec<usize>, Vec<usize>) {
    let rows = w.batch * w.steps;
    let mut first_row = Vec::new();
    let mut unique_of = Vec::with_capacity(rows);
    let mut seen = std::collections::HashMap::new();
    for r in 0..rows {
        let key = if share {
            (w.episode[r / w.steps], w.stamps[r])
        } else {
            (r, 0)
        };
        let u = *seen.entry(key).or_insert_with(|| {
            first_row.push(r);
            first_row.len() - 1
        });
        unique_of.push(u);
    }
    (first_row, unique_of)
}

/// The raw clouds of every observed point cloud modality of `w`, each
/// distinct (episode, tick) cloud once, for training the encoder with the
/// denoiser (`tokenizer::end_to_end`).
pub fn window_clouds(ds: &Dataset, w: &Windows) -> Vec<WindowClouds> {
    let (first_row, unique_of) = distinct_rows(w, true);
    let of_row: Vec<u32> = unique_of.iter().map(|&u| u as u32).collect();
    ds.spans()
        .into_iter()
        .zip(ds.out_modalities().iter().zip(ds.modalities()))
        .enumerate()
        .filter(|(_, (_, (o, m)))| o.is_points() && m.role == Role::Observation)
        .map(|(modality, (span, (o, _)))| {
            let mut clouds = Vec::with_capacity(first_row.len() * span.len());
            for &r in &first_row {
                clouds.extend_from_slice(&w.data[r * w.dim + span.start..r * w.dim + span.end]);
            }
            WindowClouds {
                modality,
                points: o.dim / 3,
                clouds,
                of_row: of_row.clone(),
            }
        })
        .collect()
}

/// Per-feature statistics over every step of `[N, T, D]` features, with the
/// dataset reader's floor for constant features.
pub fn stats(features: &[f32], dim: usize) -> Stats {
    crate::data::window::stats(features.chunks_exact(dim), dim)
}

/// Clamps the observation features of every normalised row `[.., D]` to
/// ±`clip` stds. The runtime clips what it feeds a policy (one that presses
/// far harder than its demonstrations did would otherwise read tens of
/// stds), and training on the same clipped values keeps the two alike:
/// unclipped, the model learns from insertion forces of 9 stds that the
/// runtime never feeds it (docs/benchmarks.md).
pub fn clip_observations(cfg: &Config, rows: &mut [f32], clip: f32) {
    let spans: Vec<_> = cfg
        .spans()
        .into_iter()
        .zip(&cfg.modalities)
        .filter(|(_, m)| m.role == Role::Observation)
        .map(|(s, _)| s)
        .collect();
    for row in rows.chunks_exact_mut(cfg.feature_dim()) {
        for span in &spans {
            for v in &mut row[span.clone()] {
                *v = v.clamp(-clip, clip);
            }
        }
    }
}

/// Checks that a model's modalities are the dataset's (after tokenizing).
pub fn check_modalities(model: &[Modality], data: &[Modality]) -> Result<()> {
    ensure!(
        model.len() == data.len(),
        "the model has {} modalities, the dataset {}",
        model.len(),
        data.len()
    );
    for (m, d) in model.iter().zip(data) {
        ensure!(
            m.name == d.name && m.dim == d.dim && m.role == d.role,
            "model modality '{}' (dim {}, {:?}) does not match dataset modality '{}' (dim {}, {:?})",
            m.name,
            m.dim,
            m.role,
            d.name,
            d.dim,
            d.role
        );
    }
    Ok(())
}
