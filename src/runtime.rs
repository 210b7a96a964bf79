//! The streaming policy runtime: load a checkpoint (and tokenizer) once, feed
//! observations one control step at a time, and get actions back. A rolling
//! history (its length chosen at run time) conditions a policy-mode sample of
//! an action chunk; a configurable number of its actions is executed before
//! replanning (receding horizon). A missing sensor becomes a discard block;
//! each point cloud is encoded once and its latent kept in the history.
//!
//! Window convention (the dataset's): row t holds the observations of step t
//! and the action taken after them. With h history rows the last one is the
//! current step, so its action is not known yet: it is a target, as are the
//! f future actions. The plan yields f + 1 actions, the first for now.

use crate::backend::Engine;
use crate::config::{Config, Prediction, Role};
use crate::device::{self, DeviceChoice};
use crate::error::Result;
use crate::level::{Block, Blocks, Mode, ModeSpec};
use crate::model::Denoiser;
use crate::rng::Rng;
use crate::sampler::SampleOptions;
use crate::tokenizer::Encoders;
use crate::{bail, ensure};
use std::collections::VecDeque;
use std::time::Instant;

/// What one sensor gave at a control step.
#[derive(Clone, Debug, PartialEq)]
pub enum Reading {
    /// Feature values in raw units (`d_m` of them).
    Features(Vec<f32>),
    /// Raw xyz points `[N, 3]`: taken relative to the pose reading of this
    /// step first when the modality is `relative_to` one, then encoded by the
    /// tokenizer into the modality's latent (a model trained on raw xyz
    /// takes them as they are).
    Points(Vec<f32>),
    /// A camera frame C × H × W (bytes / 255, depth in metres): encoded by
    /// the image tokenizer into the modality's latent (a model trained on
    /// raw frames takes it as it is).
    Frame(Vec<f32>),
    /// Nothing this step (sensor down or dropped): the entry is discarded.
    Missing,
}

#[derive(Clone, Debug, PartialEq)]
pub struct RuntimeOptions {
    /// History rows h (current step included); fewer are used until the episode has them.
    /// The default, 1, conditions each plan on the current observation only:
    /// on the task, a world-frame policy trained on unclipped windows inserted
    /// 77% against 70% with h = 2 (250 episodes each), and lost nothing under
    /// point cloud noise (docs/benchmarks.md, "History and chunking").
    pub history: usize,
    /// Future action rows f beyond the current step.
    pub future: usize,
    /// Actions executed from each plan before replanning (1..=f+1); by
    /// default `EXECUTE_S` of them at the model's rate (`execute_for`).
    pub execute: usize,
    /// DDIM steps per plan.
    pub steps: usize,
    /// η of the plans' DDIM steps (0: deterministic given the initial noise).
    pub eta: f32,
    /// A floor under each DDIM step's σ (0: none); a DPPO-fine-tuned model
    /// is run with the floor it was tuned with (`forcing task dppo`).
    pub min_sigma: f32,
    /// Seed of the first plan; plan i uses seed + i.
    pub seed: u64,
    /// Modalities fed as conditions at a positive level instead of 0 (SPEC
    /// §4: the model is told the value is noisy and leans on it less). Each
    /// reading is noised to its level first, as training noised every entry
    /// it labelled with a level.
    pub noisy: Vec<(String, usize)>,
    /// Normalised observations are clipped to ±clip training stds. A policy
    /// that drives into states its demonstrations never reached (pressing
    /// far harder than the expert ever did) otherwise feeds the model
    /// readings tens of stds out, and its actions turn to noise. Use the
    /// bound the model was trained with (`forcing train --obs-clip`).
    pub clip: Option<f32>,
}

/// Seconds of each plan executed before the next, by default: two steps at
/// the insertion task's 10 Hz, where the defaults were chosen, and on
/// pick-and-place at 50 Hz all 8 planned steps, which placed 73% of 400
/// fresh episodes against 71% with 2 (docs/benchmarks.md).
pub const EXECUTE_S: f64 = 0.2;

/// The observation clip of the runtime and of training, by default
/// (docs/benchmarks.md, docs/training.md).
pub const OBS_CLIP: f32 = 3.0;

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions {
            history: 1,
            future: 7,
            execute: 2,
            steps: 20,
            eta: 0.0,
            min_sigma: 0.0,
            seed: 0,
            noisy: Vec::new(),
            clip: Some(OBS_CLIP),
        }
    }
}

impl RuntimeOptions {
    /// The defaults, executing `execute_for` actions a plan at the rate
    /// the model records and planning with the sampler it records (a
    /// DPPO-tuned model's η and σ floor, `Config::sampling`).
    pub fn for_model(cfg: &Config) -> Result<RuntimeOptions> {
        let mut d = RuntimeOptions::default();
        d.execute = RuntimeOptions::execute_for(cfg, d.future)?;
        Ok(match cfg.sampling()? {
            Some(s) => RuntimeOptions {
                eta: s.eta,
                min_sigma: s.min_sigma,
                ..d
            },
            None => d,
        })
    }

    /// The actions a plan of `future` rows executes by default for `cfg`'s
    /// model: `EXECUTE_S` at the rate it records (`Config::rate_hz`), at
    /// least 1 and at most the plan's `future + 1`; 2 (the default) for a
    /// model that records no rate.
    pub fn execute_for(cfg: &Config, future: usize) -> Result<usize> {
        Ok(match cfg.rate_hz()? {
            Some(r) => ((EXECUTE_S * r).round() as usize).clamp(1, future + 1),
            None => RuntimeOptions::default().execute,
        })
    }
}

/// Plan latency percentiles in milliseconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Latency {
    pub plans: usize,
    pub p50: f64,
    pub p99: f64,
}

/// One step of history: normalised features and which modalities were present.
struct Row {
    x: Vec<f32>,
    present: Vec<bool>,
    /// The action executed at this step (normalised), once known.
    action: Option<Vec<f32>>,
}

/// What a policy knows between plans, apart from the model that plans: the
/// rolling history of normalised observations, the actions still queued
/// from the last plan, and how many plans it made. `PolicyRuntime` pairs it
/// with an engine; a batched driver (`dppo::rollout`) gives many of them one
/// engine and samples all their plans in one batch.
pub struct History {
    model: Denoiser,
    encoders: Encoders,
    opts: RuntimeOptions,
    action: usize,
    /// `opts.noisy` resolved: the condition level of each modality.
    cond_level: Vec<u32>,
    rows: VecDeque<Row>,
    queue: VecDeque<Vec<f32>>,
    plans: u64,
}

pub struct PolicyRuntime {
    engine: Box<dyn Engine>,
    history: History,
    latencies: Vec<f64>,
}

impl PolicyRuntime {
    pub fn new(
        model: Denoiser,
        encoders: impl Into<Encoders>,
        device: DeviceChoice,
        opts: RuntimeOptions,
    ) -> Result<PolicyRuntime> {
        let engine = device::open(model.clone(), device)?;
        Self::with_engine(model, engine, encoders, opts)
    }

    /// A runtime over any engine (an FDP model, a baseline wrapper); `model`
    /// describes its inputs and outputs (config, statistics, schedule).
    pub fn with_engine(
        model: Denoiser,
        engine: Box<dyn Engine>,
        encoders: impl Into<Encoders>,
        opts: RuntimeOptions,
    ) -> Result<PolicyRuntime> {
        Ok(PolicyRuntime {
            engine,
            history: History::new(model, encoders, opts)?,
            latencies: Vec::new(),
        })
    }

    /// The encoders the runtime reads clouds and frames through.
    pub fn encoders(&self) -> &Encoders {
        self.history.encoders()
    }

    pub fn device_name(&self) -> String {
        self.engine.device_name()
    }

    /// Starts a new episode: history and pending actions are dropped.
    pub fn reset(&mut self) {
        self.history.reset();
    }

    /// Feeds the observations of the current control step, one reading per
    /// modality in config order (the action's reading is ignored).
    pub fn observe(&mut self, readings: &[Reading]) -> Result<()> {
        self.history.observe(readings)
    }

    /// Feeds the observations of the current control step by modality
    /// name: a modality without a reading is a missing sensor, an unknown
    /// name or one given twice is refused.
    pub fn observe_named(&mut self, readings: &[(&str, Reading)]) -> Result<()> {
        self.history.observe_named(readings)
    }

    /// The action for the current step (raw units), replanning when the
    /// executed part of the last plan is used up.
    pub fn act(&mut self) -> Result<Vec<f32>> {
        self.history.check_act()?;
        if self.history.needs_plan() {
            let prediction = self.engine.model().config.prediction();
            let (x, plan, opts) = self.history.plan_window(prediction)?;
            let start = Instant::now();
            let out = self.engine.sample(&x, &plan, None, &opts)?;
            self.latencies.push(start.elapsed().as_secs_f64() * 1e3);
            self.history.accept_plan(&out);
        }
        Ok(self.history.pop_action())
    }

    pub fn latency(&self) -> Latency {
        percentiles(&self.latencies)
    }

    /// The plan times so far (ms), leaving none behind.
    pub fn take_latencies(&mut self) -> Vec<f64> {
        std::mem::take(&mut self.latencies)
    }
}

impl History {
    /// The encoders observations are read through.
    pub fn encoders(&self) -> &Encoders {
        &self.encoders
    }

    /// `model` describes the planner's inputs and outputs (config,
    /// statistics, schedule); the options are checked against it.
    pub fn new(
        model: Denoiser,
        encoders: impl Into<Encoders>,
        opts: RuntimeOptions,
    ) -> Result<History> {
        let c = &model.config;
        let action = match c.modalities.iter().position(|m| m.role == Role::Action) {
            Some(a) => a,
            None => bail!("the model has no action modality, so it cannot act as a policy"),
        };
        ensure!(
            c.modalities
                .iter()
                .filter(|m| m.role == Role::Action)
                .count()
                == 1,
            "the runtime drives one action modality; the model has several"
        );
        ensure!(
            opts.history >= 1,
            "history must be at least 1 (the current step)"
        );
        ensure!(
            opts.history + opts.future <= c.max_len,
            "history {} + future {} exceeds the model's max_len {}",
            opts.history,
            opts.future,
            c.max_len
        );
        ensure!(
            (1..=opts.future + 1).contains(&opts.execute),
            "execute must be between 1 and future + 1 = {}",
            opts.future + 1
        );
        model.schedule.trailing_steps(opts.steps)?;
        crate::sampler::check_noise(&SampleOptions {
            eta: opts.eta,
            min_sigma: opts.min_sigma,
            ..SampleOptions::defaults(c.prediction(), opts.steps)
        })?;
        if let Some(clip) = opts.clip {
            ensure!(
                clip.is_finite() && clip > 0.0,
                "the observation clip must be positive, not {clip}"
            );
        }
        let mut cond_level = vec![0; c.n_modalities()];
        for (name, level) in &opts.noisy {
            ensure!(
                *level <= c.levels,
                "noisy level {level} of '{name}' is outside 0..={}",
                c.levels
            );
            cond_level[c.modality_index(name)?] = *level as u32;
        }
        Ok(History {
            model,
            encoders: encoders.into(),
            opts,
            action,
            cond_level,
            rows: VecDeque::new(),
            queue: VecDeque::new(),
            plans: 0,
        })
    }

    /// Starts a new episode: history and pending actions are dropped.
    pub fn reset(&mut self) {
        self.rows.clear();
        self.queue.clear();
    }

    /// Feeds the observations of the current control step, one reading per
    /// modality in config order (the action's reading is ignored).
    pub fn observe(&mut self, readings: &[Reading]) -> Result<()> {
        let c = &self.model.config;
        ensure!(
            readings.len() == c.n_modalities(),
            "observation has {} readings, the model has {} modalities",
            readings.len(),
            c.n_modalities()
        );
        let mut x = vec![0.0f32; c.feature_dim()];
        let mut present = vec![false; c.n_modalities()];
        for (m, (r, span)) in readings.iter().zip(c.spans()).enumerate() {
            if m == self.action {
                continue;
            }
            let name = &c.modalities[m].name;
            let values = match r {
                Reading::Missing => continue,
                Reading::Features(v) => {
                    ensure!(
                        v.len() == span.len(),
                        "modality '{name}': {} values, expected {}",
                        v.len(),
                        span.len()
                    );
                    v.clone()
                }
                Reading::Points(p) => {
                    ensure!(
                        p.len() % 3 == 0 && !p.is_empty(),
                        "modality '{name}': points are not x y z triples"
                    );
                    let mut p = match &c.modalities[m].bounds {
                        // Cropped as the dataset reader cropped the training clouds.
                        Some(b) => match crate::data::frame::crop(p, b, p.len() / 3) {
                            Some(kept) => kept,
                            None => bail!("modality '{name}': no point inside the bounds {b:?}"),
                        },
                        None => p.clone(),
                    };
                    if let Some(r) = &c.modalities[m].relative_to {
                        // A cloud cannot be placed relative to a pose that is
                        // missing this step: it is discarded with it.
                        match &readings[c.modality_index(r)?] {
                            Reading::Features(origin) if origin.len() >= 3 => {
                                let axes = c.modalities[m].relative_axes;
                                crate::data::frame::relative_to(&mut p, origin, axes)
                            }
                            Reading::Missing => continue,
                            _ => bail!("modality '{name}' is relative_to '{r}', whose reading is not a position (x y z features)"),
                        }
                    }
                    match &self.encoders.cloud {
                        // Raw xyz features: a model trained without a tokenizer.
                        _ if p.len() == span.len() => p,
                        Some(tok) => {
                            let z = tok.encode(&p, 1, p.len() / 3)?;
                            ensure!(
                                z.len() == span.len(),
                                "modality '{name}': the tokenizer gives {} latents, the model expects {}",
                                z.len(),
                                span.len()
                            );
                            z
                        }
                        None => bail!("modality '{name}': point clouds need a tokenizer"),
                    }
                }
                Reading::Frame(f) => match &self.encoders.image {
                    // A model trained on raw frames.
                    _ if f.len() == span.len() => f.clone(),
                    Some(tok) => {
                        let t = &tok.config;
                        ensure!(
                            f.len() == t.frame_dim(),
                            "modality '{name}': a frame of {} values; the image tokenizer reads {} × {} × {} = {}",
                            f.len(),
                            t.channels,
                            t.height,
                            t.width,
                            t.frame_dim()
                        );
                        let z = tok.encode(f, 1)?;
                        ensure!(
                            z.len() == span.len(),
                            "modality '{name}': the image tokenizer gives {} latents, the model expects {}",
                            z.len(),
                            span.len()
                        );
                        z
                    }
                    None => bail!(
                        "modality '{name}': a frame of {} values, the model expects {} (an image tokenizer's latents: pass the tokenizer)",
                        f.len(),
                        span.len()
                    ),
                },
            };
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                bail!("modality '{name}': value {i} is not finite");
            }
            x[span.clone()].copy_from_slice(&values);
            present[m] = true;
        }
        // Normalise the present entries; absent ones stay 0 and are discarded.
        let mut norm = x.clone();
        self.model.stats.normalize(&mut norm);
        for (m, span) in c.spans().into_iter().enumerate() {
            if !present[m] {
                norm[span].fill(0.0);
            }
        }
        if let Some(clip) = self.opts.clip {
            crate::prepare::clip_observations(c, &mut norm, clip);
        }
        self.rows.push_back(Row {
            x: norm,
            present,
            action: None,
        });
        while self.rows.len() > self.opts.history {
            self.rows.pop_front();
        }
        Ok(())
    }

    /// Feeds the observations of the current control step by modality
    /// name (see `PolicyRuntime::observe_named`).
    pub fn observe_named(&mut self, readings: &[(&str, Reading)]) -> Result<()> {
        let c = &self.model.config;
        let mut by_index = vec![Reading::Missing; c.n_modalities()];
        let mut given = vec![false; c.n_modalities()];
        for (name, r) in readings {
            let m = c.modality_index(name)?;
            ensure!(!given[m], "modality '{name}' is given twice");
            given[m] = true;
            by_index[m] = r.clone();
        }
        self.observe(&by_index)
    }

    /// Refuses an action before an observation or a second one for the same.
    fn check_act(&self) -> Result<()> {
        ensure!(!self.rows.is_empty(), "act called before any observation");
        ensure!(
            self.rows.back().is_some_and(|r| r.action.is_none()),
            "act called twice for one observation"
        );
        Ok(())
    }

    /// Whether the executed part of the last plan is used up.
    pub fn needs_plan(&self) -> bool {
        self.queue.is_empty()
    }

    /// The next queued action in raw units, recorded as the current step's.
    /// Call after `accept_plan` when `needs_plan` said so.
    pub fn pop_action(&mut self) -> Vec<f32> {
        let a = self
            .queue
            .pop_front()
            .expect("a plan yields at least one action");
        self.rows.back_mut().expect("observed before").action = Some(a.clone());
        let span = self.model.config.span(self.action);
        let mut raw = a;
        for ((v, m), s) in raw
            .iter_mut()
            .zip(&self.model.stats.mean[span.clone()])
            .zip(&self.model.stats.std[span])
        {
            *v = *v * s + m;
        }
        raw
    }

    /// The window of the next plan (`[1, T, D]`, normalised), its blocks and
    /// the sampling options: the policy mode over the history and the future.
    /// `prediction` is what the planning engine answers with, which sets the
    /// default clip (a baseline wrapper answers as an epsilon model).
    pub fn plan_window(&self, prediction: Prediction) -> Result<(Vec<f32>, Blocks, SampleOptions)> {
        let c = &self.model.config;
        let (h, f) = (self.rows.len(), self.opts.future);
        let t_len = h + f;
        let dx = c.feature_dim();
        let m_count = c.n_modalities();
        let mut plan: Blocks = ModeSpec::new(Mode::Policy, h, f).plan(c)?;
        let mut x = vec![0.0f32; t_len * dx];
        let a_span = c.span(self.action);
        for (t, row) in self.rows.iter().enumerate() {
            x[t * dx..(t + 1) * dx].copy_from_slice(&row.x);
            for m in 0..m_count {
                let b = &mut plan.block[t * m_count + m];
                if m == self.action {
                    match &row.action {
                        Some(a) => x[t * dx + a_span.start..t * dx + a_span.end].copy_from_slice(a),
                        None => *b = Block::Target,
                    }
                } else if *b == Block::Condition && !row.present[m] {
                    *b = Block::Discard;
                }
            }
        }
        self.noise_conditions(&mut x, &mut plan);
        let opts = SampleOptions {
            seed: self.opts.seed.wrapping_add(self.plans),
            eta: self.opts.eta,
            min_sigma: self.opts.min_sigma,
            ..SampleOptions::defaults(prediction, self.opts.steps)
        };
        Ok((x, plan, opts))
    }

    /// Queues the executed actions of a plan sampled from `plan_window`.
    pub fn accept_plan(&mut self, out: &[f32]) {
        let c = &self.model.config;
        let (h, dx, a_span) = (self.rows.len(), c.feature_dim(), c.span(self.action));
        self.plans += 1;
        for t in (h - 1)..(h - 1 + self.opts.execute) {
            self.queue
                .push_back(out[t * dx + a_span.start..t * dx + a_span.end].to_vec());
        }
    }

    /// Takes the `noisy` modalities' condition entries to their level as
    /// training did, `sqrt(abar)·x + sqrt(1 − abar)·ε`: a clean value under a
    /// high level's label is a value the model has never seen.
    fn noise_conditions(&self, x: &mut [f32], plan: &mut Blocks) {
        let c = &self.model.config;
        let m_count = c.n_modalities();
        let spans = c.spans();
        let mut rng = Rng::new(self.opts.seed.wrapping_add(self.plans) ^ 0x004E_015E);
        for t in 0..plan.steps {
            for (m, span) in spans.iter().enumerate() {
                let e = t * m_count + m;
                let k = self.cond_level[m] as usize;
                if plan.block[e] != Block::Condition || k == 0 {
                    continue;
                }
                plan.cond_level[e] = k as u32;
                let ab = self.model.schedule.abar(k);
                let row = &mut x[t * c.feature_dim()..(t + 1) * c.feature_dim()];
                for v in &mut row[span.clone()] {
                    *v = (ab.sqrt() * *v as f64 + (1.0 - ab).sqrt() * rng.normal()) as f32;
                }
            }
        }
    }
}

/// p50 and p99 (nearest rank) of plan times.
pub fn percentiles(ms: &[f64]) -> Latency {
    if ms.is_empty() {
        return Latency {
            plans: 0,
            p50: 0.0,
            p99: 0.0,
        };
    }
    let mut v = ms.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Latency {
        plans: v.len(),
        p50: rank(0.5),
        p99: rank(0.99),
    }
}
