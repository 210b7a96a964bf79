//! What a backend offers: one denoiser forward over a batch of windows
//! (`Forward`), and whole sampling and anomaly calls (`Engine`), which a GPU
//! backend runs on the device without reading back between steps. The CPU
//! path takes the generic loops of `sampler` and `anomaly`.

use crate::anomaly::{AnomalyOptions, AnomalyScores};
use crate::error::Result;
use crate::level::Blocks;
use crate::sampler::SampleOptions;

pub(crate) use crate::forward::check_io;
pub use crate::forward::Forward;

/// `Send`, so a caller may run an engine off its own thread (the Python
/// bindings release the GIL around each call).
pub trait Engine: Forward + Send {
    fn as_forward(&mut self) -> &mut dyn Forward;

    /// A human-readable name of the device ("cpu (faer, AVX-512)", an adapter name).
    fn device_name(&self) -> String;

    fn sample(
        &mut self,
        x: &[f32],
        blocks: &Blocks,
        noise: Option<&[f32]>,
        opts: &SampleOptions,
    ) -> Result<Vec<f32>> {
        crate::sampler::sample(self.as_forward(), x, blocks, noise, opts)
    }

    fn anomaly(
        &mut self,
        x: &[f32],
        batch: usize,
        steps: usize,
        noise: Option<&[f32]>,
        opts: &AnomalyOptions,
    ) -> Result<AnomalyScores> {
        crate::anomaly::anomaly(self.as_forward(), x, batch, steps, noise, opts)
    }
}
