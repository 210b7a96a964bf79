//! Episodes for the policy gradient: many simulators in lockstep, each with
//! its own `History` (the streaming runtime's observation handling), and all
//! the plans due at a control step sampled as one batch of recorded chains.

use super::chain::{sample_chains, Chain, Steps, Window};
use crate::backend::Forward;
use crate::error::Result;
use crate::evaluate::{readings, task_action};
use crate::model::Denoiser;
use crate::runtime::{History, RuntimeOptions};
use crate::task::sim::{SimOptions, Simulator};
use crate::tokenizer::Encoders;
use std::collections::BTreeMap;

/// One episode: which scene, how it ended, and every plan's chain.
#[derive(Clone, Debug)]
pub struct Episode {
    /// The scene's seed (a `Simulator::reset` seed).
    pub scene: u64,
    pub success: bool,
    /// Control steps taken.
    pub steps: usize,
    pub chains: Vec<Chain>,
    /// The control step at which each chain was planned.
    pub planned_at: Vec<usize>,
    /// `potential(physics)` at each control step, the first included
    /// (`steps + 1` values).
    pub potential: Vec<f32>,
}

/// Within this lateral distance (m) of the hole's axis, nearer is better.
const NEAR: f64 = 0.01;

/// How close the peg is to done, from the simulator's privileged state: the
/// insertion progress (0 to 1) plus up to 0.5 for the peg's axis within 1 cm
/// of the hole's. Its differences are the shaped reward of `update::
/// Credit::Shaped` (after Ng et al. 1999's potential-based shaping, without
/// their γ on the next state's potential).
pub fn potential(phys: &crate::task::physics::Physics) -> f32 {
    (phys.progress() + 0.5 * (1.0 - phys.axis_offset().min(NEAR) / NEAR)) as f32
}

/// Plans per episode stay below this, so episode e's plan seeds
/// (`seed + e·PLAN_STRIDE + i`) never meet another episode's.
pub const PLAN_STRIDE: u64 = 1 << 20;

/// Runs `group` episodes of every scene in `scenes` with the policy `f`
/// (whose model is `model`), plan seeds from `runtime.seed`. Episode
/// `i·group + g` is the g-th rollout of scene i.
#[allow(clippy::too_many_arguments)]
pub fn rollouts(
    f: &mut dyn Forward,
    model: &Denoiser,
    enc: &Encoders,
    scenes: &[u64],
    group: usize,
    runtime: &RuntimeOptions,
    sim: &SimOptions,
    steps: &Steps,
) -> Result<Vec<Episode>> {
    let cfg = &model.config;
    let prediction = cfg.prediction();
    let mut envs = Vec::with_capacity(scenes.len() * group);
    let mut episodes = Vec::with_capacity(scenes.len() * group);
    for (e, &scene) in scenes
        .iter()
        .flat_map(|s| std::iter::repeat_n(s, group))
        .enumerate()
    {
        let opts = RuntimeOptions {
            seed: runtime.seed.wrapping_add(e as u64 * PLAN_STRIDE),
            ..runtime.clone()
        };
        let history = History::new(model.clone(), enc.clone(), opts)?;
        let mut s = Simulator::new(sim.clone())?;
        let obs = s.reset(scene);
        episodes.push(Episode {
            scene,
            success: false,
            steps: 0,
            chains: Vec::new(),
            planned_at: Vec::new(),
            potential: vec![potential(s.physics())],
        });
        envs.push((s, history, Some(obs)));
    }
    while envs.iter().any(|e| e.2.is_some()) {
        // Windows due now, grouped by length (a history still filling up).
        let mut due: BTreeMap<usize, Vec<(usize, Window)>> = BTreeMap::new();
        for (e, (_, history, obs)) in envs.iter_mut().enumerate() {
            let Some(obs) = obs else { continue };
            let r = readings(cfg, history.encoders(), obs)?;
            history.observe(&r)?;
            if history.needs_plan() {
                let (x, blocks, opts) = history.plan_window(prediction)?;
                due.entry(blocks.steps)
                    .or_default()
                    .push((e, (x, blocks, opts.seed)));
            }
        }
        for batch in due.into_values() {
            let (who, windows): (Vec<usize>, Vec<_>) = batch.into_iter().unzip();
            for (e, chain) in who.into_iter().zip(sample_chains(f, &windows, steps)?) {
                envs[e].1.accept_plan(&chain.plan());
                let ep = &mut episodes[e];
                ep.planned_at.push(ep.steps);
                ep.chains.push(chain);
            }
        }
        for ((s, history, obs), ep) in envs.iter_mut().zip(&mut episodes) {
            if obs.is_none() {
                continue;
            }
            let step = s.step(task_action(&history.pop_action())?)?;
            ep.steps += 1;
            ep.potential.push(potential(s.physics()));
            if step.done {
                ep.success = step.success;
                *obs = None;
            } else {
                *obs = Some(step.obs);
            }
        }
    }
    Ok(episodes)
}
