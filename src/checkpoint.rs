//! `denoiser/1` checkpoints (SPEC §6): one safetensors file holding the config
//! as JSON in `__metadata__` and every tensor by name. Loading is strict: a
//! missing or extra tensor, a wrong shape or dtype, a non-finite value or a
//! bad config is refused with a line that names it.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::{Denoiser, Layout, Stats};
use crate::tensors::{self, Data, Out, TensorFile};
use crate::{bail, ensure};
use safetensors::tensor::Dtype;
use std::collections::HashMap;
use std::path::Path;

pub const FORMAT_KEY: &str = "forcing.format";
pub const CONFIG_KEY: &str = "forcing.config";
pub const DENOISER_FORMAT: &str = "denoiser/1";

pub fn load(path: &Path) -> Result<Denoiser> {
    let file = TensorFile::read(path)?;
    from_file(file)
}

pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Denoiser> {
    from_file(TensorFile::parse(bytes, name)?)
}

/// A `denoiser/1` model from a parsed file, which must hold nothing else.
pub(crate) fn from_file(mut file: TensorFile) -> Result<Denoiser> {
    let path = file.path.clone();
    let format = file.metadata.get(FORMAT_KEY).cloned();
    match format.as_deref() {
        Some(DENOISER_FORMAT) => {}
        Some(other) => {
            bail!("{path}: format '{other}' is not supported (expected {DENOISER_FORMAT})")
        }
        None => bail!("{path}: no '{FORMAT_KEY}' in the metadata; not a forcing checkpoint"),
    }
    let Some(cfg_text) = file.metadata.get(CONFIG_KEY).cloned() else {
        bail!("{path}: no '{CONFIG_KEY}' in the metadata");
    };
    let config = Config::from_json(&cfg_text).map_err(|e| Error::Msg(format!("{path}: {e}")))?;
    ensure!(
        !config.extra.contains_key(crate::config::FDP_KEY),
        "{path}: bad config: an '{}' block belongs in an fdp/1 file, not {DENOISER_FORMAT}",
        crate::config::FDP_KEY
    );
    let model = take_denoiser(&mut file, config, "")?;
    if let Some(extra) = file.remaining().first() {
        bail!("{path}: unexpected tensor '{extra}' for this config");
    }
    Ok(model)
}

/// A flat parameter vector of `len` from the tensors in `parts`, each at its
/// range.
pub(crate) fn assemble(
    len: usize,
    ranges: impl Iterator<Item = std::ops::Range<usize>>,
    parts: Vec<Vec<f32>>,
) -> Vec<f32> {
    let mut params = vec![0.0f32; len];
    for (r, v) in ranges.zip(parts) {
        params[r].copy_from_slice(&v);
    }
    params
}

/// The most noise levels a model file may declare (SPEC's K is 1000).
pub use crate::config::MAX_LEVELS;

/// Refuses a config whose sizes cannot match the tensors left in `file`,
/// before any layout is built for it (a corrupt width or layer count of 2^32
/// would ask for terabytes): every layer and modality has tensors of its
/// own, and `d_model²`, the MLP's `hidden · d_model`, the position table
/// `max_len · d_model`, `level_embed_dim · d_model` and the feature count are
/// each at most the number of values the file holds. `d_model` and `layers`
/// are passed apart so that an FDP residual is checked the same way.
pub(crate) fn check_fits(
    file: &TensorFile,
    config: &Config,
    d_model: usize,
    layers: usize,
) -> Result<()> {
    let (values, tensors) = (file.values() as f64, file.tensors.len());
    let d = d_model as f64;
    let hidden = config.mlp_ratio * d;
    let dims: f64 = config.modalities.iter().map(|m| m.dim as f64).sum();
    let sizes = [
        ("d_model²", d * d),
        ("the MLP's hidden · d_model", hidden * d),
        ("max_len · d_model", config.max_len as f64 * d),
        (
            "level_embed_dim · d_model",
            config.level_embed_dim as f64 * d,
        ),
        ("the feature count", dims),
    ];
    for (what, n) in sizes {
        if n > values {
            bail!(
                "{}: the config's {what} ({n}) exceeds the {values} values the file holds",
                file.path
            );
        }
    }
    ensure!(
        layers <= tensors && config.modalities.len() <= tensors,
        "{}: the config's {layers} layers and {} modalities need more tensors than the file's {tensors}",
        file.path,
        config.modalities.len()
    );
    Ok(())
}

/// Takes the tensors of a denoiser with `config` out of `file`, every name
/// under `prefix` ("" for `denoiser/1`, "base." inside `fdp/1`), stats
/// included. Tensors it does not name stay in `file` for the caller.
pub(crate) fn take_denoiser(
    file: &mut TensorFile,
    config: Config,
    prefix: &str,
) -> Result<Denoiser> {
    let path = file.path.clone();
    check_fits(file, &config, config.d_model, config.n_layers)?;
    let layout = Layout::denoiser(&config);
    let mut taken = Vec::with_capacity(layout.tensors.len());
    for slot in &layout.tensors {
        taken.push(take_float(
            file,
            &format!("{prefix}{}", slot.name),
            &slot.shape,
        )?);
    }
    // Allocated once every tensor was found: its size is then that of
    // tensors the file really holds, not one a corrupt config declares.
    let params = assemble(layout.len, layout.tensors.iter().map(|s| s.range()), taken);
    let mut stats = Stats {
        mean: Vec::new(),
        std: Vec::new(),
    };
    for m in &config.modalities {
        let mean = take_float(file, &format!("{prefix}stats.{}.mean", m.name), &[m.dim])?;
        let std_name = format!("{prefix}stats.{}.std", m.name);
        let std = take_float(file, &std_name, &[m.dim])?;
        if let Some(i) = std.iter().position(|&s| s <= 0.0) {
            bail!("{path}: tensor '{std_name}' has a non-positive value at index {i}");
        }
        stats.mean.extend(mean);
        stats.std.extend(std);
    }
    Denoiser::from_parts(config, params, stats)
}

/// A float tensor of an exact shape; F32, F16 and BF16 are accepted.
pub(crate) fn take_float(file: &mut TensorFile, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let path = file.path.clone();
    let Some(t) = file.tensors.remove(name) else {
        bail!("{path}: missing tensor '{name}'");
    };
    ensure!(
        matches!(t.stored, Dtype::F32 | Dtype::F16 | Dtype::BF16),
        "{path}: tensor '{name}' has dtype {:?}, expected F32 (or F16/BF16)",
        t.stored
    );
    ensure!(
        t.shape == shape,
        "{path}: tensor '{name}' has shape {:?}, expected {shape:?}",
        t.shape
    );
    let Data::F32(v) = t.data else {
        unreachable!("float dtypes decode to f32")
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!("{path}: tensor '{name}' has a non-finite value at index {i}");
    }
    Ok(v)
}

/// How a checkpoint stores its weights. The normalisation statistics stay
/// F32 whatever the weights use: a position's mean in f16 would be off by
/// a quarter millimetre.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    F32,
    F16,
    BF16,
}

impl Precision {
    pub fn parse(s: &str) -> Result<Precision> {
        Ok(match s {
            "f32" => Precision::F32,
            "f16" => Precision::F16,
            "bf16" => Precision::BF16,
            _ => bail!("--dtype is f32, f16 or bf16, got '{s}'"),
        })
    }

    fn out(self, v: &[f32]) -> Out<'_> {
        match self {
            Precision::F32 => Out::F32(v),
            Precision::F16 => Out::F16(v),
            Precision::BF16 => Out::BF16(v),
        }
    }
}

/// The tensors of a model under `prefix`, stats included, in file order.
pub fn tensors_of<'a>(model: &'a Denoiser, prefix: &str) -> Vec<(String, Vec<usize>, Out<'a>)> {
    tensors_as(model, prefix, Precision::F32)
}

/// As `tensors_of`, the weights stored in `precision`.
fn tensors_as<'a>(
    model: &'a Denoiser,
    prefix: &str,
    precision: Precision,
) -> Vec<(String, Vec<usize>, Out<'a>)> {
    let mut out: Vec<(String, Vec<usize>, Out<'a>)> = model
        .layout
        .tensors
        .iter()
        .map(|s| {
            (
                format!("{prefix}{}", s.name),
                s.shape.clone(),
                precision.out(model.tensor(s)),
            )
        })
        .collect();
    for (m, span) in model.config.modalities.iter().zip(model.config.spans()) {
        let dim = vec![m.dim];
        out.push((
            format!("{prefix}stats.{}.mean", m.name),
            dim.clone(),
            Out::F32(&model.stats.mean[span.clone()]),
        ));
        out.push((
            format!("{prefix}stats.{}.std", m.name),
            dim,
            Out::F32(&model.stats.std[span]),
        ));
    }
    out
}

pub fn metadata(format: &str, config: &Config) -> HashMap<String, String> {
    HashMap::from([
        (FORMAT_KEY.to_string(), format.to_string()),
        (CONFIG_KEY.to_string(), config.to_json()),
    ])
}

pub fn to_bytes(model: &Denoiser) -> Result<Vec<u8>> {
    to_bytes_as(model, Precision::F32)
}

fn to_bytes_as(model: &Denoiser, precision: Precision) -> Result<Vec<u8>> {
    tensors::to_bytes(
        &tensors_as(model, "", precision),
        Some(metadata(DENOISER_FORMAT, &model.config)),
    )
}

/// Saves atomically with the weights in `precision` (`load` widens F16 and
/// BF16 back to f32). A weight beyond f16's range is refused rather than
/// written as an infinity that `load` would reject.
pub fn save_as(model: &Denoiser, path: &Path, precision: Precision) -> Result<()> {
    if precision == Precision::F16 {
        let max = f32::from(half::f16::MAX);
        if let Some(i) = model.params.iter().position(|w| w.abs() > max) {
            bail!(
                "weight {i} is {}, beyond f16's range (±{max}); use bf16",
                model.params[i]
            );
        }
    }
    tensors::write_atomic(path, &to_bytes_as(model, precision)?)
}

/// Saves atomically (temporary file, then rename).
pub fn save(model: &Denoiser, path: &Path) -> Result<()> {
    save_as(model, path, Precision::F32)
}
