//! Shared pieces of the tensor-file commands (SPEC §7): loading a model onto
//! a device and reading `x [B, T, D]`-shaped inputs against its config.

use crate::backend::Engine;
use crate::device::{self, DeviceChoice};
use crate::ensure;
use crate::error::Result;
use crate::model::Denoiser;
use crate::tensors::TensorFile;
use std::path::Path;

/// Loads a `denoiser/1` or `fdp/1` checkpoint onto the device. The returned
/// denoiser describes inputs and outputs (an FDP's base: same modalities,
/// statistics and prediction type).
pub fn open(checkpoint: &Path, device: &str, verbose: bool) -> Result<(Denoiser, Box<dyn Engine>)> {
    let choice = DeviceChoice::parse(device)?;
    let any = crate::fdp::load_any(checkpoint)?;
    let model = any.denoiser().clone();
    let engine = device::open_any(any, choice)?;
    if verbose {
        eprintln!("device: {}", engine.device_name());
    }
    Ok((model, engine))
}

/// The FDP paper's baselines (SPEC §8) around an opened engine, as `sample`
/// and `task eval` select them: score composition with `compose`'s
/// checkpoint and weight λ, or modality-level guidance of `guide` with
/// weight `w`; otherwise the engine itself.
pub fn baseline(
    model: &Denoiser,
    engine: Box<dyn Engine>,
    compose: Option<(&Path, f32)>,
    guide: (&[String], f32),
    device: &str,
    seed: u64,
) -> Result<Box<dyn Engine>> {
    Ok(if let Some((other, lambda)) = compose {
        let (o, other) = open(other, device, false)?;
        crate::prepare::check_modalities(&model.config.modalities, &o.config.modalities)?;
        Box::new(crate::fdp::ScoreComposition::new(engine, other, lambda)?)
    } else if !guide.0.is_empty() {
        Box::new(crate::fdp::ModalityGuidance::new(
            engine, guide.0, guide.1, seed,
        )?)
    } else {
        engine
    })
}

/// `x [B, T, D]` checked against the model: D matches, 1 ≤ T ≤ max_len, B ≥ 1.
pub fn read_x(
    file: &mut TensorFile,
    model: &Denoiser,
    name: &str,
) -> Result<(usize, usize, Vec<f32>)> {
    let c = &model.config;
    let (shape, x) = file.take_f32(name, &[None, None, Some(c.feature_dim())])?;
    let (b, t) = (shape[0], shape[1]);
    ensure!(b >= 1, "{}: tensor '{name}' has batch 0", file.path);
    ensure!(
        t >= 1 && t <= c.max_len,
        "{}: tensor '{name}' has {t} timesteps; the model takes 1 to max_len = {}",
        file.path,
        c.max_len
    );
    Ok((b, t, x))
}

/// An optional `[B, T, D]` f32 tensor such as `noise`.
pub fn read_like_x(
    file: &mut TensorFile,
    name: &str,
    b: usize,
    t: usize,
    d: usize,
) -> Result<Option<Vec<f32>>> {
    if !file.has(name) {
        return Ok(None);
    }
    Ok(Some(file.take_f32(name, &[Some(b), Some(t), Some(d)])?.1))
}

/// A `[B, T, M]` i32 tensor.
pub fn read_bt_m(
    file: &mut TensorFile,
    name: &str,
    b: usize,
    t: usize,
    m: usize,
) -> Result<Vec<i32>> {
    Ok(file.take_i32(name, &[Some(b), Some(t), Some(m)])?.1)
}

/// Levels as a `[B, T, M]` i32 tensor with every value in 0..=K.
pub fn read_levels(
    file: &mut TensorFile,
    name: &str,
    b: usize,
    t: usize,
    m: usize,
    k: usize,
) -> Result<Vec<u32>> {
    let v = read_bt_m(file, name, b, t, m)?;
    let mut out = Vec::with_capacity(v.len());
    for (i, &l) in v.iter().enumerate() {
        ensure!(
            l >= 0 && l as usize <= k,
            "{}: '{name}' entry {i} is {l}, outside 0..={k}",
            file.path
        );
        out.push(l as u32);
    }
    Ok(out)
}

/// Refuses tensors the command does not know, so a misspelt name is caught.
pub fn no_extra(file: &TensorFile) -> Result<()> {
    if let Some(extra) = file.remaining().first() {
        crate::bail!(
            "{}: unexpected tensor '{extra}' for this command",
            file.path
        );
    }
    Ok(())
}

/// Windows read from a dataset config, in the model's normalised units.
pub struct FromDataset {
    pub x: Vec<f32>,
    pub batch: usize,
    pub steps: usize,
    pub stamps: Vec<u64>,
    /// The episode (index in the dataset) of each window.
    pub episode: Vec<usize>,
}

/// Windows of `steps` ticks every `stride` from a dataset, point clouds
/// and frames encoded by the tokenizers given, normalised by the model's stats.
pub fn from_dataset(
    path: &Path,
    tokenizers: &[std::path::PathBuf],
    model: &Denoiser,
    steps: usize,
    stride: usize,
) -> Result<FromDataset> {
    let ds = crate::data::Dataset::load(path)?;
    let enc = crate::tokenizer::Encoders::load(tokenizers)?;
    from_loaded(&ds, &enc, model, steps, stride)
}

/// [`from_dataset`] of a dataset and tokenizers already loaded.
pub fn from_loaded(
    ds: &crate::data::Dataset,
    enc: &crate::tokenizer::Encoders,
    model: &Denoiser,
    steps: usize,
    stride: usize,
) -> Result<FromDataset> {
    crate::prepare::check_modalities(
        &model.config.modalities,
        &crate::prepare::model_modalities(ds, enc),
    )?;
    let w = ds.windows(steps, stride)?;
    let mut x = crate::prepare::features(ds, &w, enc)?;
    model.stats.normalize(&mut x);
    Ok(FromDataset {
        x,
        batch: w.batch,
        steps: w.steps,
        stamps: w.stamps,
        episode: w.episode,
    })
}

/// Tick times for outputs of `--input` files, which carry none: 10 Hz,
/// windows laid end to end.
pub fn synthetic_stamps(batch: usize, steps: usize) -> Vec<u64> {
    (0..(batch * steps) as u64)
        .map(|i| i * 100_000_000)
        .collect()
}

/// The model's modalities as the MCAP writer sees them (features, not raw
/// clouds; camera frames as images).
pub fn out_modalities(model: &Denoiser) -> Vec<crate::data::OutModality> {
    model
        .config
        .modalities
        .iter()
        .map(crate::data::OutModality::of_model)
        .collect()
}

/// Sampled rows `x [rows, D]` (raw units) as the MCAP writer takes them,
/// with every camera modality of `ds` that the image tokenizer encodes
/// decoded back to frames, so the recording's camera topic plays beside its
/// prediction. Point cloud latents stay arrays: their decoding needs the
/// cloud's frame (`relative_to`) and a point count the latent does not
/// carry.
pub fn decoded_outputs(
    ds: &crate::data::Dataset,
    enc: &crate::tokenizer::Encoders,
    model: &Denoiser,
    x: &[f32],
) -> Result<(Vec<crate::data::OutModality>, Vec<f32>)> {
    use crate::data::{OutKind, OutModality};
    let mods = &model.config.modalities;
    let d = model.config.feature_dim();
    let cameras = ds.out_modalities();
    // Tokenized: an Image topic in the dataset, the image tokenizer's latent
    // in the model (docs/spec-notes.md).
    let frame = |m: &crate::config::Modality| {
        let tok = enc
            .image
            .as_ref()
            .filter(|t| m.image.is_none() && m.dim == t.config.z)?;
        cameras.iter().find_map(|o| match o.kind {
            OutKind::Image(s) if o.name == m.name => Some((tok, s)),
            _ => None,
        })
    };
    let outs: Vec<OutModality> = mods
        .iter()
        .map(|m| match frame(m) {
            Some((t, s)) => OutModality {
                name: m.name.clone(),
                dim: t.config.frame_dim(),
                kind: OutKind::Image(s),
            },
            None => OutModality::of_model(m),
        })
        .collect();
    if mods.iter().all(|m| frame(m).is_none()) {
        return Ok((outs, x.to_vec()));
    }
    let wide: usize = outs.iter().map(|o| o.dim).sum();
    let mut y = Vec::with_capacity(x.len() / d.max(1) * wide);
    for row in x.chunks_exact(d) {
        let mut off = 0;
        for m in mods {
            let v = &row[off..off + m.dim];
            off += m.dim;
            match frame(m) {
                Some((t, _)) => y.extend(t.decode(v, 1)?),
                None => y.extend_from_slice(v),
            }
        }
    }
    Ok((outs, y))
}
