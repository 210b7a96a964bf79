//! The plan of one (batch, window) shape: its input, output and step-table
//! buffers and the dispatches of one forward over them, built on first use
//! and kept in a small pool, most recently used first.

use super::GpuDenoiser;
use crate::ensure;
use crate::error::Result;
use crate::gpu::net::{Io, Recorded};
use crate::gpu::trunk::Head;
use crate::gpu::{Dispatch, MAX_STEPS};

/// Shapes kept in the plan pool; a sampling loop and an anomaly sweep of
/// one model use two or three.
const POOL: usize = 4;

/// Buffers and dispatches of one (batch, window) shape.
pub(super) struct Plan {
    pub(super) batch: usize,
    pub(super) steps: usize,
    /// The input (forward), the state being denoised (sample) or the
    /// corrupted windows (anomaly), `[B, T, D]`.
    pub(super) x: wgpu::Buffer,
    pub(super) codes: wgpu::Buffer,
    pub(super) cond: wgpu::Buffer,
    pub(super) out: wgpu::Buffer,
    pub(super) readback: wgpu::Buffer,
    /// One `Step` record per sampling step (K + 1 slots), dynamic offsets.
    pub(super) step_table: wgpu::Buffer,
    /// Embed (with the assembly), blocks, head: the dispatches of one
    /// forward, the head's last.
    pub(super) forward: Vec<Dispatch>,
    /// The head, which sampling records with the DDIM step in place of the
    /// forward's last dispatch.
    pub(super) head: Head,
    pub(super) sample: Option<super::sample::SampleRes>,
    pub(super) anomaly: Option<super::anomaly::AnomalyRes>,
}

impl GpuDenoiser {
    /// The plan of a shape, built on first use and moved to the front.
    pub(super) fn plan(&mut self, batch: usize, steps: usize) -> Result<usize> {
        if let Some(i) = self
            .plans
            .iter()
            .position(|p| p.batch == batch && p.steps == steps)
        {
            // Most recently used first, so the pool drops the oldest shape.
            self.plans[..=i].rotate_right(1);
            return Ok(0);
        }
        let plan = self.build_plan(batch, steps)?;
        if self.plans.len() == POOL {
            self.plans.pop();
        }
        self.plans.insert(0, plan);
        Ok(0)
    }

    fn build_plan(&self, batch: usize, steps: usize) -> Result<Plan> {
        let (g, c) = (&self.gpu, &self.model.config);
        ensure!(steps <= MAX_STEPS, "window of {steps} steps: the GPU attention kernel takes at most {MAX_STEPS} (use --device cpu)");
        let rows = batch * steps;
        let (dx, m) = (c.feature_dim(), c.n_modalities());
        g.check_size(
            &format!("a batch of {batch} windows"),
            (rows * dx * 4) as u64,
        )?;
        let x = g.scratch("x", rows * dx);
        let codes = g.scratch("codes", rows * m);
        let cond = g.scratch("cond", rows * m);
        let out = g.scratch("out", rows * dx);
        let step_table = g.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("steps"),
            size: (c.levels as u64 + 1) * g.step_stride,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let io = Io {
            x: &x,
            codes: &codes,
            cond: &cond,
            step_table: &step_table,
            out: &out,
            table: &self.table,
        };
        let Recorded {
            dispatches: forward,
            head,
        } = self.net.record(g, &self.model, &io, batch, steps)?;
        Ok(Plan {
            batch,
            steps,
            readback: g.staging((rows * dx * 4) as u64),
            x,
            codes,
            cond,
            out,
            step_table,
            forward,
            head,
            sample: None,
            anomaly: None,
        })
    }
}
