//! Sampling on the GPU: the whole S-step call as pre-built dispatches (a
//! forward whose head carries the DDIM update, per step) reading per-step
//! records from the plan's step table, with host noise drawn as the CPU
//! sampler draws it.

use super::GpuDenoiser;
use crate::error::Result;
use crate::gpu::params::{MatmulParams, StepCoeffs};
use crate::gpu::{Dispatch, ParamBlock};
use crate::level::{Block, Blocks};
use crate::rng::Rng;
use crate::sampler::SampleOptions;
use crate::{bail, ensure};
use std::time::{Duration, Instant};

/// What sampling adds to a plan: the head with the DDIM step, its
/// parameters (written per call) and z.
pub(super) struct SampleRes {
    params: ParamBlock<MatmulParams>,
    z: wgpu::Buffer,
    z_floats: usize,
    ddim: Dispatch,
}

impl GpuDenoiser {
    fn ensure_sample_res(&mut self, pi: usize, z_floats: usize) {
        let g = self.gpu.clone();
        let plan = &mut self.plans[pi];
        if plan.sample.as_ref().is_some_and(|s| s.z_floats >= z_floats) {
            return;
        }
        let params = g.params(&MatmulParams::default());
        let z = g.scratch("z", z_floats);
        let ddim = plan.head.ddim(
            &g,
            &params,
            &plan.x,
            &plan.step_table,
            &plan.codes,
            &self.featmod,
            &z,
        );
        plan.sample = Some(SampleRes {
            params,
            z,
            z_floats,
            ddim,
        });
    }

    /// Refuses blocks, options or inputs the sampler cannot take.
    fn check_sample(&self, x: &[f32], blocks: &Blocks, opts: &SampleOptions) -> Result<()> {
        let c = &self.model.config;
        let (batch, steps) = (blocks.batch, blocks.steps);
        let m = c.n_modalities();
        ensure!(
            blocks.modalities == m,
            "blocks have {} modalities, the model has {m}",
            blocks.modalities
        );
        self.check_inputs(x, None, batch, steps)?;
        let entries = batch * steps * m;
        ensure!(
            blocks.block.len() == entries && blocks.cond_level.len() == entries,
            "blocks hold {} codes and {} levels, expected B·T·M = {entries}",
            blocks.block.len(),
            blocks.cond_level.len()
        );
        crate::sampler::check_noise(opts)?;
        if let Some(cl) = opts.clip {
            ensure!(
                cl > 0.0 && cl.is_finite(),
                "clip must be a positive number, got {cl}"
            );
        }
        if let Some(&bad) = blocks.cond_level.iter().find(|&&v| v as usize > c.levels) {
            bail!("condition level {bad} is outside 0..={}", c.levels);
        }
        crate::fusion::check_blocks(&self.model.layout, c, blocks)?;
        Ok(())
    }

    pub(super) fn sample_gpu(
        &mut self,
        x: &[f32],
        blocks: &Blocks,
        noise: Option<&[f32]>,
        opts: &SampleOptions,
    ) -> Result<Vec<f32>> {
        self.check_sample(x, blocks, opts)?;
        let c = self.model.config.clone();
        let schedule = self.model.schedule.clone();
        let (batch, steps) = (blocks.batch, blocks.steps);
        let (dx, m) = (c.feature_dim(), c.n_modalities());
        let trail = schedule.trailing_steps(opts.steps)?;
        // Host noise from the same stream, in the same order, as the CPU sampler.
        let mut rng = Rng::new(opts.seed);
        let drawn;
        let noise = match noise {
            Some(n) => {
                ensure!(
                    n.len() == x.len(),
                    "noise has {} values, expected {}",
                    n.len(),
                    x.len()
                );
                n
            }
            None => {
                drawn = rng.normals(x.len());
                &drawn[..]
            }
        };
        let mut cur = x.to_vec();
        for (e, &b) in blocks.block.iter().enumerate() {
            if b != Block::Condition {
                let span = c.span(e % m);
                let at = (e / m) * dx;
                cur[at + span.start..at + span.end]
                    .copy_from_slice(&noise[at + span.start..at + span.end]);
            }
        }
        let mut coeffs: Vec<StepCoeffs> = trail
            .windows(2)
            .map(|w| StepCoeffs::ddim(&schedule, w[0], w[1], opts.eta, opts.min_sigma))
            .collect();
        let n = x.len();
        let noisy_steps = coeffs.iter().filter(|s| s.sigma > 0.0).count();
        // z for as many steps as one binding holds; more steps than that
        // go in several submissions, each after its z upload.
        let per_group = ((self.gpu.max_binding() / 4) as usize / n).max(1);
        let z_steps = noisy_steps.min(per_group);
        let pi = self.plan(batch, steps)?;
        self.ensure_sample_res(pi, z_steps * n);
        let g = self.gpu.clone();
        let plan = &self.plans[pi];
        let res = plan
            .sample
            .as_ref()
            .expect("sample resources were just made");
        let codes: Vec<u32> = blocks.block.iter().map(|&b| b as u32).collect();
        g.queue.write_buffer(&plan.x, 0, bytemuck::cast_slice(&cur));
        g.queue
            .write_buffer(&plan.codes, 0, bytemuck::cast_slice(&codes));
        g.queue
            .write_buffer(&plan.cond, 0, bytemuck::cast_slice(&blocks.cond_level));
        g.write_params(&res.params, &plan.head.ddim_params(&c, opts.clip));
        // Split the steps into groups whose z fits; without η one group.
        let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
        let mut start = 0;
        let mut used = 0;
        for (j, s) in coeffs.iter_mut().enumerate() {
            if s.sigma > 0.0 {
                if used == z_steps {
                    groups.push(start..j);
                    start = j;
                    used = 0;
                }
                s.z_off = (used * n) as u32;
                used += 1;
            }
        }
        groups.push(start..coeffs.len());
        let stride = g.step_stride as usize;
        let mut table = vec![0u8; coeffs.len() * stride];
        for (slot, s) in table.chunks_exact_mut(stride).zip(&coeffs) {
            slot[..size_of::<StepCoeffs>()].copy_from_slice(bytemuck::bytes_of(s));
        }
        g.queue.write_buffer(&plan.step_table, 0, &table);
        let mut encode = Duration::ZERO;
        let last = groups.len() - 1;
        let mut z = vec![0f32; z_steps * n];
        for (gi, range) in groups.into_iter().enumerate() {
            let mut filled = 0;
            for s in &coeffs[range.clone()] {
                if s.sigma > 0.0 {
                    rng.fill_normal(&mut z[filled * n..(filled + 1) * n]);
                    filled += 1;
                }
            }
            if filled > 0 {
                g.queue
                    .write_buffer(&res.z, 0, bytemuck::cast_slice(&z[..filled * n]));
            }
            let t0 = Instant::now();
            let mut enc = g.encoder();
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                let (_, body) = plan
                    .forward
                    .split_last()
                    .expect("a forward ends in its head");
                for j in range {
                    g.record(&mut pass, body, j as u32);
                    g.record(&mut pass, std::slice::from_ref(&res.ddim), j as u32);
                }
            }
            encode += t0.elapsed();
            if gi == last {
                self.last_encode = encode;
                return self.read_f32(enc, &plan.x, &plan.readback, n);
            }
            g.queue.submit([enc.finish()]);
        }
        unreachable!("the last group returns")
    }
}
