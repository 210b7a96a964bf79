//! `fdp/1` files (SPEC §8): one safetensors file with the config (the base's
//! plus the `fdp` key) in `__metadata__`, the complete base under `base.`
//! (stats included) and the residual under `residual.`. Loading is as strict
//! as `denoiser/1`: a missing or extra tensor, a wrong shape or dtype, a
//! non-finite value or a bad config is refused with a line that names it.
//!
//! `load_any` reads either format, so every command that takes a
//! `denoiser/1` file can take an `fdp/1` file.

use super::{CpuFdp, Fdp, FdpConfig, CONFIG_KEY as FDP_KEY};
use crate::backend::Engine;
use crate::bail;
use crate::checkpoint::{self, take_float, CONFIG_KEY, DENOISER_FORMAT, FORMAT_KEY};
use crate::config::Config;
use crate::cpu::{CpuDenoiser, Precision};
use crate::error::{Error, Result};
use crate::model::Denoiser;
use crate::tensors::{self, Out, TensorFile};
use std::path::Path;

pub const FDP_FORMAT: &str = "fdp/1";

pub fn load(path: &Path) -> Result<Fdp> {
    from_file(TensorFile::read(path)?)
}

pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Fdp> {
    from_file(TensorFile::parse(bytes, name)?)
}

fn from_file(mut file: TensorFile) -> Result<Fdp> {
    let path = file.path.clone();
    match file.metadata.get(FORMAT_KEY).map(String::as_str) {
        Some(FDP_FORMAT) => {}
        Some(other) => bail!("{path}: format '{other}' is not supported (expected {FDP_FORMAT})"),
        None => bail!("{path}: no '{FORMAT_KEY}' in the metadata; not a forcing checkpoint"),
    }
    let (config, fdp) = split_config(&file)?;
    let at = |e: Error| Error::Msg(format!("{path}: {e}"));
    // The fdp config is checked before any tensor is read, so a bad width
    // or name is reported as such and not as a shape mismatch.
    let r = &fdp.residual;
    let residual = Config {
        mlp_ratio: r.mlp_ratio,
        ..config.clone()
    };
    checkpoint::check_fits(&file, &residual, r.d_model, config.n_layers)?;
    let (_, _, layout) = Fdp::check(&config, &fdp).map_err(at)?;
    let base = checkpoint::take_denoiser(&mut file, config, "base.")?;
    let mut taken = Vec::with_capacity(layout.tensors.len());
    for slot in &layout.tensors {
        taken.push(take_float(&mut file, &slot.name, &slot.shape)?);
    }
    let params = checkpoint::assemble(layout.len, layout.tensors.iter().map(|s| s.range()), taken);
    if let Some(extra) = file.remaining().first() {
        bail!("{path}: unexpected tensor '{extra}' for this config");
    }
    Fdp::from_parts(base, fdp, params)
}

/// The base config and the `fdp` key of a file's `forcing.config`.
pub(crate) fn split_config(file: &TensorFile) -> Result<(Config, FdpConfig)> {
    let path = &file.path;
    let Some(cfg_text) = file.metadata.get(CONFIG_KEY) else {
        bail!("{path}: no '{CONFIG_KEY}' in the metadata");
    };
    let mut config = Config::from_json(cfg_text).map_err(|e| Error::Msg(format!("{path}: {e}")))?;
    let Some(fdp_value) = config.extra.remove(FDP_KEY) else {
        bail!("{path}: bad config: no '{FDP_KEY}' key (an {FDP_FORMAT} config needs one)");
    };
    match serde_json::from_value(fdp_value) {
        Ok(fdp) => Ok((config, fdp)),
        Err(e) => bail!("{path}: bad config: '{FDP_KEY}': {e}"),
    }
}

pub fn to_bytes(model: &Fdp) -> Result<Vec<u8>> {
    let mut list = checkpoint::tensors_of(&model.base, "base.");
    list.extend(model.layout.tensors.iter().map(|s| {
        (
            s.name.clone(),
            s.shape.clone(),
            Out::F32(&model.params[s.range()]),
        )
    }));
    tensors::to_bytes(
        &list,
        Some(checkpoint::metadata(FDP_FORMAT, &model.config())),
    )
}

/// Saves atomically (temporary file, then rename).
pub fn save(model: &Fdp, path: &Path) -> Result<()> {
    tensors::write_atomic(path, &to_bytes(model)?)
}

/// A model of either format. One is loaded per command, so the size
/// difference of the variants costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum AnyModel {
    Denoiser(Denoiser),
    Fdp(Fdp),
}

/// Loads a `denoiser/1` or an `fdp/1` file, by its `forcing.format`.
pub fn load_any(path: &Path) -> Result<AnyModel> {
    any_from_file(TensorFile::read(path)?)
}

pub fn any_from_bytes(bytes: &[u8], name: &str) -> Result<AnyModel> {
    any_from_file(TensorFile::parse(bytes, name)?)
}

fn any_from_file(file: TensorFile) -> Result<AnyModel> {
    match file.metadata.get(FORMAT_KEY).map(String::as_str) {
        Some(FDP_FORMAT) => Ok(AnyModel::Fdp(from_file(file)?)),
        Some(DENOISER_FORMAT) | None => Ok(AnyModel::Denoiser(checkpoint::from_file(file)?)),
        Some(other) => bail!(
            "{}: format '{other}' is not supported (expected {DENOISER_FORMAT} or {FDP_FORMAT})",
            file.path
        ),
    }
}

impl AnyModel {
    /// The denoiser whose config, statistics and schedule describe the
    /// model's inputs and outputs: the model itself, or an FDP's base (same
    /// modalities, levels and prediction type as the composed model).
    pub fn denoiser(&self) -> &Denoiser {
        match self {
            AnyModel::Denoiser(d) => d,
            AnyModel::Fdp(f) => &f.base,
        }
    }

    pub fn format(&self) -> &'static str {
        match self {
            AnyModel::Denoiser(_) => DENOISER_FORMAT,
            AnyModel::Fdp(_) => FDP_FORMAT,
        }
    }

    /// The model on the CPU, its linear weights held in `precision`.
    pub fn into_cpu(self, precision: Precision) -> Result<Box<dyn Engine>> {
        Ok(match self {
            AnyModel::Denoiser(d) => Box::new(CpuDenoiser::with_precision(d, precision)?),
            AnyModel::Fdp(f) => Box::new(CpuFdp::with_precision(f, precision)?),
        })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        match self {
            AnyModel::Denoiser(d) => checkpoint::save(d, path),
            AnyModel::Fdp(f) => save(f, path),
        }
    }
}
