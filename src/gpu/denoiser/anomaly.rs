//! Anomaly scores on the GPU: corruptions in chunks (noise, forward, KL
//! terms per chunk in one submission), summed over levels per noise sample
//! and read back once.

use super::GpuDenoiser;
use crate::anomaly::{kl_weight, AnomalyOptions, AnomalyScores, Scoring};
use crate::ensure;
use crate::error::Result;
use crate::gpu::kernels::{ACCUMULATE, KL, NOISE};
use crate::gpu::params::{level_table, JobParams, Jobs, StepCoeffs};
use crate::gpu::{Dispatch, ParamBlock};
use crate::rng::Rng;
use std::time::{Duration, Instant};

/// Windows per forward in the anomaly sweep (as the CPU path's chunks).
const SWEEP_CHUNK: usize = 1024;

/// What the anomaly score adds to a plan whose windows are the corruptions.
pub(super) struct AnomalyRes {
    key: (usize, usize, Scoring),
    params: ParamBlock<JobParams>,
    levels: wgpu::Buffer,
    x0: wgpu::Buffer,
    eps: wgpu::Buffer,
    score: wgpu::Buffer,
    readback: wgpu::Buffer,
    noise: Dispatch,
    kl: Dispatch,
    accumulate: Dispatch,
}

impl GpuDenoiser {
    fn ensure_anomaly_res(
        &mut self,
        pi: usize,
        batch: usize,
        n_levels: usize,
        scoring: Scoring,
    ) -> Result<()> {
        let g = self.gpu.clone();
        let c = &self.model.config;
        let plan = &mut self.plans[pi];
        let key = (batch, n_levels, scoring);
        if plan.anomaly.as_ref().is_some_and(|a| a.key == key) {
            return Ok(());
        }
        let (steps, dx, m) = (plan.steps, c.feature_dim(), c.n_modalities());
        let clean = (batch * steps * dx * 4) as u64;
        g.check_size(&format!("anomaly scores of {batch} windows"), clean)?;
        let terms = (n_levels * batch * steps * m * 4) as u64;
        g.check_size(
            &format!("{n_levels} anomaly levels of {batch} windows"),
            terms,
        )?;
        let params = g.params(&JobParams::default());
        let levels = g.scratch("anomaly levels", 2 * n_levels);
        let x0 = g.scratch("x0", batch * steps * dx);
        let eps = g.scratch("eps", batch * steps * dx);
        let contrib = g.scratch("contrib", n_levels * batch * steps * m);
        let score = g.scratch("score", batch * steps * m);
        let windows = plan.batch;
        let noise = g.dispatch_threads(
            NOISE,
            &params,
            &[
                &self.abar,
                &levels,
                &self.featmod,
                &x0,
                &eps,
                &plan.x,
                &plan.cond,
            ],
            windows * steps * dx,
        );
        let kl_args = [
            &self.abar,
            &levels,
            &self.spans,
            &plan.x,
            &plan.out,
            &eps,
            &contrib,
            &score,
        ];
        let per_window = if scoring.is_sweep() { 1 } else { steps * m };
        let kl = g.dispatch_threads(KL, &params, &kl_args, windows * per_window);
        let accumulate = g.dispatch_threads(ACCUMULATE, &params, &kl_args, batch * steps * m);
        plan.anomaly = Some(AnomalyRes {
            key,
            params,
            levels,
            x0,
            eps,
            readback: g.staging((batch * steps * m * 4) as u64),
            score,
            noise,
            kl,
            accumulate,
        });
        Ok(())
    }

    pub(super) fn anomaly_gpu(
        &mut self,
        x: &[f32],
        batch: usize,
        steps: usize,
        noise: Option<&[f32]>,
        opts: &AnomalyOptions,
    ) -> Result<AnomalyScores> {
        let c = self.model.config.clone();
        let (m, k) = (c.n_modalities(), c.levels);
        self.check_inputs(x, None, batch, steps)?;
        opts.validate(k)?;
        if let Some(n) = noise {
            ensure!(
                n.len() == x.len(),
                "noise has {} values, expected {}",
                n.len(),
                x.len()
            );
            ensure!(
                opts.samples == 1,
                "given noise is one sample; --samples must be 1 with it"
            );
        }
        let n_levels = opts.levels.len();
        let (jobs, windows) = if opts.scoring.is_sweep() {
            let jobs = batch * n_levels * steps * m;
            (jobs, jobs.min(SWEEP_CHUNK))
        } else {
            (batch * n_levels, batch * n_levels)
        };
        let pi = self.plan(windows, steps)?;
        self.ensure_anomaly_res(pi, batch, n_levels, opts.scoring)?;
        let g = self.gpu.clone();
        let plan = &self.plans[pi];
        let res = plan
            .anomaly
            .as_ref()
            .expect("anomaly resources were just made");
        // Every entry of every window is a condition at the level matrix
        // the noise kernel writes into `cond`.
        g.queue.write_buffer(
            &plan.codes,
            0,
            bytemuck::cast_slice(&vec![0u32; windows * steps * m]),
        );
        g.queue.write_buffer(
            &plan.step_table,
            0,
            bytemuck::bytes_of(&StepCoeffs::default()),
        );
        g.queue.write_buffer(&res.x0, 0, bytemuck::cast_slice(x));
        g.queue.write_buffer(
            &res.score,
            0,
            bytemuck::cast_slice(&vec![0f32; batch * steps * m]),
        );
        let norm = 1.0 / (n_levels * opts.samples) as f64;
        let weighted: Vec<(u32, f32)> = opts
            .levels
            .iter()
            .map(|&i| {
                let w = kl_weight(&self.model.schedule, i) * norm;
                (i as u32, w as f32)
            })
            .collect();
        g.queue.write_buffer(
            &res.levels,
            0,
            bytemuck::cast_slice(&level_table(&weighted)),
        );
        let params = |job0: usize| {
            let chunk = Jobs {
                windows,
                batch,
                scoring: opts.scoring,
                job0,
                jobs,
            };
            JobParams::new(&c, steps, chunk, n_levels)
        };
        let mut rng = Rng::new(opts.seed);
        let mut encode = Duration::ZERO;
        for _ in 0..opts.samples {
            let drawn;
            let eps = match noise {
                Some(n) => n,
                None => {
                    drawn = rng.normals(x.len());
                    &drawn[..]
                }
            };
            g.queue.write_buffer(&res.eps, 0, bytemuck::cast_slice(eps));
            // One submission per chunk: the chunk's first job goes in through
            // a queue write, which the queue orders before that submission.
            for job0 in (0..jobs).step_by(windows) {
                g.write_params(&res.params, &params(job0));
                let t0 = Instant::now();
                let mut enc = g.encoder();
                {
                    let mut pass = enc.begin_compute_pass(&Default::default());
                    g.record(&mut pass, std::slice::from_ref(&res.noise), 0);
                    g.record(&mut pass, &plan.forward, 0);
                    g.record(&mut pass, std::slice::from_ref(&res.kl), 0);
                }
                encode += t0.elapsed();
                g.queue.submit([enc.finish()]);
            }
            let mut enc = g.encoder();
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                g.record(&mut pass, std::slice::from_ref(&res.accumulate), 0);
            }
            g.queue.submit([enc.finish()]);
        }
        self.last_encode = encode;
        let score = self.read_f32(g.encoder(), &res.score, &res.readback, batch * steps * m)?;
        let argmax = crate::anomaly::localise(&score, steps, m);
        Ok(AnomalyScores {
            batch,
            steps,
            modalities: m,
            score,
            argmax,
        })
    }
}
