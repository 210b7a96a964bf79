//! `forcing.Policy`: the streaming policy runtime (`forcing::runtime`) fed
//! observations by modality name, raw units in and raw actions out.

use crate::convert::{err, f32_array, to_numpy, value_error};
use crate::model::{open, Locked};
use crate::tokenizer::Tokenizer;
use forcing::runtime::{PolicyRuntime, Reading, RuntimeOptions, OBS_CLIP};
use forcing::tokenizer::Encoders;
use numpy::PyArrayDyn;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::collections::HashMap;
use std::path::PathBuf;

/// A policy: `Policy(checkpoint, tokenizer=None, device="auto", history=1,
/// future=7, execute=2, steps=20, eta=None, min_sigma=None, seed=0,
/// clip=3.0, noisy=None)`.
///
/// `tokenizer` is a path or a `Tokenizer`, or a list of them: a point cloud
/// tokenizer (`pointnet-ae/1`) and an image tokenizer (`patch-ae/1`).
///
/// Each control step, `act(obs)` takes the observations by modality name
/// (raw units: a feature vector `[d]`, a point cloud `[P, 3]` that the
/// tokenizer encodes, relative to its pose modality where the model says
/// so, or a camera frame `[C, H, W]` in [0, 1] that the image tokenizer
/// encodes) and returns the action (raw units). A modality left out, or given
/// as None, is a missing sensor (a discard block). Plans of `future` + 1
/// actions are sampled every `execute` steps from a history of `history`
/// steps; plan i is seeded `seed + i`. `eta` and `min_sigma` default to
/// the sampler the checkpoint records (a DPPO-tuned model's), else 0.
/// `clip` bounds the normalised observations (None: off); `noisy` feeds
/// modalities as conditions at a level, e.g. `{"wrench": 300}`.
#[pyclass(module = "forcing._forcing", frozen)]
pub struct Policy {
    device: String,
    runtime: Locked<PolicyRuntime>,
}

/// The encoders of `tokenizer`: a Tokenizer object is reused, a path is
/// loaded (either kind), a list holds one of each kind.
fn encoders(py: Python<'_>, tokenizer: Option<&Bound<'_, PyAny>>) -> PyResult<Encoders> {
    let Some(t) = tokenizer else {
        return Ok(Encoders::none());
    };
    let items: Vec<Bound<'_, PyAny>> =
        if t.is_instance_of::<PyList>() || t.is_instance_of::<PyTuple>() {
            t.try_iter()?.collect::<PyResult<_>>()?
        } else {
            vec![t.clone()]
        };
    let mut objects = Vec::new();
    let mut paths = Vec::new();
    for item in &items {
        match item.cast::<Tokenizer>() {
            Ok(t) => objects.push(t.get().inner.clone()),
            Err(_) => paths.push(item.extract::<PathBuf>().map_err(|_| {
                value_error("tokenizer takes a path or a forcing.Tokenizer, or a list of them")
            })?),
        }
    }
    let mut enc = py.detach(|| Encoders::load(&paths)).map_err(err)?;
    for t in objects {
        if enc.cloud.is_some() {
            return Err(value_error(
                "tokenizer: two point cloud tokenizers; give one per kind",
            ));
        }
        enc.cloud = Some(t);
    }
    Ok(enc)
}

/// One observation value: a feature vector `[d]`, points `[P, 3]` or a
/// frame `[C, H, W]`.
fn reading(name: &str, v: &Bound<'_, PyAny>) -> PyResult<Reading> {
    if v.is_none() {
        return Ok(Reading::Missing);
    }
    let (shape, values) = f32_array(&format!("observation '{name}'"), v)?;
    match shape[..] {
        [_] => Ok(Reading::Features(values)),
        [_, 3] => Ok(Reading::Points(values)),
        [_, _, _] => Ok(Reading::Frame(values)),
        _ => Err(value_error(format!(
            "observation '{name}' has shape {shape:?}, expected a feature vector [d], points [P, 3] or a frame [C, H, W]"
        ))),
    }
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (checkpoint, tokenizer=None, device="auto", history=None, future=None, execute=None, steps=None, eta=None, min_sigma=None, seed=0, clip=Some(OBS_CLIP), noisy=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        checkpoint: PathBuf,
        tokenizer: Option<&Bound<'_, PyAny>>,
        device: &str,
        history: Option<usize>,
        future: Option<usize>,
        execute: Option<usize>,
        steps: Option<usize>,
        eta: Option<f32>,
        min_sigma: Option<f32>,
        seed: u64,
        clip: Option<f32>,
        noisy: Option<HashMap<String, usize>>,
    ) -> PyResult<Policy> {
        let tok = encoders(py, tokenizer)?;
        let mut noisy: Vec<(String, usize)> = noisy.unwrap_or_default().into_iter().collect();
        noisy.sort();
        let runtime = py
            .detach(|| -> forcing::Result<PolicyRuntime> {
                let (model, engine, _) = open(&checkpoint, device)?;
                let d = RuntimeOptions::for_model(&model.config)?;
                let future = future.unwrap_or(d.future);
                let execute = match execute {
                    Some(e) => e,
                    None => RuntimeOptions::execute_for(&model.config, future)?,
                };
                let opts = RuntimeOptions {
                    history: history.unwrap_or(d.history),
                    future,
                    execute,
                    steps: steps.unwrap_or(d.steps),
                    eta: eta.unwrap_or(d.eta),
                    min_sigma: min_sigma.unwrap_or(d.min_sigma),
                    seed,
                    noisy,
                    clip,
                };
                PolicyRuntime::with_engine(model, engine, tok, opts)
            })
            .map_err(err)?;
        Ok(Policy {
            device: runtime.device_name(),
            runtime: Locked::new(runtime),
        })
    }

    /// Starts a new episode: the history and the queued actions are dropped
    /// (the plan count, and so the seeds, go on).
    fn reset(&self) -> PyResult<()> {
        self.runtime.lock()?.reset();
        Ok(())
    }

    /// The action (raw units, float32 `[A]`) for this step's observations,
    /// a dict from modality name to array.
    fn act<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyDict>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let mut names: Vec<String> = Vec::with_capacity(obs.len());
        let mut readings: Vec<Reading> = Vec::with_capacity(obs.len());
        for (k, v) in obs.iter() {
            let name: String = k
                .extract()
                .map_err(|_| value_error("observation keys are modality names (str)"))?;
            readings.push(reading(&name, &v)?);
            names.push(name);
        }
        let action = py.detach(|| -> PyResult<Vec<f32>> {
            let named: Vec<(&str, Reading)> =
                names.iter().map(String::as_str).zip(readings).collect();
            let mut rt = self.runtime.lock()?;
            rt.observe_named(&named).map_err(err)?;
            rt.act().map_err(err)
        })?;
        let n = action.len();
        Ok(to_numpy(py, &[n], action))
    }

    /// Plan latency so far: `{"p50": ms, "p99": ms, "plans": n}`.
    #[getter]
    fn latency<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let l = self.runtime.lock()?.latency();
        let d = PyDict::new(py);
        d.set_item("p50", l.p50)?;
        d.set_item("p99", l.p99)?;
        d.set_item("plans", l.plans)?;
        Ok(d)
    }

    /// Where the policy runs.
    #[getter]
    fn device(&self) -> &str {
        &self.device
    }

    fn __repr__(&self) -> String {
        format!("Policy(device={:?})", self.device)
    }
}
