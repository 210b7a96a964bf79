//! The image tokenizer's config: the frame it reads (channels, height,
//! width, from the dataset's image modality), the patch side and the widths
//! of the two networks. It travels as JSON in a `patch-ae/1` file's
//! `forcing.config`; the widths have defaults (docs/tokenizer.md, "Image
//! tokenizer"), and an unknown key is refused by name.

use crate::error::Result;
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageTokenizerConfig {
    /// Planes per frame: 3 (RGB) or 1 (grey or depth).
    #[serde(default)]
    pub channels: usize,
    #[serde(default)]
    pub height: usize,
    #[serde(default)]
    pub width: usize,
    /// Side of the square patches, which tile the frame exactly.
    #[serde(default = "default_patch")]
    pub patch: usize,
    /// Features per patch after the shared patch embedding.
    #[serde(default = "default_embed")]
    pub embed: usize,
    /// Width of the layer between the patch grid and the latent, both ways.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Latent size.
    #[serde(default = "default_z")]
    pub z: usize,
}

fn default_patch() -> usize {
    4
}

fn default_embed() -> usize {
    32
}

fn default_hidden() -> usize {
    256
}

fn default_z() -> usize {
    32
}

/// Sizes above these are refused: they are typos, and the buffers they ask
/// for would not fit in memory.
const MAX_SIDE: usize = 4096;
const MAX_WIDTH: usize = 1 << 16;
const MAX_PARAMS: usize = 1 << 28;

impl ImageTokenizerConfig {
    /// The default widths for frames of `channels × height × width`.
    pub fn for_frame(channels: usize, height: usize, width: usize) -> ImageTokenizerConfig {
        ImageTokenizerConfig {
            channels,
            height,
            width,
            patch: default_patch(),
            embed: default_embed(),
            hidden: default_hidden(),
            z: default_z(),
        }
    }

    /// Parses and validates a config from JSON text.
    pub fn from_json(text: &str) -> Result<ImageTokenizerConfig> {
        let cfg = Self::parse(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses widths from JSON text for frames of the given size: the frame
    /// keys may be left out (the dataset gives them) but must agree if set.
    pub fn from_json_for(
        text: &str,
        channels: usize,
        height: usize,
        width: usize,
    ) -> Result<ImageTokenizerConfig> {
        let mut cfg = Self::parse(text)?;
        for (key, set, want) in [
            ("channels", &mut cfg.channels, channels),
            ("height", &mut cfg.height, height),
            ("width", &mut cfg.width, width),
        ] {
            ensure!(
                *set == 0 || *set == want,
                "bad image tokenizer config: {key} = {set} but the frames have {want}"
            );
            *set = want;
        }
        cfg.validate()?;
        Ok(cfg)
    }

    fn parse(text: &str) -> Result<ImageTokenizerConfig> {
        match serde_json::from_str(text) {
            Ok(c) => Ok(c),
            Err(e) => bail!("bad image tokenizer config: {e}"),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.channels == 1 || self.channels == 3,
            "bad image tokenizer config: channels = {} is not 1 or 3",
            self.channels
        );
        for (key, v) in [("height", self.height), ("width", self.width)] {
            ensure!(
                (1..=MAX_SIDE).contains(&v),
                "bad image tokenizer config: {key} = {v} is not in 1..={MAX_SIDE}"
            );
        }
        for (key, v) in [
            ("patch", self.patch),
            ("embed", self.embed),
            ("hidden", self.hidden),
            ("z", self.z),
        ] {
            ensure!(
                (1..=MAX_WIDTH).contains(&v),
                "bad image tokenizer config: {key} = {v} is not in 1..={MAX_WIDTH}"
            );
        }
        ensure!(
            self.height.is_multiple_of(self.patch) && self.width.is_multiple_of(self.patch),
            "bad image tokenizer config: patches of {p} × {p} do not tile a {h} × {w} frame",
            p = self.patch,
            h = self.height,
            w = self.width
        );
        let grid = self.patches().checked_mul(self.embed);
        let big = grid
            .and_then(|g| g.checked_mul(self.hidden))
            .and_then(|g| g.checked_mul(2));
        ensure!(
            big.is_some_and(|n| n <= MAX_PARAMS),
            "bad image tokenizer config: {} patches of {} features into {} is too large",
            self.patches(),
            self.embed,
            self.hidden
        );
        Ok(())
    }

    /// Values per frame, `C · H · W`.
    pub fn frame_dim(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Patches per frame, `(H / p) · (W / p)`.
    pub fn patches(&self) -> usize {
        (self.height / self.patch) * (self.width / self.patch)
    }

    /// Values per patch, `C · p · p`.
    pub fn patch_dim(&self) -> usize {
        self.channels * self.patch * self.patch
    }
}
