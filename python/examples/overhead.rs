//! The Rust side of `python/bench/overhead.py`: the same policy steps and
//! B = 1 samples as the Python side, timed in Rust. Prints one JSON line:
//! the best time of one call (ms) over `rounds` passes and a checksum of the actions.
//!
//! cargo run --release --example overhead -- ROUNDS SCENES STEPS

use forcing::device::{self, DeviceChoice};
use forcing::level::{Mode, ModeSpec};
use forcing::runtime::{PolicyRuntime, Reading, RuntimeOptions};
use forcing::sampler::SampleOptions;
use forcing::task::sim::{SimOptions, Simulator};
use std::path::PathBuf;
use std::time::Instant;

/// The observations of `steps` ticks of each scene under zero actions, as
/// `forcing.task.InsertionEnv` gives them (the same scenes and order).
fn recorded(scenes: u64, steps: usize) -> Vec<Vec<(&'static str, Reading)>> {
    let mut sim = Simulator::new(SimOptions::default()).expect("simulator");
    let mut out = Vec::new();
    for scene in 0..scenes {
        let mut obs = sim.reset(scene);
        for i in 0..steps {
            let mut r = vec![("proprio", Reading::Features(obs.proprio.to_vec()))];
            if let Some(p) = &obs.pc_partial {
                r.push(("pc_partial", Reading::Points(p.clone())));
            }
            if let Some(w) = obs.wrench {
                r.push(("wrench", Reading::Features(w.to_vec())));
            }
            out.push(r);
            if i + 1 < steps {
                obs = sim.step([0.0; 4]).expect("step").obs;
            }
        }
    }
    out
}

fn main() -> forcing::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("ROUNDS SCENES STEPS are integers"))
        .collect();
    let [rounds, scenes, steps] = args[..] else {
        panic!("usage: overhead ROUNDS SCENES STEPS");
    };
    let demo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/demo");
    let tok = forcing::tokenizer::Tokenizer::load(&demo.join("tokenizer.safetensors"))?;
    let model = forcing::checkpoint::load(&demo.join("denoiser.safetensors"))?;
    let obs = recorded(scenes as u64, steps);

    // The best time of a call that planned and of one that took a queued
    // action: under load the best call is the one least disturbed.
    let (mut plan_best, mut queued_best) = (f64::INFINITY, f64::INFINITY);
    let mut round_best = f64::INFINITY;
    let mut checksum = 0.0f64;
    for _ in 0..rounds {
        let engine = device::open(model.clone(), DeviceChoice::Cpu)?;
        let opts = RuntimeOptions::for_model(&model.config)?;
        let mut rt = PolicyRuntime::with_engine(model.clone(), engine, Some(tok.clone()), opts)?;
        checksum = 0.0;
        let mut round_ms = 0.0;
        for (i, o) in obs.iter().enumerate() {
            if i % steps == 0 {
                rt.reset();
            }
            let plans = rt.latency().plans;
            let start = Instant::now();
            rt.observe_named(o)?;
            let a = rt.act()?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            round_ms += ms;
            checksum += a.iter().map(|&v| v as f64).sum::<f64>();
            if rt.latency().plans > plans {
                plan_best = plan_best.min(ms);
            } else {
                queued_best = queued_best.min(ms);
            }
        }
        round_best = round_best.min(round_ms / obs.len() as f64);
    }

    let mut engine = device::open(model.clone(), DeviceChoice::Cpu)?;
    let plan = ModeSpec::new(Mode::Policy, 2, 8).plan(&model.config)?;
    let x = vec![0.0f32; 10 * model.config.feature_dim()];
    let opts = SampleOptions::defaults(model.config.prediction(), 50);
    let mut sample_best = f64::INFINITY;
    for _ in 0..rounds * 10 {
        let start = Instant::now();
        std::hint::black_box(engine.sample(&x, &plan, None, &opts)?);
        sample_best = sample_best.min(start.elapsed().as_secs_f64() * 1e3);
    }
    println!(
        "{{\"plan_ms\": {plan_best}, \"queued_ms\": {queued_best}, \"step_ms\": {round_best}, \"sample_ms\": {sample_best}, \"checksum\": {checksum}}}"
    );
    Ok(())
}
