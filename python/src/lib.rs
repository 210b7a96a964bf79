//! Python bindings of forcing: a thin layer over the Rust engine (every
//! computation is the engine's; this crate converts arrays and errors).
//! The Python package `forcing` (python/forcing/) re-exports these classes.

mod convert;
mod dataset;
mod model;
mod policy;
mod task;
mod tokenizer;

use pyo3::prelude::*;

/// Loads a `denoiser/1` or `fdp/1` checkpoint onto a device: `load(path, device="auto")`.
#[pyfunction]
#[pyo3(signature = (path, device = "auto"))]
fn load(py: Python<'_>, path: &Bound<'_, PyAny>, device: &str) -> PyResult<Py<model::Model>> {
    let cls = py.get_type::<model::Model>();
    Ok(cls
        .call1((path, device))?
        .cast_into::<model::Model>()?
        .unbind())
}

#[pymodule]
fn _forcing(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<model::Model>()?;
    m.add_class::<model::AnomalyScores>()?;
    m.add_class::<tokenizer::Tokenizer>()?;
    m.add_class::<tokenizer::ImageTokenizer>()?;
    m.add_class::<policy::Policy>()?;
    m.add_class::<dataset::Dataset>()?;
    m.add_class::<task::InsertionEnv>()?;
    m.add_function(wrap_pyfunction!(load, m)?)?;
    Ok(())
}
