//! `forcing.Model`: a `denoiser/1` or `fdp/1` checkpoint on a device, with
//! the tensor commands of SPEC §7 (`eval`, `sample`, `anomaly`) over numpy
//! arrays in normalised units.

use crate::convert::{err, f32_shaped, i32_shaped, levels_array, to_numpy, value_error, OrRaise};
use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::backend::Engine;
use forcing::device::{self, DeviceChoice};
use forcing::level::{sample_blocks, Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::sampler::{default_clip, SampleOptions};
use numpy::{PyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

/// The engine behind a lock: the class is shared between Python threads,
/// and each call runs with the GIL released.
pub struct Locked<T>(Mutex<T>);

impl<T> Locked<T> {
    pub fn new(v: T) -> Self {
        Locked(Mutex::new(v))
    }

    pub fn lock(&self) -> PyResult<MutexGuard<'_, T>> {
        self.0.lock().map_err(|_| {
            pyo3::exceptions::PyRuntimeError::new_err(
                "an earlier call panicked inside the engine; load the model again",
            )
        })
    }
}

/// Opens a checkpoint of either format on a device, as the CLI does.
pub fn open(
    path: &Path,
    device: &str,
) -> forcing::Result<(Denoiser, Box<dyn Engine>, &'static str)> {
    let choice = DeviceChoice::parse(device)?;
    let any = forcing::fdp::load_any(path)?;
    let format = any.format();
    let model = any.denoiser().clone();
    let engine = device::open_any(any, choice)?;
    Ok((model, engine, format))
}

/// A model loaded onto a device.
///
/// `forcing.load(path, device="auto")` or `forcing.Model(path, device)`.
/// Arrays are in the model's normalised feature space (SPEC §7): `x` is
/// `[B, T, D]` float32, levels and blocks `[B, T, M]` integers.
#[pyclass(module = "forcing._forcing", frozen)]
pub struct Model {
    /// Describes inputs and outputs (an FDP's base: same modalities,
    /// statistics and prediction type).
    model: Denoiser,
    format: &'static str,
    device: String,
    engine: Locked<Box<dyn Engine>>,
}

type F32Array<'py> = Bound<'py, PyArrayDyn<f32>>;

const BTD: [&str; 3] = ["B", "T", "D"];

impl Model {
    fn d(&self) -> usize {
        self.model.config.feature_dim()
    }

    fn m(&self) -> usize {
        self.model.config.n_modalities()
    }

    /// `x [B, T, D]` with 1 ≤ T ≤ max_len, B ≥ 1.
    fn read_x(&self, x: &Bound<'_, PyAny>) -> PyResult<(usize, usize, Vec<f32>)> {
        let c = &self.model.config;
        let (shape, x) = f32_shaped("x", x, &[None, None, Some(self.d())], &BTD)?;
        let (b, t) = (shape[0], shape[1]);
        if b == 0 {
            return Err(value_error("x has batch 0"));
        }
        if t == 0 || t > c.max_len {
            return Err(value_error(format!(
                "x has {t} timesteps; the model takes 1 to max_len = {}",
                c.max_len
            )));
        }
        Ok((b, t, x))
    }

    fn read_noise(
        &self,
        noise: Option<&Bound<'_, PyAny>>,
        b: usize,
        t: usize,
    ) -> PyResult<Option<Vec<f32>>> {
        noise
            .map(|n| Ok(f32_shaped("noise", n, &[Some(b), Some(t), Some(self.d())], &BTD)?.1))
            .transpose()
    }
}

/// `target`: one modality name or several.
fn names(obj: Option<&Bound<'_, PyAny>>, what: &str) -> PyResult<Vec<String>> {
    let Some(obj) = obj else {
        return Ok(Vec::new());
    };
    if let Ok(s) = obj.extract::<String>() {
        return Ok(vec![s]);
    }
    obj.extract::<Vec<String>>().map_err(|_| {
        value_error(format!(
            "{what} takes a modality name or a sequence of names"
        ))
    })
}

/// `clip`: None is the model's default (5 for epsilon models, off
/// otherwise, as the CLI without `--clip`), "off" none, else a positive bound.
fn clip_option(obj: Option<&Bound<'_, PyAny>>, default: Option<f32>) -> PyResult<Option<f32>> {
    let Some(obj) = obj else { return Ok(default) };
    if let Ok(s) = obj.extract::<String>() {
        if s == "off" {
            return Ok(None);
        }
    }
    match obj.extract::<f32>() {
        Ok(v) if v > 0.0 && v.is_finite() => Ok(Some(v)),
        _ => Err(value_error(format!(
            "clip takes a positive number, 'off' or None, got {}",
            obj.repr().map(|r| r.to_string()).unwrap_or_default()
        ))),
    }
}

/// A role as configs spell it ("observation", "action", …).
pub fn role_name(role: forcing::config::Role) -> String {
    match serde_json::to_value(role) {
        Ok(serde_json::Value::String(s)) => s,
        _ => format!("{role:?}").to_lowercase(),
    }
}

/// The modalities as `(name, dim, role)`.
pub fn modality_list(mods: &[forcing::config::Modality]) -> Vec<(String, usize, String)> {
    mods.iter()
        .map(|m| (m.name.clone(), m.dim, role_name(m.role)))
        .collect()
}

/// Scores of `Model.anomaly`: `score [B, T, M]` (float32) and `argmax
/// [B, 2]` (int32: the timestep and modality of each window's highest score).
#[pyclass(module = "forcing._forcing", frozen)]
pub struct AnomalyScores {
    #[pyo3(get)]
    score: Py<PyArrayDyn<f32>>,
    #[pyo3(get)]
    argmax: Py<PyArrayDyn<i32>>,
}

#[pymethods]
impl AnomalyScores {
    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "AnomalyScores(score={:?}, argmax={:?})",
            self.score.bind(py).shape(),
            self.argmax.bind(py).shape()
        )
    }
}

#[pymethods]
impl Model {
    /// Loads a `denoiser/1` or `fdp/1` checkpoint onto `device` ("cpu",
    /// "gpu" or "auto": a hardware GPU when wgpu finds one, else the CPU).
    #[new]
    #[pyo3(signature = (path, device = "auto"))]
    fn new(py: Python<'_>, path: PathBuf, device: &str) -> PyResult<Model> {
        let (model, engine, format) = py.detach(|| open(&path, device)).or_raise()?;
        Ok(Model {
            device: engine.device_name(),
            model,
            format,
            engine: Locked::new(engine),
        })
    }

    /// The checkpoint's config as a dict (the JSON of its metadata).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let json = py.import("json")?;
        json.call_method1("loads", (self.model.config.to_json(),))
    }

    /// `[(name, dim, role), …]` in feature order.
    #[getter]
    fn modalities(&self) -> Vec<(String, usize, String)> {
        modality_list(&self.model.config.modalities)
    }

    /// The file format: "denoiser/1" or "fdp/1".
    #[getter]
    fn format(&self) -> &'static str {
        self.format
    }

    /// Where the model runs ("cpu (faer, AVX2)", an adapter name).
    #[getter]
    fn device(&self) -> &str {
        &self.device
    }

    /// The normalisation statistics: `{"mean": [D], "std": [D]}` (float32).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = &self.model.stats;
        let d = PyDict::new(py);
        d.set_item("mean", to_numpy(py, &[s.mean.len()], s.mean.clone()))?;
        d.set_item("std", to_numpy(py, &[s.std.len()], s.std.clone()))?;
        Ok(d)
    }

    /// One forward pass: `x [B, T, D]` float32 at `levels [B, T, M]`
    /// (integers in 0..=K). Returns `(output, eps)`, both `[B, T, D]`: the
    /// head output and ε̂, as `forcing eval` writes them.
    fn eval<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        levels: &Bound<'py, PyAny>,
    ) -> PyResult<(F32Array<'py>, F32Array<'py>)> {
        let (b, t, x) = self.read_x(x)?;
        let levels = levels_array(
            "levels",
            levels,
            &[Some(b), Some(t), Some(self.m())],
            self.model.config.levels,
        )?;
        let (out, eps) = py.detach(|| -> PyResult<_> {
            let mut engine = self.engine.lock()?;
            let mut out = vec![0.0f32; x.len()];
            engine.forward(&x, &levels, b, t, &mut out).map_err(err)?;
            let eps = forcing::prediction::eps_hats(&self.model, &x, &out, &levels);
            Ok((out, eps))
        })?;
        let shape = [b, t, self.d()];
        Ok((to_numpy(py, &shape, out), to_numpy(py, &shape, eps)))
    }

    /// DDIM sampling (SPEC §5), as `forcing sample`: `x [B, T, D]` holds
    /// the condition values. The blocks come from `block [B, T, M]` (0
    /// condition, 1 target, 2 discard) or from a named `mode` (policy,
    /// world-action, dynamics, inverse-dynamics, state-estimation; the
    /// default without `block` is policy) over `history` + `future` = T
    /// steps (defaults 1 and T − 1), with `missing` modalities discarded and
    /// `target` ones sampled. `levels [B, T, M]` are condition levels,
    /// `noise [B, T, D]` the initial noise (default: drawn from `seed`).
    /// `clip` bounds x̂0: None is the model's default, "off" or a number.
    /// Returns `[B, T, D]`.
    #[pyo3(signature = (x, block=None, mode=None, history=None, future=None, steps=50, eta=0.0, clip=None, levels=None, noise=None, seed=0, missing=None, target=None, min_sigma=0.0))]
    #[allow(clippy::too_many_arguments)]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        block: Option<&Bound<'py, PyAny>>,
        mode: Option<&str>,
        history: Option<usize>,
        future: Option<usize>,
        steps: usize,
        eta: f32,
        clip: Option<&Bound<'py, PyAny>>,
        levels: Option<&Bound<'py, PyAny>>,
        noise: Option<&Bound<'py, PyAny>>,
        seed: u64,
        missing: Option<&Bound<'py, PyAny>>,
        target: Option<&Bound<'py, PyAny>>,
        min_sigma: f32,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let c = &self.model.config;
        let prediction = {
            let engine = self.engine.lock()?;
            engine.model().config.prediction()
        };
        // Options first, so a bad option is reported before any array is read.
        let opts = SampleOptions {
            steps,
            eta,
            min_sigma,
            clip: clip_option(clip, default_clip(prediction))?,
            seed,
        };
        self.model.schedule.trailing_steps(opts.steps).or_raise()?;
        let (missing, targets) = (names(missing, "missing")?, names(target, "target")?);
        if block.is_some() && mode.is_some() {
            return Err(value_error("give block or mode, not both"));
        }
        if block.is_some()
            && (history.is_some() || future.is_some() || !missing.is_empty() || !targets.is_empty())
        {
            return Err(value_error(
                "history, future, missing and target shape a mode; with block they do nothing",
            ));
        }
        let (b, t, x) = self.read_x(x)?;
        let bt_m = [Some(b), Some(t), Some(self.m())];
        let cond_levels = levels
            .map(|l| i32_shaped("levels", l, &bt_m, &["B", "T", "M"]))
            .transpose()?;
        let codes = block
            .map(|bl| i32_shaped("block", bl, &bt_m, &["B", "T", "M"]))
            .transpose()?;
        let spec = match (&codes, mode) {
            (Some(_), _) => None,
            (None, m) => {
                let mut spec = ModeSpec::fitting(
                    Mode::parse(m.unwrap_or("policy")).or_raise()?,
                    history,
                    future,
                    t,
                );
                spec.missing = missing;
                spec.targets = targets;
                Some(spec)
            }
        };
        let blocks = sample_blocks(
            c,
            b,
            t,
            spec.as_ref(),
            codes.as_deref(),
            cond_levels.as_deref(),
        )
        .or_raise()?;
        let noise = self.read_noise(noise, b, t)?;
        let out = py.detach(|| -> PyResult<_> {
            let mut engine = self.engine.lock()?;
            engine
                .sample(&x, &blocks, noise.as_deref(), &opts)
                .map_err(err)
        })?;
        Ok(to_numpy(py, &[b, t, self.d()], out))
    }

    /// Anomaly scores per (timestep, modality) (SPEC §5), as `forcing
    /// anomaly`: `x [B, T, D]`, noise `levels` I (each in 2..=K),
    /// `scoring` "sweep" (one entry corrupted at a time), "isolated" (the
    /// sweep with the corrupted entry's step hidden) or "global",
    /// `samples` noise draws per level (or one given `noise [B, T, D]`).
    #[pyo3(signature = (x, levels=vec![50, 150, 300], scoring="sweep", samples=1, seed=0, noise=None))]
    #[allow(clippy::too_many_arguments)]
    fn anomaly<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        levels: Vec<usize>,
        scoring: &str,
        samples: usize,
        seed: u64,
        noise: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<AnomalyScores> {
        let opts = AnomalyOptions {
            levels,
            scoring: Scoring::parse(scoring).or_raise()?,
            samples,
            seed,
        };
        opts.validate(self.model.config.levels).or_raise()?;
        let (b, t, x) = self.read_x(x)?;
        let noise = self.read_noise(noise, b, t)?;
        let scores = py.detach(|| -> PyResult<_> {
            let mut engine = self.engine.lock()?;
            engine
                .anomaly(&x, b, t, noise.as_deref(), &opts)
                .map_err(err)
        })?;
        let argmax: Vec<i32> = scores
            .argmax
            .iter()
            .flat_map(|&(t, m)| [t as i32, m as i32])
            .collect();
        Ok(AnomalyScores {
            score: to_numpy(py, &[b, t, self.m()], scores.score).unbind(),
            argmax: to_numpy(py, &[b, 2], argmax).unbind(),
        })
    }

    fn __repr__(&self) -> String {
        let names: Vec<&str> = self
            .model
            .config
            .modalities
            .iter()
            .map(|m| m.name.as_str())
            .collect();
        format!(
            "Model({}, modalities=[{}], device={:?})",
            self.format,
            names.join(", "),
            self.device
        )
    }
}
