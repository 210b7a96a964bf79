//! `pointnet-ae/1` files (SPEC §6): one safetensors file with the config as
//! JSON in `__metadata__` (`forcing.format`, `forcing.config`) and every
//! tensor by name: `encoder.mlp.{j}.weight/bias`, `encoder.head.{j}.*`,
//! `decoder.layers.{j}.{lin,gate,hyper}.weight`, `lin`/`gate` biases and
//! `affine.{scale,shift}` (`[3]`). Loading is strict, as for `denoiser/1`: a
//! missing or extra tensor, a wrong shape or dtype (F32 only), a non-finite
//! value, a non-positive affine scale or a bad config is refused with a line
//! that names it. Saving is atomic (temporary file, then rename).

use super::{Affine, TokLayout, Tokenizer, TokenizerConfig};
use crate::bail;
use crate::checkpoint::{CONFIG_KEY, FORMAT_KEY};
use crate::error::{Error, Result};
use crate::model::TensorSlot;
use crate::tensors::{self, Out, TensorFile};
use std::collections::HashMap;
use std::path::Path;

pub const TOKENIZER_FORMAT: &str = "pointnet-ae/1";
pub const AFFINE_SCALE: &str = "affine.scale";
pub const AFFINE_SHIFT: &str = "affine.shift";

impl Tokenizer {
    pub fn load(path: &Path) -> Result<Tokenizer> {
        from_file(TensorFile::read(path)?)
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Tokenizer> {
        from_file(TensorFile::parse(bytes, name)?)
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = layout_tensors(&self.layout.tensors, &self.params);
        out.push((
            AFFINE_SCALE.to_string(),
            vec![3],
            Out::F32(&self.affine.scale),
        ));
        out.push((
            AFFINE_SHIFT.to_string(),
            vec![3],
            Out::F32(&self.affine.shift),
        ));
        tensors::to_bytes(
            &out,
            Some(metadata(TOKENIZER_FORMAT, self.config.to_json())),
        )
    }

    /// Saves atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        tensors::write_atomic(path, &self.to_bytes()?)
    }
}

/// Every tensor of a layout, by name, for writing.
pub(super) fn layout_tensors<'a>(
    slots: &'a [TensorSlot],
    params: &'a [f32],
) -> Vec<(String, Vec<usize>, Out<'a>)> {
    slots
        .iter()
        .map(|s| {
            (
                s.name.clone(),
                s.shape.clone(),
                Out::F32(&params[s.range()]),
            )
        })
        .collect()
}

/// A tokenizer file's `__metadata__`.
pub(super) fn metadata(format: &str, config: String) -> HashMap<String, String> {
    HashMap::from([
        (FORMAT_KEY.to_string(), format.to_string()),
        (CONFIG_KEY.to_string(), config),
    ])
}

/// The config text of a file whose format must be `format`.
pub(super) fn config_text(file: &TensorFile, format: &str) -> Result<String> {
    let path = &file.path;
    match file.metadata.get(FORMAT_KEY).map(String::as_str) {
        Some(f) if f == format => {}
        Some(other) => bail!("{path}: format '{other}' is not supported (expected {format})"),
        None => bail!("{path}: no '{FORMAT_KEY}' in the metadata; not a forcing tokenizer"),
    }
    match file.metadata.get(CONFIG_KEY) {
        Some(text) => Ok(text.clone()),
        None => bail!("{path}: no '{CONFIG_KEY}' in the metadata"),
    }
}

/// Takes every tensor of a layout of `len` values out of `file`. The
/// config's widths are declared sizes: the parameters are allocated only
/// once every tensor was found with its shape, so they are the size of
/// tensors the file really holds.
pub(super) fn take_layout(
    file: &mut TensorFile,
    slots: &[TensorSlot],
    len: usize,
) -> Result<Vec<f32>> {
    let mut taken = Vec::with_capacity(slots.len());
    for slot in slots {
        let shape: Vec<Option<usize>> = slot.shape.iter().map(|&d| Some(d)).collect();
        taken.push(file.take_f32(&slot.name, &shape)?.1);
    }
    Ok(crate::checkpoint::assemble(
        len,
        slots.iter().map(|s| s.range()),
        taken,
    ))
}

pub(crate) fn from_file(mut file: TensorFile) -> Result<Tokenizer> {
    let path = file.path.clone();
    let cfg_text = config_text(&file, TOKENIZER_FORMAT)?;
    let config =
        TokenizerConfig::from_json(&cfg_text).map_err(|e| Error::Msg(format!("{path}: {e}")))?;
    let layout = TokLayout::new(&config);
    let params = take_layout(&mut file, &layout.tensors, layout.len)?;
    let (_, scale) = file.take_f32(AFFINE_SCALE, &[Some(3)])?;
    if let Some(i) = scale.iter().position(|&s| s <= 0.0) {
        bail!("{path}: tensor '{AFFINE_SCALE}' has a non-positive value at index {i}");
    }
    let (_, shift) = file.take_f32(AFFINE_SHIFT, &[Some(3)])?;
    if let Some(extra) = file.remaining().first() {
        bail!("{path}: unexpected tensor '{extra}' for this config");
    }
    let affine = Affine {
        scale: [scale[0], scale[1], scale[2]],
        shift: [shift[0], shift[1], shift[2]],
    };
    Tokenizer::from_parts(config, params, affine)
}
