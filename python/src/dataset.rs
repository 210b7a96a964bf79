//! `forcing.Dataset`: a dataset config (ROS 2 MCAP episodes, docs/data.md)
//! read, decoded and aligned by the Rust data layer, as numpy arrays.

use crate::convert::{to_numpy, OrRaise};
use crate::model::modality_list;
use numpy::PyArrayDyn;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;

/// `windows`' arrays: features, episodes, tick times.
type Windows<'py> = (
    Bound<'py, PyArrayDyn<f32>>,
    Bound<'py, PyArrayDyn<i64>>,
    Bound<'py, PyArrayDyn<u64>>,
);

/// `Dataset(path)`: every episode of a dataset TOML, aligned to its rate.
/// Features are raw units in TOML order (a point cloud is `points × 3`
/// values, x y z per point).
#[pyclass(module = "forcing._forcing", frozen)]
pub struct Dataset {
    inner: forcing::data::Dataset,
}

#[pymethods]
impl Dataset {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Dataset> {
        let inner = py
            .detach(|| forcing::data::Dataset::load(&path))
            .or_raise()?;
        Ok(Dataset { inner })
    }

    /// `[(name, dim, role), …]` in feature order.
    #[getter]
    fn modalities(&self) -> Vec<(String, usize, String)> {
        modality_list(&self.inner.modalities())
    }

    /// The camera modalities' frame layouts, `{name: (channels, height,
    /// width, depth)}`: a modality's features reshape to `[channels,
    /// height, width]` (docs/data.md, "Camera frames").
    #[getter]
    fn images<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let out = PyDict::new(py);
        for m in self.inner.modalities() {
            if let Some(s) = m.image {
                out.set_item(m.name, (s.channels, s.height, s.width, s.depth))?;
            }
        }
        Ok(out)
    }

    /// The number of episodes.
    #[getter]
    fn episodes(&self) -> usize {
        self.inner.episodes().len()
    }

    /// Aligned steps over all episodes.
    #[getter]
    fn steps(&self) -> usize {
        self.inner.steps()
    }

    /// D, the features per step.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    #[getter]
    fn rate_hz(&self) -> f64 {
        self.inner.rate_hz()
    }

    /// Per-modality mean and std over every aligned step, as `forcing data
    /// stats`: `{name: {"mean": [d], "std": [d]}}` (float32).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.stats();
        let out = PyDict::new(py);
        for (m, span) in self.inner.modalities().iter().zip(self.inner.spans()) {
            let d = PyDict::new(py);
            d.set_item(
                "mean",
                to_numpy(py, &[m.dim], s.mean[span.clone()].to_vec()),
            )?;
            d.set_item("std", to_numpy(py, &[m.dim], s.std[span].to_vec()))?;
            out.set_item(&m.name, d)?;
        }
        Ok(out)
    }

    /// Windows of `T` steps starting every `stride` steps (default `T`) in
    /// each episode: `(x [N, T, D] float32, episode [N] int64, tick [N, T]
    /// uint64)`, the tick times in ns on the recording's clock.
    #[pyo3(signature = (T, stride=None))]
    #[allow(non_snake_case)]
    fn windows<'py>(
        &self,
        py: Python<'py>,
        T: usize,
        stride: Option<usize>,
    ) -> PyResult<Windows<'py>> {
        let w = py
            .detach(|| self.inner.windows(T, stride.unwrap_or(T)))
            .or_raise()?;
        let episode: Vec<i64> = w.episode.iter().map(|&e| e as i64).collect();
        Ok((
            to_numpy(py, &[w.batch, w.steps, w.dim], w.data),
            to_numpy(py, &[w.batch], episode),
            to_numpy(py, &[w.batch, w.steps], w.stamps),
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "Dataset(episodes={}, steps={}, dim={})",
            self.inner.episodes().len(),
            self.inner.steps(),
            self.inner.dim()
        )
    }
}
