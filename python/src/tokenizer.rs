//! `forcing.Tokenizer`: the point cloud tokenizer (PointNet encoder and
//! diffusion decoder, docs/tokenizer.md) over numpy arrays in raw units, and
//! `forcing.ImageTokenizer`, the image tokenizer over frames.

use crate::convert::{err, f32_array, to_numpy, value_error, OrRaise};
use numpy::PyArrayDyn;
use pyo3::prelude::*;
use std::path::PathBuf;

/// A `pointnet-ae/1` tokenizer: `Tokenizer(path)`.
#[pyclass(module = "forcing._forcing", frozen)]
pub struct Tokenizer {
    pub inner: forcing::tokenizer::Tokenizer,
}

#[pymethods]
impl Tokenizer {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Tokenizer> {
        let inner = py
            .detach(|| forcing::tokenizer::Tokenizer::load(&path))
            .or_raise()?;
        Ok(Tokenizer { inner })
    }

    /// The latent size z.
    #[getter]
    fn latent_dim(&self) -> usize {
        self.inner.config.z
    }

    /// The config as a dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?
            .call_method1("loads", (self.inner.config.to_json(),))
    }

    /// Latents of raw clouds: `points [N, P, 3]` float32 gives `[N, z]`;
    /// one cloud `[P, 3]` gives `[z]`.
    fn encode<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let (shape, p) = f32_array("points", points)?;
        let (n, pts, one) = match shape[..] {
            [n, pts, 3] => (n, pts, false),
            [pts, 3] => (1, pts, true),
            _ => {
                return Err(value_error(format!(
                    "points has shape {shape:?}, expected [N, P, 3] or [P, 3]"
                )))
            }
        };
        let z = py.detach(|| self.inner.encode(&p, n, pts)).map_err(err)?;
        let zd = self.inner.config.z;
        Ok(if one {
            to_numpy(py, &[zd], z)
        } else {
            to_numpy(py, &[n, zd], z)
        })
    }

    /// Clouds `[N, points, 3]` sampled from latents `z [N, z]` (or one
    /// cloud `[points, 3]` from `[z]`) by the decoder's DDPM from `seed`;
    /// `points` defaults to the tokenizer's training cloud size.
    #[pyo3(signature = (z, points=None, seed=0))]
    fn decode<'py>(
        &self,
        py: Python<'py>,
        z: &Bound<'py, PyAny>,
        points: Option<usize>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let zd = self.inner.config.z;
        let points = points.unwrap_or(self.inner.config.points);
        let (shape, zv) = f32_array("z", z)?;
        let (n, one) = match shape[..] {
            [n, d] if d == zd => (n, false),
            [d] if d == zd => (1, true),
            _ => {
                return Err(value_error(format!(
                    "z has shape {shape:?}, expected [N, {zd}] or [{zd}]"
                )))
            }
        };
        let out = py
            .detach(|| self.inner.decode(&zv, n, points, seed))
            .map_err(err)?;
        Ok(if one {
            to_numpy(py, &[points, 3], out)
        } else {
            to_numpy(py, &[n, points, 3], out)
        })
    }

    fn __repr__(&self) -> String {
        format!("Tokenizer(latent_dim={})", self.inner.config.z)
    }
}

/// A `patch-ae/1` image tokenizer: `ImageTokenizer(path)`. Frames are
/// float32 `[N, C, H, W]` (or one `[C, H, W]`) in [0, 1], as the data layer
/// reads them.
#[pyclass(module = "forcing._forcing", frozen)]
pub struct ImageTokenizer {
    pub inner: forcing::tokenizer::ImageTokenizer,
}

#[pymethods]
impl ImageTokenizer {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<ImageTokenizer> {
        let inner = py
            .detach(|| forcing::tokenizer::ImageTokenizer::load(&path))
            .or_raise()?;
        Ok(ImageTokenizer { inner })
    }

    /// The latent size z.
    #[getter]
    fn latent_dim(&self) -> usize {
        self.inner.config.z
    }

    /// The frame layout it reads, `(channels, height, width)`.
    #[getter]
    fn frame(&self) -> (usize, usize, usize) {
        let c = &self.inner.config;
        (c.channels, c.height, c.width)
    }

    /// Latents of frames: `[N, C, H, W]` gives `[N, z]`; one `[C, H, W]`
    /// gives `[z]`.
    fn encode<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let (c, h, w) = self.frame();
        let (shape, f) = f32_array("frames", frames)?;
        let (n, one) = match shape[..] {
            [n, cc, hh, ww] if (cc, hh, ww) == (c, h, w) => (n, false),
            [cc, hh, ww] if (cc, hh, ww) == (c, h, w) => (1, true),
            _ => {
                return Err(value_error(format!(
                    "frames has shape {shape:?}, expected [N, {c}, {h}, {w}] or [{c}, {h}, {w}]"
                )))
            }
        };
        let z = py.detach(|| self.inner.encode(&f, n)).map_err(err)?;
        let zd = self.inner.config.z;
        Ok(if one {
            to_numpy(py, &[zd], z)
        } else {
            to_numpy(py, &[n, zd], z)
        })
    }

    /// Frames `[N, C, H, W]` decoded from latents `z [N, z]` (or one frame
    /// `[C, H, W]` from `[z]`).
    fn decode<'py>(
        &self,
        py: Python<'py>,
        z: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let zd = self.inner.config.z;
        let (c, h, w) = self.frame();
        let (shape, zv) = f32_array("z", z)?;
        let (n, one) = match shape[..] {
            [n, d] if d == zd => (n, false),
            [d] if d == zd => (1, true),
            _ => {
                return Err(value_error(format!(
                    "z has shape {shape:?}, expected [N, {zd}] or [{zd}]"
                )))
            }
        };
        let out = py.detach(|| self.inner.decode(&zv, n)).map_err(err)?;
        Ok(if one {
            to_numpy(py, &[c, h, w], out)
        } else {
            to_numpy(py, &[n, c, h, w], out)
        })
    }

    fn __repr__(&self) -> String {
        let (c, h, w) = self.frame();
        format!(
            "ImageTokenizer(latent_dim={}, frame=({c}, {h}, {w}))",
            self.inner.config.z
        )
    }
}
