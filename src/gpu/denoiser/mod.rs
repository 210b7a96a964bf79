//! The denoiser on the GPU. Weights, the level-embedding table, the schedule
//! and the column maps are uploaded once per model. Every (batch, window)
//! shape gets a `Plan` (`plan.rs`): its activation buffers, parameter blocks
//! and bind groups, made once and kept in a small pool, so a call only
//! writes its inputs, records pre-built dispatches and reads the result
//! back. What one forward records (a denoiser, fused or not, or an FDP
//! model) is `net.rs`; sampling (`sample.rs`) and the anomaly sweep
//! (`anomaly.rs`) are the same for every kind.

mod anomaly;
mod plan;
mod sample;

use super::net::Net;
use super::params::StepCoeffs;
use super::tables::{feature_modality, span_table};
use super::Gpu;
use crate::anomaly::{AnomalyOptions, AnomalyScores};
use crate::backend::{Engine, Forward};
use crate::ensure;
use crate::error::Result;
use crate::fdp::{AnyModel, Fdp};
use crate::level::Blocks;
use crate::model::Denoiser;
use crate::sampler::SampleOptions;
use plan::Plan;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A loaded model ready to run on the GPU: a `denoiser/1` model (with or
/// without a fusion front-end) or an `fdp/1` model.
pub struct GpuDenoiser {
    /// What describes the inputs and outputs: the model, or an FDP's base.
    model: Denoiser,
    net: Net,
    gpu: Arc<Gpu>,
    table: wgpu::Buffer,
    abar: wgpu::Buffer,
    featmod: wgpu::Buffer,
    spans: wgpu::Buffer,
    plans: Vec<Plan>,
    last_encode: Duration,
}

impl GpuDenoiser {
    /// Uploads the model once.
    pub fn new(model: Denoiser, gpu: Arc<Gpu>) -> Result<GpuDenoiser> {
        let net = Net::denoiser(&gpu, &model)?;
        Ok(Self::with_net(model, net, gpu))
    }

    /// Uploads an FDP model (SPEC §8) once: both trunks, the base's head.
    pub fn new_fdp(model: Fdp, gpu: Arc<Gpu>) -> Result<GpuDenoiser> {
        let (base, net) = Net::fdp(&gpu, model)?;
        Ok(Self::with_net(base, net, gpu))
    }

    /// Either format, as `fdp::load_any` reads it.
    pub fn from_any(model: AnyModel, gpu: Arc<Gpu>) -> Result<GpuDenoiser> {
        match model {
            AnyModel::Denoiser(d) => Self::new(d, gpu),
            AnyModel::Fdp(f) => Self::new_fdp(f, gpu),
        }
    }

    /// Whether `gpu` can take `model`: `from_any` would not refuse it for
    /// its size or its fusion block.
    pub fn takes(model: &AnyModel, gpu: &Gpu) -> bool {
        Net::check(gpu, model).is_ok()
    }

    fn with_net(model: Denoiser, net: Net, gpu: Arc<Gpu>) -> GpuDenoiser {
        let cfg = &model.config;
        let table = crate::cpu::ops::level_embedding_table(cfg.levels, cfg.level_embed_dim);
        GpuDenoiser {
            table: gpu.upload("level embeddings", bytemuck::cast_slice(&table)),
            abar: gpu.upload("abar", bytemuck::cast_slice(&model.schedule.abar)),
            featmod: gpu.upload(
                "feature modality",
                bytemuck::cast_slice(&feature_modality(cfg)),
            ),
            spans: gpu.upload("spans", bytemuck::cast_slice(&span_table(cfg))),
            model,
            net,
            gpu,
            plans: Vec::new(),
            last_encode: Duration::ZERO,
        }
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// Dispatches in one denoising step: a forward, whose head carries the
    /// DDIM update.
    pub fn dispatches_per_step(&self) -> usize {
        self.net.dispatches(&self.model)
    }

    /// Host time spent recording commands in the last call (not waiting).
    pub fn last_encode_time(&self) -> Duration {
        self.last_encode
    }

    fn check_inputs(
        &self,
        x: &[f32],
        levels: Option<&[u32]>,
        batch: usize,
        steps: usize,
    ) -> Result<()> {
        let c = &self.model.config;
        ensure!(batch >= 1, "batch must be at least 1");
        crate::forward::check_window(c, x, batch, steps)?;
        if let Some(levels) = levels {
            crate::forward::check_levels(c, levels, batch, steps)?;
        }
        Ok(())
    }

    fn read_f32(
        &self,
        enc: wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        staging: &wgpu::Buffer,
        n: usize,
    ) -> Result<Vec<f32>> {
        let bytes = self
            .gpu
            .finish_and_read(enc, src, staging, (n * 4) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }
}

impl Forward for GpuDenoiser {
    fn model(&self) -> &Denoiser {
        &self.model
    }

    fn forward(
        &mut self,
        x: &[f32],
        levels: &[u32],
        batch: usize,
        steps: usize,
        out: &mut [f32],
    ) -> Result<()> {
        self.check_inputs(x, Some(levels), batch, steps)?;
        ensure!(
            out.len() == x.len(),
            "output has {} values, expected {}",
            out.len(),
            x.len()
        );
        let pi = self.plan(batch, steps)?;
        let g = self.gpu.clone();
        let plan = &self.plans[pi];
        g.queue.write_buffer(&plan.x, 0, bytemuck::cast_slice(x));
        g.queue.write_buffer(
            &plan.codes,
            0,
            bytemuck::cast_slice(&vec![0u32; levels.len()]),
        );
        g.queue
            .write_buffer(&plan.cond, 0, bytemuck::cast_slice(levels));
        g.queue.write_buffer(
            &plan.step_table,
            0,
            bytemuck::bytes_of(&StepCoeffs::default()),
        );
        let t0 = Instant::now();
        let mut enc = g.encoder();
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            g.record(&mut pass, &plan.forward, 0);
        }
        self.last_encode = t0.elapsed();
        let r = self.read_f32(enc, &plan.out, &plan.readback, x.len())?;
        out.copy_from_slice(&r);
        Ok(())
    }
}

impl Engine for GpuDenoiser {
    fn as_forward(&mut self) -> &mut dyn Forward {
        self
    }

    fn device_name(&self) -> String {
        self.gpu.name()
    }

    fn sample(
        &mut self,
        x: &[f32],
        blocks: &Blocks,
        noise: Option<&[f32]>,
        opts: &SampleOptions,
    ) -> Result<Vec<f32>> {
        self.sample_gpu(x, blocks, noise, opts)
    }

    fn anomaly(
        &mut self,
        x: &[f32],
        batch: usize,
        steps: usize,
        noise: Option<&[f32]>,
        opts: &AnomalyOptions,
    ) -> Result<AnomalyScores> {
        self.anomaly_gpu(x, batch, steps, noise, opts)
    }
}
