//! The frozen encoders a model reads observations through: the point cloud
//! tokenizer for point cloud modalities, the image tokenizer for camera
//! modalities. Each tokenizer file says which it is (`forcing.format`), so
//! the command line takes them in any order (`--tokenizer` repeated).

use super::format::TOKENIZER_FORMAT;
use super::image::format::IMAGE_TOKENIZER_FORMAT;
use super::{ImageTokenizer, Tokenizer};
use crate::bail;
use crate::checkpoint::FORMAT_KEY;
use crate::error::Result;
use crate::tensors::TensorFile;
use std::path::Path;

#[derive(Clone, Debug, Default)]
pub struct Encoders {
    pub cloud: Option<Tokenizer>,
    pub image: Option<ImageTokenizer>,
}

impl Encoders {
    /// No encoder: every modality is fed as it is read.
    pub fn none() -> Encoders {
        Encoders::default()
    }

    /// Loads tokenizer files, at most one of each kind.
    pub fn load<P: AsRef<Path>>(paths: &[P]) -> Result<Encoders> {
        let mut out = Encoders::none();
        for p in paths {
            let file = TensorFile::read(p.as_ref())?;
            let path = file.path.clone();
            match file.metadata.get(FORMAT_KEY).map(String::as_str) {
                Some(IMAGE_TOKENIZER_FORMAT) => {
                    if out.image.is_some() {
                        bail!("{path}: a second image tokenizer; give one per kind");
                    }
                    out.image = Some(super::image::format::from_file(file)?);
                }
                Some(TOKENIZER_FORMAT) => {
                    if out.cloud.is_some() {
                        bail!("{path}: a second point cloud tokenizer; give one per kind");
                    }
                    out.cloud = Some(super::format::from_file(file)?);
                }
                Some(other) => bail!(
                    "{path}: format '{other}' is not a tokenizer (expected {TOKENIZER_FORMAT} or {IMAGE_TOKENIZER_FORMAT})"
                ),
                None => bail!("{path}: no '{FORMAT_KEY}' in the metadata; not a forcing tokenizer"),
            }
        }
        Ok(out)
    }
}

impl From<Tokenizer> for Encoders {
    fn from(t: Tokenizer) -> Encoders {
        Encoders {
            cloud: Some(t),
            image: None,
        }
    }
}

impl From<Option<Tokenizer>> for Encoders {
    fn from(t: Option<Tokenizer>) -> Encoders {
        Encoders {
            cloud: t,
            image: None,
        }
    }
}
