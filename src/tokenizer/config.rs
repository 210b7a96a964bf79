//! The tokenizer config (SPEC §5, §6): the encoder and decoder widths, the
//! latent size and the number of points per cloud. It travels as JSON in a
//! `pointnet-ae/1` file's `forcing.config`; every key has a default (Luo & Hu
//! 2021's autoencoder), and an unknown key is refused by name.

use crate::error::Result;
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenizerConfig {
    /// Per-point MLP widths `w_1 … w_n` after the 3 input coordinates.
    #[serde(default = "default_encoder_mlp")]
    pub encoder_mlp: Vec<usize>,
    /// Hidden widths of the head MLP between `w_n` and `z` (may be empty: one
    /// linear `w_n → z`).
    #[serde(default = "default_encoder_head")]
    pub encoder_head: Vec<usize>,
    /// Latent size.
    #[serde(default = "default_z")]
    pub z: usize,
    /// Points per cloud the tokenizer is trained on and decodes by default.
    #[serde(default = "default_points")]
    pub points: usize,
    /// Hidden widths of the decoder between the 3 input and 3 output
    /// coordinates; SPEC §5 fixes `128, 256, 512, 256, 128`, and smaller
    /// widths exist for tests and quick experiments.
    #[serde(default = "default_decoder")]
    pub decoder: Vec<usize>,
}

fn default_encoder_mlp() -> Vec<usize> {
    vec![128, 128, 256, 512]
}

fn default_encoder_head() -> Vec<usize> {
    vec![256, 128]
}

fn default_z() -> usize {
    256
}

fn default_points() -> usize {
    2048
}

fn default_decoder() -> Vec<usize> {
    vec![128, 256, 512, 256, 128]
}

impl Default for TokenizerConfig {
    fn default() -> Self {
        TokenizerConfig {
            encoder_mlp: default_encoder_mlp(),
            encoder_head: default_encoder_head(),
            z: default_z(),
            points: default_points(),
            decoder: default_decoder(),
        }
    }
}

/// Widths above this are refused: they are typos, and the buffers they ask
/// for would not fit in memory.
const MAX_WIDTH: usize = 1 << 16;

impl TokenizerConfig {
    /// Parses and validates a config from JSON text.
    pub fn from_json(text: &str) -> Result<TokenizerConfig> {
        let cfg: TokenizerConfig = match serde_json::from_str(text) {
            Ok(c) => c,
            Err(e) => bail!("bad tokenizer config: {e}"),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.encoder_mlp.is_empty(),
            "bad tokenizer config: encoder_mlp needs at least one width"
        );
        for (key, widths) in [
            ("encoder_mlp", &self.encoder_mlp),
            ("encoder_head", &self.encoder_head),
            ("decoder", &self.decoder),
        ] {
            if let Some(i) = widths.iter().position(|&w| w == 0 || w > MAX_WIDTH) {
                bail!(
                    "bad tokenizer config: {key}[{i}] = {} is not in 1..={MAX_WIDTH}",
                    widths[i]
                );
            }
        }
        ensure!(
            self.z > 0 && self.z <= MAX_WIDTH,
            "bad tokenizer config: z = {} is not in 1..={MAX_WIDTH}",
            self.z
        );
        ensure!(
            self.points > 0,
            "bad tokenizer config: points must be positive"
        );
        Ok(())
    }

    /// Width of the decoder's context `[beta, sin beta, cos beta, z]`.
    pub fn ctx_dim(&self) -> usize {
        3 + self.z
    }
}
