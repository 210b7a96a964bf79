//! The metadata of a training state, the one file format every resumable
//! trainer saves (`train-state/1`, `fdp-train-state/1`; SPEC §6): the
//! format, the model config, the run config, the step, the RNG and the
//! shape of the data, beside the tensors of the model and the optimiser.

use super::TrainConfig;
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::tensors::TensorFile;
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

const KEY_FORMAT: &str = "forcing.format";
const KEY_CONFIG: &str = "forcing.config";
const KEY_TRAIN: &str = "forcing.train";
const KEY_STEP: &str = "forcing.step";
const KEY_RNG: &str = "forcing.rng";
const KEY_DATA: &str = "forcing.data_shape";

#[derive(Serialize, Deserialize)]
struct RngState {
    s: [u64; 4],
    /// The cached Box–Muller normal as f64 bits, so it survives JSON exactly.
    spare: Option<u64>,
}

impl RngState {
    fn of(rng: &Rng) -> RngState {
        let (s, spare) = rng.state();
        RngState {
            s,
            spare: spare.map(f64::to_bits),
        }
    }

    fn rng(&self) -> Rng {
        Rng::from_state(self.s, self.spare.map(f64::from_bits))
    }
}

/// The metadata of a training state in `format` of a model with the config
/// `config` (JSON): with it, what the run needs to go on bit for bit (its
/// config, step, RNG and the shape of its windows).
pub(crate) fn state_meta(
    format: &str,
    config: String,
    cfg: &TrainConfig,
    step: u64,
    rng: &Rng,
    shape: [usize; 3],
) -> HashMap<String, String> {
    HashMap::from([
        (KEY_FORMAT.to_string(), format.to_string()),
        (KEY_CONFIG.to_string(), config),
        (KEY_TRAIN.to_string(), to_json(cfg)),
        (KEY_STEP.to_string(), step.to_string()),
        (KEY_RNG.to_string(), to_json(&RngState::of(rng))),
        (KEY_DATA.to_string(), to_json(&shape)),
    ])
}

/// The model config (JSON) a state from `state_meta` was saved with.
pub(crate) fn model_config(file: &TensorFile) -> Result<String> {
    meta_text(file, KEY_CONFIG)
}

/// Refuses a file that is not a training state in `format`; `what` names
/// that kind of state in the error.
pub(crate) fn check_format(file: &TensorFile, format: &str, what: &str) -> Result<()> {
    let saved = meta_text(file, KEY_FORMAT)?;
    ensure!(
        saved == format,
        "{}: format '{saved}' is not {what} ({format})",
        file.path
    );
    Ok(())
}

/// The run a state from `state_meta` goes on with (its config, step and
/// RNG), refused unless it was trained on windows of `shape`.
pub(crate) fn read_run(file: &TensorFile, shape: [usize; 3]) -> Result<(TrainConfig, u64, Rng)> {
    let p = &file.path;
    let cfg: TrainConfig = meta_json(file, KEY_TRAIN)?;
    let rng: RngState = meta_json(file, KEY_RNG)?;
    let saved: [usize; 3] = meta_json(file, KEY_DATA)?;
    ensure!(
        saved == shape,
        "{p}: the run was trained on windows of shape {saved:?}, these are {shape:?}"
    );
    let step: u64 = meta_json(file, KEY_STEP)?;
    Ok((cfg, step, rng.rng()))
}

/// The run a training state of either format goes on with: its config,
/// step and the shape of the windows it was trained on (`forcing inspect`).
pub fn state_run(file: &TensorFile) -> Result<(TrainConfig, u64, [usize; 3])> {
    let shape: [usize; 3] = meta_json(file, KEY_DATA)?;
    let (cfg, step, _) = read_run(file, shape)?;
    Ok((cfg, step, shape))
}

fn to_json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("plain data serialises")
}

fn meta_text(file: &TensorFile, key: &str) -> Result<String> {
    match file.metadata.get(key) {
        Some(v) => Ok(v.clone()),
        None => bail!(
            "{}: no '{key}' in the metadata; not a training state",
            file.path
        ),
    }
}

fn meta_json<T: serde::de::DeserializeOwned>(file: &TensorFile, key: &str) -> Result<T> {
    let text = meta_text(file, key)?;
    serde_json::from_str(&text)
        .map_err(|e| Error::Msg(format!("{}: bad '{key}' in the metadata: {e}", file.path)))
}
