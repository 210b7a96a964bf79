//! `patch-ae/1` files: one safetensors file with the config as JSON in
//! `__metadata__` (`forcing.format`, `forcing.config`) and every tensor by
//! name: `encoder.{patch,fc,z}.weight/bias`,
//! `decoder.{fc,grid,patch}.weight/bias` and `norm.{mean,std}` (`[C]`).
//! Loading is strict, as for `pointnet-ae/1`: a missing or extra tensor, a
//! wrong shape or dtype, a non-finite value, a non-positive std or a bad
//! config is refused with a line that names it. Saving is atomic.

use super::{ChannelNorm, ImageLayout, ImageTokenizer, ImageTokenizerConfig};
use crate::bail;
use crate::error::{Error, Result};
use crate::tensors::{self, Out, TensorFile};
use crate::tokenizer::format::{config_text, layout_tensors, metadata, take_layout};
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
        let mut out = layout_tensors(&self.layout.tensors, &self.params);
        out.push((NORM_MEAN.into(), vec![c], Out::F32(&self.norm.mean)));
        out.push((NORM_STD.into(), vec![c], Out::F32(&self.norm.std)));
        let meta = metadata(IMAGE_TOKENIZER_FORMAT, self.config.to_json());
        tensors::to_bytes(&out, Some(meta))
    }

    /// Saves atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        tensors::write_atomic(path, &self.to_bytes()?)
    }
}

pub(crate) fn from_file(mut file: TensorFile) -> Result<ImageTokenizer> {
    let path = file.path.clone();
    let cfg_text = config_text(&file, IMAGE_TOKENIZER_FORMAT)?;
    let config = ImageTokenizerConfig::from_json(&cfg_text)
        .map_err(|e| Error::Msg(format!("{path}: {e}")))?;
    let layout = ImageLayout::new(&config);
    let params = take_layout(&mut file, &layout.tensors, layout.len)?;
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
