//! The MDF paper's two benchmarks on the insertion task (MDF §V): closed-loop
//! success of a policy (Table I) and anomaly localisation (Table II).

use crate::anomaly::{AnomalyOptions, AnomalyScores, Scoring};
use crate::backend::Engine;
use crate::config::{Config, ImageShape};
use crate::data::image::{ImageSpec, Picture};
use crate::device::DeviceChoice;
use crate::error::Result;
use crate::model::Denoiser;
use crate::rng::Rng;
use crate::runtime::{percentiles, Latency, PolicyRuntime, Reading, RuntimeOptions};
use crate::task::camera::{Camera, Frame};
use crate::task::generate::{episode_seeds, rollout, Tick};
use crate::task::sim::{Observation, SimOptions, Simulator};
use crate::tokenizer::Encoders;
use crate::{bail, ensure};

/// A reading of one modality at run time. Actions, the reward and
/// privileged modalities are not sensed, so they are missing (the policy
/// discards or predicts them). The privileged cloud and the hole's position
/// exist in simulation, so a model that takes them as observations (a
/// perception upper bound) gets them.
pub fn reading(m: &crate::config::Modality, enc: &Encoders, obs: &Observation) -> Result<Reading> {
    let name = m.name.as_str();
    if m.role == crate::config::Role::Privileged {
        return Ok(Reading::Missing);
    }
    // Raw points: the runtime takes them relative to the tip where the
    // model says so, then encodes them (or keeps them, for a raw-xyz model).
    let cloud = |pts: &[f32]| Reading::Points(pts.to_vec());
    Ok(match name {
        "pc_partial" => obs.pc_partial.as_deref().map_or(Reading::Missing, cloud),
        "wrench" => obs
            .wrench
            .map_or(Reading::Missing, |w| Reading::Features(w.to_vec())),
        "proprio" => Reading::Features(obs.proprio.to_vec()),
        "gripper" => Reading::Features(obs.gripper.to_vec()),
        "commanded" => Reading::Features(obs.commanded_wrench.to_vec()),
        "hole" => Reading::Features(obs.hole.to_vec()),
        "pc_full" => cloud(&obs.pc_full),
        "rgb" => match &obs.rgb {
            Some(f) => Reading::Frame(frame_features(f, frame_shape(m, enc)?)?),
            None => Reading::Missing,
        },
        "action" | "reward" => Reading::Missing,
        other => bail!("the insertion task has no sensor for modality '{other}'"),
    })
}

/// The frame layout of a camera modality: the model's own (raw frames), or
/// the image tokenizer's (a model that takes its latents).
pub fn frame_shape(m: &crate::config::Modality, enc: &Encoders) -> Result<ImageShape> {
    match (m.image, &enc.image) {
        (Some(s), _) => Ok(s),
        (None, Some(t)) => Ok(ImageShape {
            channels: t.config.channels,
            height: t.config.height,
            width: t.config.width,
            depth: false,
        }),
        (None, None) => bail!(
            "modality '{}' has no image layout: train it from a dataset whose '{}' is an Image topic (`task generate --rgb`), or pass the image tokenizer it was trained with",
            m.name,
            m.name
        ),
    }
}

/// The camera a model's `rgb` modality asks for: its frame size (None when
/// the model has no such modality).
pub fn camera_for(cfg: &Config, enc: &Encoders) -> Result<Option<Camera>> {
    let Some(m) = cfg.modalities.iter().find(|m| m.name == "rgb") else {
        return Ok(None);
    };
    let s = frame_shape(m, enc)?;
    Ok(Some(Camera::new(s.width, s.height)?))
}

/// A camera frame as a model's image modality sees it: through the same
/// decoder and resampler as a recorded `rgb8` frame (`data::image`), so the
/// policy gets exactly what training read from the episodes.
pub fn frame_features(f: &Frame, s: ImageShape) -> Result<Vec<f32>> {
    let msg = f.to_image(Default::default());
    let mut spec = ImageSpec::new(Some(s.width), Some(s.height), Some(s.channels), None)?;
    let mut out = Vec::with_capacity(s.channels * s.width * s.height);
    spec.extract(&Picture::from_image(&msg)?, &mut out)?;
    Ok(out)
}

/// One reading per modality of `cfg`, in config order.
pub fn readings(cfg: &Config, enc: &Encoders, obs: &Observation) -> Result<Vec<Reading>> {
    cfg.modalities
        .iter()
        .map(|m| reading(m, enc, obs))
        .collect()
}

/// A policy's action (raw units) as the task's `[dx, dy, dz, dyaw]`.
pub fn task_action(a: &[f32]) -> Result<[f32; 4]> {
    ensure!(
        a.len() == 4,
        "the policy's action has {} values; the task takes 4 (dx dy dz dyaw)",
        a.len()
    );
    Ok([a[0], a[1], a[2], a[3]])
}

/// Feeds one observation to the runtime and returns the task action it plans.
pub fn policy_action(rt: &mut PolicyRuntime, cfg: &Config, obs: &Observation) -> Result<[f32; 4]> {
    let r = readings(cfg, rt.encoders(), obs)?;
    rt.observe(&r)?;
    task_action(&rt.act()?)
}

#[derive(Clone, Debug, PartialEq)]
pub struct ClosedLoopReport {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub latency: Latency,
    pub mean_steps: f64,
}

/// A closed-loop evaluation: episode i uses the i-th seed of `seed`, as
/// `task generate` does.
#[derive(Clone, Debug, PartialEq)]
pub struct ClosedLoop {
    pub episodes: usize,
    pub seed: u64,
    pub sim: SimOptions,
    pub runtime: RuntimeOptions,
}

/// Runs the policy on random configurations and counts insertions.
pub fn closed_loop(
    model: &Denoiser,
    enc: &Encoders,
    device: DeviceChoice,
    run: &ClosedLoop,
    mut progress: impl FnMut(usize, bool),
) -> Result<ClosedLoopReport> {
    let ClosedLoop {
        episodes,
        seed,
        sim: sim_opts,
        runtime: rt_opts,
    } = run.clone();
    ensure!(episodes > 0, "--episodes must be positive");
    let rt = PolicyRuntime::new(model.clone(), enc.clone(), device, rt_opts)?;
    run_episodes(rt, &model.config, episodes, seed, sim_opts, &mut progress)
}

/// The same evaluation over any engine (an `fdp/1` model, a baseline);
/// `model` describes its inputs and outputs.
pub fn closed_loop_with(
    model: &Denoiser,
    engine: Box<dyn crate::backend::Engine>,
    enc: &Encoders,
    run: &ClosedLoop,
    mut progress: impl FnMut(usize, bool),
) -> Result<ClosedLoopReport> {
    ensure!(run.episodes > 0, "--episodes must be positive");
    let rt = PolicyRuntime::with_engine(model.clone(), engine, enc.clone(), run.runtime.clone())?;
    run_episodes(
        rt,
        &model.config,
        run.episodes,
        run.seed,
        run.sim.clone(),
        &mut progress,
    )
}

fn run_episodes(
    mut rt: PolicyRuntime,
    cfg: &Config,
    episodes: usize,
    seed: u64,
    sim_opts: SimOptions,
    progress: &mut dyn FnMut(usize, bool),
) -> Result<ClosedLoopReport> {
    let mut sim = Simulator::new(sim_opts)?;
    let (mut successes, mut steps) = (0, 0usize);
    let mut latencies = Vec::new();
    for (e, s) in episode_seeds(seed, episodes).into_iter().enumerate() {
        rt.reset();
        let mut obs = sim.reset(s);
        let success = loop {
            let step = sim.step(policy_action(&mut rt, cfg, &obs)?)?;
            steps += 1;
            obs = step.obs;
            if step.done {
                break step.success;
            }
        };
        successes += success as usize;
        progress(e + 1, success);
        latencies.extend(rt.take_latencies());
    }
    Ok(ClosedLoopReport {
        episodes,
        successes,
        success_rate: successes as f64 / episodes as f64,
        latency: percentiles(&latencies),
        mean_steps: steps as f64 / episodes as f64,
    })
}

/// The model features of one recorded tick, in config order (raw units);
/// point clouds are taken relative to the tip where the model says so and go
/// through the tokenizer when the model takes latents, and so do camera
/// frames. A
/// tick without a partial cloud keeps the last one, as dataset alignment does.
pub fn tick_features(
    cfg: &Config,
    tick: &Tick,
    last_cloud: &mut Option<Vec<f32>>,
    enc: &Encoders,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(cfg.feature_dim());
    for m in &cfg.modalities {
        let values: Vec<f32> = match m.name.as_str() {
            "pc_partial" | "pc_full" => {
                let pts = if m.name == "pc_full" {
                    tick.obs.pc_full.clone()
                } else {
                    if let Some(p) = &tick.obs.pc_partial {
                        *last_cloud = Some(p.clone());
                    }
                    match last_cloud {
                        Some(p) => p.clone(),
                        None => bail!("step {}: no partial point cloud yet", tick.obs.step),
                    }
                };
                let mut pts = match &m.bounds {
                    Some(b) => match crate::data::frame::crop(&pts, b, pts.len() / 3) {
                        Some(kept) => kept,
                        None => bail!(
                            "step {}: no point of '{}' inside the bounds {b:?}",
                            tick.obs.step,
                            m.name
                        ),
                    },
                    None => pts,
                };
                if let Some(r) = &m.relative_to {
                    ensure!(
                        r == "proprio",
                        "modality '{}': the insertion task places clouds relative to 'proprio' only, not '{r}'",
                        m.name
                    );
                    crate::data::frame::relative_to(&mut pts, &tick.obs.proprio, m.relative_axes);
                }
                match &enc.cloud {
                    Some(t) if pts.len() != m.dim => t.encode(&pts, 1, pts.len() / 3)?,
                    _ => pts,
                }
            }
            "wrench" => tick.obs.wrench.map_or(vec![0.0; 6], |w| w.to_vec()),
            "proprio" => tick.obs.proprio.to_vec(),
            "gripper" => tick.obs.gripper.to_vec(),
            "commanded" => tick.obs.commanded_wrench.to_vec(),
            "hole" => tick.obs.hole.to_vec(),
            "rgb" => match &tick.obs.rgb {
                Some(f) => {
                    let px = frame_features(f, frame_shape(m, enc)?)?;
                    match &enc.image {
                        Some(t) if px.len() != m.dim => t.encode(&px, 1)?,
                        _ => px,
                    }
                }
                None => bail!("step {}: the episode has no camera frame", tick.obs.step),
            },
            "action" => tick.action.to_vec(),
            "reward" => vec![tick.obs.progress],
            other => bail!("the insertion task has no modality '{other}'"),
        };
        ensure!(
            values.len() == m.dim,
            "modality '{}': the task gives {} values, the model takes {}",
            m.name,
            values.len(),
            m.dim
        );
        out.extend(values);
    }
    Ok(out)
}

/// One labelled window of the anomaly benchmark.
pub struct LabelledWindow {
    /// `[T, D]` normalised features.
    pub x: Vec<f32>,
    pub t: usize,
    pub m: usize,
    /// `point_cloud` or `wrench`.
    pub kind: &'static str,
}

/// `count` windows of `steps` steps from anomalous expert episodes, each
/// holding one injected anomaly at a random position.
pub fn anomaly_windows(
    model: &Denoiser,
    enc: &Encoders,
    steps: usize,
    count: usize,
    seed: u64,
) -> Result<Vec<LabelledWindow>> {
    let cfg = &model.config;
    ensure!(
        steps <= cfg.max_len,
        "window of {steps} steps exceeds the model's max_len {}",
        cfg.max_len
    );
    let mut rng = Rng::new(seed ^ 0xBE4C);
    let mut out = Vec::new();
    let mut tried = 0;
    for s in episode_seeds(seed, count * 20) {
        if out.len() == count {
            break;
        }
        tried += 1;
        let r = rollout(s, true)?;
        let [label] = r.anomalies.as_slice() else {
            continue;
        };
        let Ok(m) = cfg.modality_index(&label.modality) else {
            continue;
        };
        if r.ticks.len() < steps || label.step >= r.ticks.len() {
            continue;
        }
        let lo = label.step.saturating_sub(steps - 1);
        let hi = label.step.min(r.ticks.len() - steps);
        let start = lo + rng.below((hi - lo + 1) as u64) as usize;
        let mut last = None;
        for tick in &r.ticks[..start] {
            if let Some(p) = &tick.obs.pc_partial {
                last = Some(p.clone());
            }
        }
        let mut x = Vec::with_capacity(steps * cfg.feature_dim());
        for tick in &r.ticks[start..start + steps] {
            x.extend(tick_features(cfg, tick, &mut last, enc)?);
        }
        model.stats.normalize(&mut x);
        let kind = if label.modality == "wrench" {
            "wrench"
        } else {
            "point_cloud"
        };
        out.push(LabelledWindow {
            x,
            t: label.step - start,
            m,
            kind,
        });
    }
    ensure!(
        out.len() == count,
        "only {} of {count} anomalous windows found in {tried} episodes",
        out.len()
    );
    Ok(out)
}

/// The anomaly benchmark's levels `I` and noise samples per level. Chosen
/// on windows of seed 7000 (docs/benchmarks.md), apart from the reported
/// seed 2000: low levels keep most of an entry's own value, so an anomalous
/// entry stands out against its clean neighbours, and 16 draws average out
/// the chi-square spread of one-dimensional entries such as the reward,
/// whose single-draw scores otherwise outrank a point cloud's anomaly.
pub const BENCH_LEVELS: [usize; 3] = [10, 30, 50];
pub const BENCH_SAMPLES: usize = 16;

/// Localisation accuracy of one scoring method per anomaly kind.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Accuracy {
    pub time: f64,
    pub time_mod: f64,
    pub windows: usize,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct AnomalyBench {
    pub chance: f64,
    pub sweep: std::collections::BTreeMap<String, Accuracy>,
    pub global: std::collections::BTreeMap<String, Accuracy>,
    /// Every window's sweep scores, kept so a report can draw them without
    /// scoring again.
    #[serde(skip)]
    pub sweep_scores: AnomalyScores,
}

/// Scores every window with sweep and global scoring on `engine` (any
/// model, any device) and counts how often the argmax hits the anomalous
/// step (Time) and step and modality (Time-Mod).
pub fn anomaly_bench(
    engine: &mut dyn Engine,
    windows: &[LabelledWindow],
    levels: &[usize],
    samples: usize,
    seed: u64,
) -> Result<AnomalyBench> {
    ensure!(!windows.is_empty(), "no windows to score");
    let cfg = engine.model().config.clone();
    let steps = windows[0].x.len() / cfg.feature_dim();
    let batch: Vec<f32> = windows.iter().flat_map(|w| w.x.iter().copied()).collect();
    let mut score = |scoring| {
        let opts = AnomalyOptions {
            levels: levels.to_vec(),
            scoring,
            samples,
            seed,
        };
        engine.anomaly(&batch, windows.len(), steps, None, &opts)
    };
    let accuracy = |scores: &AnomalyScores| {
        let mut acc: std::collections::BTreeMap<String, Accuracy> = Default::default();
        for (w, &(t, m)) in windows.iter().zip(&scores.argmax) {
            let a = acc.entry(w.kind.to_string()).or_default();
            a.windows += 1;
            a.time += (t == w.t) as usize as f64;
            a.time_mod += (t == w.t && m == w.m) as usize as f64;
        }
        for a in acc.values_mut() {
            a.time /= a.windows as f64;
            a.time_mod /= a.windows as f64;
        }
        acc
    };
    let sweep_scores = score(Scoring::Sweep)?;
    let global_scores = score(Scoring::Global)?;
    Ok(AnomalyBench {
        chance: 1.0 / (steps * cfg.n_modalities()) as f64,
        sweep: accuracy(&sweep_scores),
        global: accuracy(&global_scores),
        sweep_scores,
    })
}
