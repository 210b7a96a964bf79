//! One connection's policy state and what its frames do to it: readings by
//! modality name into its own `runtime::History` (rolling history, cached
//! point cloud latents, plan seeds), a plan window out for the batcher, the
//! sampled window back in as the action chunk in raw units.

use super::protocol::{self, Array, Control, Request};
use crate::config::{Config, Prediction, Role};
use crate::error::Result;
use crate::level::Blocks;
use crate::model::Denoiser;
use crate::runtime::{History, Reading, RuntimeOptions};
use crate::sampler::SampleOptions;
use crate::tokenizer::Encoders;
use crate::{bail, ensure};
use rmpv::Value;
use std::sync::Arc;

/// What every connection shares: the model's description (config,
/// statistics, schedule; its weights live in the batcher's engine), the
/// tokenizers and the runtime options.
pub struct Policy {
    /// The planner's inputs and outputs, without weights: `History` reads
    /// only the config, statistics and schedule.
    pub model: Denoiser,
    pub encoders: Encoders,
    /// The runtime's options as given (`execute` is advertised to clients).
    pub opts: RuntimeOptions,
    /// What the planning engine answers with.
    pub prediction: Prediction,
    /// The engine's device, once `Server::start` opened it.
    pub device: String,
}

impl Policy {
    pub fn new(
        model: &Denoiser,
        encoders: Encoders,
        opts: RuntimeOptions,
        prediction: Prediction,
    ) -> Result<Policy> {
        let model = Denoiser {
            params: Vec::new(),
            ..model.clone()
        };
        // Checks the options against the model once, before any client.
        History::new(model.clone(), encoders.clone(), opts.clone())?;
        Ok(Policy {
            model,
            encoders,
            opts,
            prediction,
            device: String::new(),
        })
    }

    pub fn config(&self) -> &Config {
        &self.model.config
    }

    /// Actions per reply: the current step's and the `future` ones.
    pub fn horizon(&self) -> usize {
        self.opts.future + 1
    }

    fn action(&self) -> usize {
        let c = self.config();
        c.modalities
            .iter()
            .position(|m| m.role == Role::Action)
            .expect("History::new checked the action modality")
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self, max_frame_bytes: usize) -> Vec<u8> {
        let c = self.config();
        let modalities = c
            .modalities
            .iter()
            .map(|m| {
                let mut e = vec![
                    ("name", Value::from(m.name.as_str())),
                    ("dim", Value::from(m.dim as u64)),
                    ("role", Value::from(role_name(m.role))),
                ];
                if let Some(r) = &m.relative_to {
                    e.push(("relative_to", Value::from(r.as_str())));
                    e.push(("relative_axes", Value::from(m.relative_axes.name())));
                }
                if let Some(b) = &m.bounds {
                    let corner = |c: &[f32; 3]| {
                        Value::Array(c.iter().map(|&v| Value::from(v as f64)).collect())
                    };
                    e.push(("bounds", Value::Array(vec![corner(&b[0]), corner(&b[1])])));
                }
                protocol::map(e)
            })
            .collect();
        let config = serde_json::from_str(&c.to_json()).unwrap_or(serde_json::Value::Null);
        let o = &self.opts;
        protocol::encode(&protocol::map(vec![
            ("server", Value::from("forcing")),
            ("forcing_version", Value::from(env!("CARGO_PKG_VERSION"))),
            ("model", protocol::from_json(&config)),
            ("modalities", Value::Array(modalities)),
            (
                "action",
                Value::from(c.modalities[self.action()].name.as_str()),
            ),
            (
                "action_dim",
                Value::from(c.modalities[self.action()].dim as u64),
            ),
            ("action_horizon", Value::from(self.horizon() as u64)),
            ("execute", Value::from(o.execute as u64)),
            ("history", Value::from(o.history as u64)),
            ("steps", Value::from(o.steps as u64)),
            ("eta", Value::F64(o.eta as f64)),
            ("min_sigma", Value::F64(o.min_sigma as f64)),
            ("seed", Value::from(o.seed)),
            ("tokenizer", Value::Boolean(self.encoders.cloud.is_some())),
            (
                "image_tokenizer",
                match &self.encoders.image {
                    Some(t) => protocol::map(vec![
                        ("channels", Value::from(t.config.channels as u64)),
                        ("height", Value::from(t.config.height as u64)),
                        ("width", Value::from(t.config.width as u64)),
                    ]),
                    None => Value::Nil,
                },
            ),
            ("device", Value::from(self.device.as_str())),
            ("max_frame_bytes", Value::from(max_frame_bytes as u64)),
        ]))
    }
}

/// A plan for the batcher: the `[1, T, D]` window, its blocks, the sampling
/// options and the window's own noise seed.
pub struct PlanJob {
    pub x: Vec<f32>,
    pub blocks: Blocks,
    pub opts: SampleOptions,
}

/// What a frame asks of the connection.
pub enum Step {
    /// Send these bytes back (a control's answer).
    Reply(Vec<u8>),
    /// Plan this window, then `Session::answer` with the sampled window.
    Plan(PlanJob),
}

/// One connection's runtime state.
pub struct Session {
    policy: Arc<Policy>,
    history: History,
    episodes: u64,
}

impl Session {
    pub fn new(policy: Arc<Policy>) -> Result<Session> {
        let history = Self::history(&policy, policy.opts.seed)?;
        Ok(Session {
            policy,
            history,
            episodes: 0,
        })
    }

    /// A history that plans once per request: every reply is a fresh plan,
    /// and the action recorded for the step is the chunk's first.
    fn history(policy: &Policy, seed: u64) -> Result<History> {
        let opts = RuntimeOptions {
            execute: 1,
            seed,
            ..policy.opts.clone()
        };
        History::new(policy.model.clone(), policy.encoders.clone(), opts)
    }

    /// Handles one decoded frame.
    pub fn step(&mut self, request: Request) -> Result<Step> {
        match request {
            Request::Control(c) => self.control(c).map(Step::Reply),
            Request::Observation(readings) => {
                let readings = to_readings(self.policy.config(), readings)?;
                let named: Vec<(&str, Reading)> = readings
                    .iter()
                    .map(|(n, r)| (n.as_str(), r.clone()))
                    .collect();
                self.history.observe_named(&named)?;
                let (x, blocks, opts) = self.history.plan_window(self.policy.prediction)?;
                Ok(Step::Plan(PlanJob { x, blocks, opts }))
            }
        }
    }

    fn control(&mut self, c: Control) -> Result<Vec<u8>> {
        let what = match c {
            Control::EpisodeStart { seed } => {
                match seed {
                    Some(s) => self.history = Self::history(&self.policy, s)?,
                    None => self.history.reset(),
                }
                self.episodes += 1;
                "episode_start"
            }
            Control::EpisodeEnd => {
                self.history.reset();
                "episode_end"
            }
        };
        Ok(protocol::encode(&protocol::map(vec![
            ("ok", Value::Boolean(true)),
            ("control", Value::from(what)),
            ("episodes", Value::from(self.episodes)),
        ])))
    }

    /// The reply to a planned observation: the sampled window's action
    /// chunk `[H, A]` from the current step on, in raw units.
    pub fn answer(
        &mut self,
        sampled: &[f32],
        plan_ms: f64,
        batch: usize,
        infer_ms: f64,
    ) -> Vec<u8> {
        let chunk = self.chunk(sampled);
        self.history.accept_plan(sampled);
        self.history.pop_action();
        let a = self.policy.config().modalities[self.policy.action()].dim;
        protocol::encode(&protocol::map(vec![
            (
                "actions",
                protocol::ndarray_f32(&[chunk.len() / a, a], &chunk),
            ),
            ("plan_ms", Value::F64(plan_ms)),
            ("batch", Value::from(batch as u64)),
            (
                "server_timing",
                protocol::map(vec![("infer_ms", Value::F64(infer_ms))]),
            ),
        ]))
    }

    /// The action rows of a sampled `[T, D]` window from the current step
    /// (row h − 1) to the end, denormalised.
    fn chunk(&self, sampled: &[f32]) -> Vec<f32> {
        let c = self.policy.config();
        let dx = c.feature_dim();
        let mut raw = sampled.to_vec();
        self.policy.model.stats.denormalize(&mut raw);
        let span = c.span(self.policy.action());
        let rows = raw.len() / dx;
        let now = rows - self.policy.horizon();
        (now..rows)
            .flat_map(|t| raw[t * dx + span.start..t * dx + span.end].to_vec())
            .collect()
    }
}

/// A frame's arrays as runtime readings: `[d]` (or a scalar for d = 1) is a
/// modality's features, `[P, 3]` a point cloud, nil a missing sensor. Only
/// observations are taken: the action is what the server answers, and
/// privileged or reward modalities are not sensed at run time.
pub fn to_readings(
    c: &Config,
    readings: Vec<(String, Option<Array>)>,
) -> Result<Vec<(String, Reading)>> {
    let mut out = Vec::with_capacity(readings.len());
    for (name, array) in readings {
        let Some(m) = c.modalities.iter().find(|m| m.name == name) else {
            let known: Vec<&str> = c
                .modalities
                .iter()
                .filter(|m| m.role == Role::Observation)
                .map(|m| m.name.as_str())
                .collect();
            bail!(
                "unknown modality '{name}' (the model observes {})",
                known.join(", ")
            );
        };
        ensure!(
            m.role == Role::Observation,
            "modality '{name}' is a {} modality, not an observation the server takes",
            role_name(m.role)
        );
        let reading = match array {
            None => Reading::Missing,
            Some(Array { shape, values }) => match shape.as_slice() {
                [] if m.dim == 1 => Reading::Features(values),
                [d] if *d == m.dim => Reading::Features(values),
                [_, 3] if !values.is_empty() => Reading::Points(values),
                [_, _, _] if !values.is_empty() => Reading::Frame(values),
                _ => bail!(
                    "modality '{name}': shape {shape:?}; expected [{}] features, [P, 3] points or a [C, H, W] frame",
                    m.dim
                ),
            },
        };
        out.push((name, reading));
    }
    Ok(out)
}

fn role_name(r: Role) -> &'static str {
    match r {
        Role::Observation => "observation",
        Role::Privileged => "privileged",
        Role::Action => "action",
        Role::Reward => "reward",
    }
}
