//! The denoiser on the GPU. Weights, the level-embedding table, the schedule
//! and the column maps are uploaded once per model. Every (batch, window)
//! shape gets a `Plan`: its activation buffers, parameter blocks and bind
//! groups, made once and kept in a small pool, so a call only writes its
//! inputs, records pre-built dispatches and reads the result back. What one
//! forward records (a denoiser, fused or not, or an FDP model) is `net.rs`;
//! sampling and the anomaly sweep here are the same for every kind.

use super::net::{Io, Net};
use super::{Dispatch, Gpu, KernelId, MAX_STEPS};
use crate::anomaly::{kl_weight, AnomalyOptions, AnomalyScores, Scoring};
use crate::backend::{Engine, Forward};
use crate::config::{Config, Prediction};
use crate::error::Result;
use crate::fdp::{AnyModel, Fdp};
use crate::level::{Block, Blocks};
use crate::model::Denoiser;
use crate::rng::Rng;
use crate::sampler::{DdimStep, SampleOptions};
use crate::schedule::Schedule;
use crate::{bail, ensure};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Shapes kept in the plan pool; a sampling loop and an anomaly sweep of
/// one model use two or three.
const POOL: usize = 4;

/// Windows per forward in the anomaly sweep (as the CPU path's chunks).
const SWEEP_CHUNK: usize = 1024;

pub(crate) fn prediction_code(p: Prediction) -> u32 {
    match p {
        Prediction::Epsilon => 0,
        Prediction::VPrediction => 1,
        Prediction::Sample => 2,
    }
}

/// The modality of every feature of x.
pub(crate) fn feature_modality(cfg: &Config) -> Vec<u32> {
    cfg.spans()
        .iter()
        .enumerate()
        .flat_map(|(m, s)| s.clone().map(move |_| m as u32))
        .collect()
}

/// (feature offset, d_m) per modality.
pub(crate) fn span_table(cfg: &Config) -> Vec<[u32; 2]> {
    cfg.spans()
        .iter()
        .map(|s| [s.start as u32, s.len() as u32])
        .collect()
}

/// The `Step` record of `assemble.wgsl` and `ddim.wgsl`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepCoeffs {
    /// The level targets are fed at (k).
    pub target_level: u32,
    /// Where this step's z starts in the z buffer.
    pub z_off: u32,
    pub sqrt_a: f32,
    pub sqrt_1ma: f32,
    pub c_x0: f32,
    pub c_eps: f32,
    pub sigma: f32,
}

impl StepCoeffs {
    /// The DDIM step from level `from` to `to`, computed in f64 exactly as
    /// `sampler::sample` does, so both paths use the same f32 coefficients.
    pub fn ddim(s: &Schedule, from: usize, to: usize, eta: f32, min_sigma: f32) -> StepCoeffs {
        let DdimStep {
            here,
            c_x0,
            c_eps,
            sigma,
        } = DdimStep::new(s, from, to, eta, min_sigma);
        StepCoeffs {
            target_level: from as u32,
            z_off: 0,
            sqrt_a: here.sqrt_a,
            sqrt_1ma: here.sqrt_1ma,
            c_x0,
            c_eps,
            sigma,
        }
    }

    pub(crate) fn words(&self) -> [u32; 12] {
        let f = |v: f32| v.to_bits();
        [
            self.target_level,
            self.z_off,
            0,
            0,
            f(self.sqrt_a),
            f(self.sqrt_1ma),
            f(self.c_x0),
            f(self.c_eps),
            f(self.sigma),
            0,
            0,
            0,
        ]
    }
}

/// Buffers and dispatches of one (batch, window) shape.
struct Plan {
    batch: usize,
    steps: usize,
    /// The input (forward), the state being denoised (sample) or the
    /// corrupted windows (anomaly), `[B, T, D]`.
    x: wgpu::Buffer,
    codes: wgpu::Buffer,
    cond: wgpu::Buffer,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
    /// One `Step` record per sampling step (K + 1 slots), dynamic offsets.
    step_table: wgpu::Buffer,
    /// Assembly, embed, blocks, head: the dispatches of one forward.
    forward: Vec<Dispatch>,
    sample: Option<SampleRes>,
    anomaly: Option<AnomalyRes>,
}

/// What sampling adds to a plan: the DDIM parameters and z.
struct SampleRes {
    params: wgpu::Buffer,
    z: wgpu::Buffer,
    z_floats: usize,
    ddim: Dispatch,
}

/// What the anomaly score adds to a plan whose windows are the corruptions.
struct AnomalyRes {
    key: (usize, usize, Scoring),
    params: wgpu::Buffer,
    levels: wgpu::Buffer,
    x0: wgpu::Buffer,
    eps: wgpu::Buffer,
    score: wgpu::Buffer,
    readback: wgpu::Buffer,
    noise: Dispatch,
    kl: Dispatch,
    accumulate: Dispatch,
}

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

    /// Dispatches in one denoising step (a forward plus the DDIM update).
    pub fn dispatches_per_step(&self) -> usize {
        self.net.dispatches(&self.model) + 1
    }

    /// Host time spent recording commands in the last call (not waiting).
    pub fn last_encode_time(&self) -> Duration {
        self.last_encode
    }

    /// The plan of a shape, built on first use and moved to the front.
    fn plan(&mut self, batch: usize, steps: usize) -> Result<usize> {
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
        let forward = self.net.record(g, &self.model, &io, batch, steps)?;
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
            sample: None,
            anomaly: None,
        })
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

    fn ensure_sample_res(&mut self, pi: usize, z_floats: usize) {
        let g = self.gpu.clone();
        let plan = &mut self.plans[pi];
        if plan.sample.as_ref().is_some_and(|s| s.z_floats >= z_floats) {
            return;
        }
        let n = plan.batch * plan.steps * self.model.config.feature_dim();
        let params = g.uniform("ddim", &[0; 8]);
        let z = g.scratch("z", z_floats);
        let ddim = g.dispatch_threads(
            KernelId::Ddim,
            &[
                &params,
                &plan.step_table,
                &self.featmod,
                &plan.codes,
                &plan.out,
                &z,
                &plan.x,
            ],
            n,
        );
        plan.sample = Some(SampleRes {
            params,
            z,
            z_floats,
            ddim,
        });
    }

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
        let params = g.uniform("anomaly", &[0; 12]);
        let levels = g.scratch("anomaly levels", 2 * n_levels);
        let x0 = g.scratch("x0", batch * steps * dx);
        let eps = g.scratch("eps", batch * steps * dx);
        let contrib = g.scratch("contrib", n_levels * batch * steps * m);
        let score = g.scratch("score", batch * steps * m);
        let windows = plan.batch;
        let noise = g.dispatch_threads(
            KernelId::Noise,
            &[
                &params,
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
            &params,
            &self.abar,
            &levels,
            &self.spans,
            &plan.x,
            &plan.out,
            &eps,
            &contrib,
            &score,
        ];
        let per_window = match scoring {
            Scoring::Sweep => 1,
            Scoring::Global => steps * m,
        };
        let kl = g.dispatch_threads(KernelId::Kl, &kl_args, windows * per_window);
        let accumulate = g.dispatch_threads(KernelId::Accumulate, &kl_args, batch * steps * m);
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

    fn anomaly_gpu(
        &mut self,
        x: &[f32],
        batch: usize,
        steps: usize,
        noise: Option<&[f32]>,
        opts: &AnomalyOptions,
    ) -> Result<AnomalyScores> {
        let c = self.model.config.clone();
        let (dx, m, k) = (c.feature_dim(), c.n_modalities(), c.levels);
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
        let (jobs, windows) = match opts.scoring {
            Scoring::Sweep => {
                let jobs = batch * n_levels * steps * m;
                (jobs, jobs.min(SWEEP_CHUNK))
            }
            Scoring::Global => (batch * n_levels, batch * n_levels),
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
            bytemuck::cast_slice(&StepCoeffs::default().words()),
        );
        g.queue.write_buffer(&res.x0, 0, bytemuck::cast_slice(x));
        g.queue.write_buffer(
            &res.score,
            0,
            bytemuck::cast_slice(&vec![0f32; batch * steps * m]),
        );
        let norm = 1.0 / (n_levels * opts.samples) as f64;
        let lv: Vec<u32> = opts
            .levels
            .iter()
            .flat_map(|&i| {
                [
                    i as u32,
                    ((kl_weight(&self.model.schedule, i) * norm) as f32).to_bits(),
                ]
            })
            .collect();
        g.queue
            .write_buffer(&res.levels, 0, bytemuck::cast_slice(&lv));
        let mode = match opts.scoring {
            Scoring::Sweep => 0,
            Scoring::Global => 1,
        };
        let params = |job0: usize| -> [u32; 12] {
            [
                windows as u32,
                steps as u32,
                dx as u32,
                m as u32,
                batch as u32,
                mode,
                job0 as u32,
                jobs as u32,
                prediction_code(c.prediction()),
                n_levels as u32,
                0,
                0,
            ]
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
                g.queue
                    .write_buffer(&res.params, 0, bytemuck::cast_slice(&params(job0)));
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

    fn sample_gpu(
        &mut self,
        x: &[f32],
        blocks: &Blocks,
        noise: Option<&[f32]>,
        opts: &SampleOptions,
    ) -> Result<Vec<f32>> {
        let c = self.model.config.clone();
        let schedule = self.model.schedule.clone();
        let (batch, steps) = (blocks.batch, blocks.steps);
        let (dx, m) = (c.feature_dim(), c.n_modalities());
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
        crate::fusion::check_blocks(&self.model.layout, &c, blocks)?;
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
        let clip = opts.clip.unwrap_or(0.0);
        let ddim_params = [
            n as u32,
            dx as u32,
            m as u32,
            prediction_code(c.prediction()),
            opts.clip.is_some() as u32,
            clip.to_bits(),
            0,
            0,
        ];
        g.queue
            .write_buffer(&res.params, 0, bytemuck::cast_slice(&ddim_params));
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
        let mut table = vec![0u32; coeffs.len() * (g.step_stride as usize / 4)];
        for (j, s) in coeffs.iter().enumerate() {
            let at = j * g.step_stride as usize / 4;
            table[at..at + 12].copy_from_slice(&s.words());
        }
        g.queue
            .write_buffer(&plan.step_table, 0, bytemuck::cast_slice(&table));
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
                for j in range {
                    g.record(&mut pass, &plan.forward, j as u32);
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
            bytemuck::cast_slice(&StepCoeffs::default().words()),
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
