//! DPPO (Ren et al. 2024, "Diffusion Policy Policy Optimization"): the
//! policy fine-tuned on the simulator's outcome instead of the expert's
//! actions. Each plan is sampled as a chain of Gaussian DDIM steps
//! (`chain`), episodes run in lockstep batches (`rollout`), every rollout of
//! a scene is compared with the others of the same scene (`update::
//! advantages`), and PPO's clipped surrogate moves the weights (`update`).
//! docs/dppo.md has the recipe and what it measured.

pub mod chain;
pub mod rollout;
pub mod update;

use crate::config::Sampling;
use crate::device::{self, DeviceChoice};
use crate::ensure;
use crate::error::Result;
use crate::model::Denoiser;
use crate::runtime::RuntimeOptions;
use crate::sampler::SampleOptions;
use crate::task::generate::episode_seeds;
use crate::task::sim::SimOptions;
use crate::tokenizer::Encoders;
use chain::Steps;
use std::time::Instant;
use update::{advantages, Credit, Learner, PpoConfig, UpdateStats};

/// A fine-tuning run.
#[derive(Clone, Debug, PartialEq)]
pub struct DppoRun {
    pub iterations: usize,
    /// Scenes per iteration, each rolled out `group` times.
    pub scenes: usize,
    pub group: usize,
    /// Scenes and plan noise are drawn from it (keep it apart from the
    /// evaluation's seeds).
    pub seed: u64,
    /// How the policy plans; `eta` and `min_sigma` make every step Gaussian.
    pub runtime: RuntimeOptions,
    pub sim: SimOptions,
    pub ppo: PpoConfig,
    pub credit: Credit,
}

/// One iteration's rollouts and update.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Iteration {
    /// 1-based.
    pub iteration: usize,
    pub episodes: usize,
    pub successes: usize,
    pub mean_steps: f64,
    pub update: UpdateStats,
    /// Wall time of the rollouts and of the update.
    pub rollout_s: f64,
    pub update_s: f64,
}

/// Tunes `model` for `run.iterations` iterations; `after` sees each
/// iteration and the weights it left (to save them, to log). The tuned
/// model records the sampler it was tuned with (`Config::sampling`), so
/// the runtime plans with it by default.
pub fn finetune(
    model: Denoiser,
    enc: &Encoders,
    device: DeviceChoice,
    run: &DppoRun,
    mut after: impl FnMut(&Iteration, &Denoiser) -> Result<()>,
) -> Result<Denoiser> {
    ensure!(run.iterations >= 1, "--iterations must be at least 1");
    ensure!(run.scenes >= 1, "--scenes must be at least 1");
    ensure!(
        run.group >= 2,
        "--group must be at least 2: advantages compare rollouts of one scene"
    );
    if let Credit::Shaped { gamma } = run.credit {
        ensure!(
            gamma > 0.0 && gamma <= 1.0,
            "--gamma must be in (0, 1], got {gamma}"
        );
    }
    let prediction = model.config.prediction();
    let steps = Steps::new(
        &model.schedule,
        prediction,
        &SampleOptions {
            eta: run.runtime.eta,
            min_sigma: run.runtime.min_sigma,
            ..SampleOptions::defaults(prediction, run.runtime.steps)
        },
    )?;
    let mut model = model;
    model.config.set_sampling(Sampling {
        eta: run.runtime.eta,
        min_sigma: run.runtime.min_sigma,
    });
    let mut learner = Learner::new(model, &run.ppo, run.seed)?;
    for it in 0..run.iterations {
        let iter_seed = run.seed.wrapping_add(it as u64 * 0x9E37_79B9);
        let scenes = episode_seeds(iter_seed, run.scenes);
        let runtime = RuntimeOptions {
            seed: iter_seed ^ 0x00D0_990D,
            ..run.runtime.clone()
        };
        let start = Instant::now();
        let mut engine = device::open(learner.model.clone(), device)?;
        let episodes = rollout::rollouts(
            engine.as_forward(),
            &learner.model,
            enc,
            &scenes,
            run.group,
            &runtime,
            &run.sim,
            &steps,
        )?;
        let rollout_s = start.elapsed().as_secs_f64();
        let adv = advantages(&episodes, run.group, run.credit, run.sim.max_steps);
        let update = learner.update(&episodes, &adv, &steps, &run.ppo)?;
        let report = Iteration {
            iteration: it + 1,
            episodes: episodes.len(),
            successes: episodes.iter().filter(|e| e.success).count(),
            mean_steps: episodes.iter().map(|e| e.steps).sum::<usize>() as f64
                / episodes.len() as f64,
            update,
            rollout_s,
            update_s: start.elapsed().as_secs_f64() - rollout_s,
        };
        after(&report, &learner.model)?;
    }
    Ok(learner.model)
}
