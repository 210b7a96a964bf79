//! DAgger (Ross, Gordon & Bagnell 2011) on the insertion task: the policy
//! drives the simulator and the scripted expert labels every state the
//! policy reaches with the action it would take there. Trained on the
//! union of the demonstrations and these relabelled rollouts, a policy
//! learns to recover from its own mistakes instead of only imitating the
//! expert's flawless states (behaviour cloning's compounding error).
//!
//! The expert runs in the shadow of the policy: it sees each observation,
//! keeps its own phase, and takes the controller's real setpoint before it
//! acts, since its actions are setpoint deltas and the policy's moves, not
//! its own, put the setpoint where it is.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::evaluate::policy_action;
use crate::runtime::PolicyRuntime;
use crate::task::expert::Expert;
use crate::task::generate::{episode_bytes, episode_seeds, Rollout, Tick};
use crate::task::sim::{Observation, SimOptions, Simulator};
use crate::{ensure, tensors};
use std::path::Path;

/// One episode driven by `drive` (an action for each observation) whose
/// recorded actions are the expert's labels. The last tick's action is
/// zero, as in the demonstrations.
pub fn relabel(
    sim: &mut Simulator,
    seed: u64,
    mut drive: impl FnMut(&Observation) -> Result<[f32; 4]>,
) -> Result<Rollout> {
    let mut obs = sim.reset(seed);
    let mut expert = Expert::new(&obs);
    let mut ticks = vec![];
    loop {
        let a = drive(&obs)?;
        let (setpoint, yaw) = sim.physics().setpoint();
        expert.sync_setpoint(setpoint, yaw);
        let label = expert.act(&obs);
        let step = sim.step(a)?;
        ticks.push(Tick { obs, action: label });
        obs = step.obs;
        if step.done {
            ticks.push(Tick {
                obs,
                action: [0.0; 4],
            });
            return Ok(Rollout {
                ticks,
                success: step.success,
                anomalies: vec![],
            });
        }
    }
}

/// `relabel` with the policy runtime driving.
pub fn relabel_policy(
    rt: &mut PolicyRuntime,
    cfg: &Config,
    sim: &mut Simulator,
    seed: u64,
) -> Result<Rollout> {
    rt.reset();
    relabel(sim, seed, |obs| policy_action(rt, cfg, obs))
}

/// A DAgger data run: `episodes` relabelled rollouts (episode seeds drawn
/// from `seed`) and, when given, the demonstrations' episodes matched by
/// `demos` (a glob, absolute or relative to the output folder).
#[derive(Clone, Debug, PartialEq)]
pub struct DaggerRun {
    pub episodes: usize,
    pub seed: u64,
    pub sim: SimOptions,
    pub demos: Option<String>,
}

/// Writes the run's rollouts as `episode_0000.mcap`, … into `out_dir` with a
/// `dataset.toml` over them and the demonstrations. `progress` gets the
/// episode count so far and whether the policy inserted. Returns the
/// policy's insertions.
pub fn write_relabelled(
    rt: &mut PolicyRuntime,
    cfg: &Config,
    run: &DaggerRun,
    out_dir: &Path,
    mut progress: impl FnMut(usize, bool),
) -> Result<usize> {
    ensure!(run.episodes > 0, "--episodes must be positive");
    std::fs::create_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    let mut sim = Simulator::new(run.sim.clone())?;
    let mut inserted = 0;
    for (i, s) in episode_seeds(run.seed, run.episodes)
        .into_iter()
        .enumerate()
    {
        let r = relabel_policy(rt, cfg, &mut sim, s)?;
        let bytes = episode_bytes(&r, None)?;
        tensors::write_atomic(&out_dir.join(format!("episode_{i:04}.mcap")), &bytes)?;
        inserted += r.success as usize;
        progress(i + 1, r.success);
    }
    let globs: Vec<&str> = run
        .demos
        .as_deref()
        .into_iter()
        .chain(["episode_*.mcap"])
        .collect();
    let toml = crate::task::generate::dataset_toml_over(&globs);
    tensors::write_atomic(&out_dir.join("dataset.toml"), toml.as_bytes())?;
    Ok(inserted)
}
