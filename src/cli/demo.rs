//! `forcing demo`: a small model on the shipped defaults, one policy sample
//! and one anomaly sweep, with timings.

use crate::anomaly::{AnomalyOptions, Scoring};
use crate::device::{self, DeviceChoice};
use crate::error::Result;
use crate::level::{Block, Mode, ModeSpec};
use crate::model::Denoiser;
use crate::presets;
use crate::rng::Rng;
use crate::sampler::SampleOptions;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "auto")]
    device: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// DDIM steps of the policy sample.
    #[arg(long, default_value_t = 200)]
    steps: usize,
}

pub fn run(a: Args, _verbose: bool) -> Result<()> {
    let cfg = presets::small();
    let model = Denoiser::init(cfg.clone(), a.seed)?;
    let mut engine = device::open(model, DeviceChoice::parse(&a.device)?)?;
    println!("forcing demo: a randomly initialised *small* MDF denoiser");
    println!(
        "  d_model {}, {} layers, {} heads, {} parameters, K = {}, prediction {}",
        cfg.d_model,
        cfg.n_layers,
        cfg.n_heads,
        engine.model().param_count(),
        cfg.levels,
        cfg.prediction().name()
    );
    println!("  device: {}", engine.device_name());
    println!(
        "  (random weights: the numbers show the machinery and its speed, not a trained policy)\n"
    );

    // A policy over 2 history and 8 future steps: observations and past
    // actions are conditions, future actions targets, the rest discarded.
    let (history, future) = (2, 8);
    let spec = ModeSpec::new(Mode::Policy, history, future);
    let plan = spec.plan(&cfg)?;
    let steps = spec.steps();
    let mut rng = Rng::new(a.seed ^ 0x5eed);
    let x = rng.normals(steps * cfg.feature_dim());
    println!("policy mode, window T = {steps} (history {history}, future {future}):");
    print_plan(&cfg, &plan.block, steps);
    let opts = SampleOptions {
        steps: a.steps,
        ..SampleOptions::defaults(cfg.prediction(), a.steps)
    };
    engine.sample(&x, &plan, None, &opts)?; // warm-up: workspaces, caches
    let start = Instant::now();
    let out = engine.sample(&x, &plan, None, &opts)?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    println!(
        "  {} DDIM steps in {ms:.1} ms ({:.3} ms per step, {:.0} Hz planning)",
        a.steps,
        ms / a.steps as f64,
        1e3 / ms
    );
    let action = cfg.modality_index("action")?;
    let span = cfg.span(action);
    println!("  sampled actions (normalised units):");
    for t in history..steps {
        let row: Vec<String> = out[t * cfg.feature_dim()..][span.clone()]
            .iter()
            .map(|v| format!("{v:+.2}"))
            .collect();
        println!("    t={t}  [{}]", row.join(" "));
    }

    // An anomaly sweep over a window with a push injected into the wrench.
    let mut window = rng.normals(steps * cfg.feature_dim());
    let wrench = cfg.span(cfg.modality_index("wrench")?);
    for j in wrench {
        window[6 * cfg.feature_dim() + j] += 4.0;
    }
    let aopts = AnomalyOptions {
        levels: vec![50, 150, 300],
        scoring: Scoring::Sweep,
        samples: 1,
        seed: a.seed,
    };
    let start = Instant::now();
    let scores = engine.anomaly(&window, 1, steps, None, &aopts)?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let corruptions = steps * cfg.n_modalities() * aopts.levels.len();
    println!(
        "\nanomaly sweep, levels 50,150,300 ({corruptions} corruptions in one batch): {ms:.1} ms"
    );
    println!("  (a push of +4 std is injected into wrench at t=6)");
    print!("  {:<12}", "t");
    for t in 0..steps {
        print!("{t:>8}");
    }
    println!();
    for (m, modality) in cfg.modalities.iter().enumerate() {
        print!("  {:<12}", modality.name);
        for t in 0..steps {
            print!("{:>8.3}", scores.score[t * cfg.n_modalities() + m]);
        }
        println!();
    }
    let (t, m) = scores.argmax[0];
    println!("  most anomalous entry: t={t}, {}", cfg.modalities[m].name);
    Ok(())
}

fn print_plan(cfg: &crate::config::Config, block: &[Block], steps: usize) {
    for (m, modality) in cfg.modalities.iter().enumerate() {
        let row: String = (0..steps)
            .map(|t| match block[t * cfg.n_modalities() + m] {
                Block::Condition => 'C',
                Block::Target => 'T',
                Block::Discard => '.',
            })
            .collect();
        println!("    {:<12} {row}", modality.name);
    }
    println!("    (C condition, T target, . discard)");
}
