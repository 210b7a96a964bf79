//! `patch-ae/1` files: one safetensors file with the config as JSON in
//! `__metadata__` (`forcing.format`, `forcing.config`) and every tensor by
//! name: `encoder.{patch,fc,z}.weight/bias`,
//! `decoder.{fc,grid,patch}.weight/bias` and `norm.{mean,std}` (`[C]`).
//! Loading is strict, as for `pointnet-ae/1`: a missing or extra tensor, a
//! wrong shape or dtype, a non-finite value, a non-positive std or a bad
//! config is refused with a line that names it. Saving is atomic.

use super::{ChannelNorm, ImageLayout, ImageTokenizer, ImageTokenizerConfig};
use crate::bail;
use crate::checkpoint::{CONFIG_KEY, FORMAT_KEY};
use crate::error::{Error, Result};
use crate::tensors::{self, Out, TensorFile};
use std::collections::HashMap;
use std::path::Path;

pub const IMAGE_TOKENIZER_FORMAT: &str = "patch-ae/1";
pub const NORM_MEAN: &str = "norm.mean";
pub const NORM_STD: &str = "norm.std";

impl ImageTokenizer {
    pub fn load(path: &Path) -> Result<ImageTokenizer> {
        from_file(TensorFile::read(path)?)
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<ImageTokenizer> {
        from_file(TensorFile::parse(bytes, name)?)
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let c = self.config.channels;
        let mut out: Vec<(String, Vec<usize>, Out<'_>)> = self
            .layout
            .tensors
            .iter()
            .map(|s| {
                (
                    s.name.clone(),
                    s.shape.clone(),
                    Out::F32(&self.params[s.range()]),
                )
            })
            .collect();
        out.push((NORM_MEAN.into(), vec![c], Out::F32(&self.norm.mean)));
        out.push((NORM_STD.into(), vec![c], Out::F32(&self.norm.std)));
        let meta = HashMap::from([
            (FORMAT_KEY.to_string(), IMAGE_TOKENIZER_FORMAT.to_string()),
            (CONFIG_KEY.to_string(), self.config.to_json()),
        ]);
        tensors::to_bytes(&out, Some(meta))
    }

    /// Saves atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        tensors::write_atomic(path, &self.to_bytes()?)
    }
}

pub(crate) fn from_file(mut file: TensorFile) -> Result<ImageTokenizer> {
    let path = file.path.clone();
    match file.metadata.get(FORMAT_KEY).map(String::as_str) {
        Some(IMAGE_TOKENIZER_FORMAT) => {}
        Some(other) => {
            bail!("{path}: format '{other}' is not supported (expected {IMAGE_TOKENIZER_FORMAT})")
        }
        None => bail!("{path}: no '{FORMAT_KEY}' in the metadata; not a forcing tokenizer"),
    }
    let Some(cfg_text) = file.metadata.get(CONFIG_KEY) else {
        bail!("{path}: no '{CONFIG_KEY}' in the metadata");
    };
    let config = ImageTokenizerConfig::from_json(cfg_text)
        .map_err(|e| Error::Msg(format!("{path}: {e}")))?;
    let layout = ImageLayout::new(&config);
    // Declared sizes: the parameters are allocated only once every tensor
    // was found with its shape.
    let mut taken = Vec::with_capacity(layout.tensors.len());
    for slot in &layout.tensors {
        let shape: Vec<Option<usize>> = slot.shape.iter().map(|&d| Some(d)).collect();
        taken.push(file.take_f32(&slot.name, &shape)?.1);
    }
    let params =
        crate::checkpoint::assemble(layout.len, layout.tensors.iter().map(|s| s.range()), taken);
    let c = Some(config.channels);
    let (_, mean) = file.take_f32(NORM_MEAN, &[c])?;
    let (_, std) = file.take_f32(NORM_STD, &[c])?;
    if let Some(i) = std.iter().position(|&s| s <= 0.0) {
        bail!("{path}: tensor '{NORM_STD}' has a non-positive value at index {i}");
    }
    if let Some(extra) = file.remaining().first() {
        bail!("{path}: unexpected tensor '{extra}' for this config");
    }
    ImageTokenizer::from_parts(config, params, ChannelNorm { mean, std })
        .map_err(|e| Error::Msg(format!("{path}: {e}")))
}
