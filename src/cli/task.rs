//! `forcing task generate|eval|anomaly-bench`: the insertion task, its
//! expert demonstrations, and the MDF paper's two benchmarks on it.

use super::obs_clip::ObsClip;
use super::progress;
use crate::dppo::update::{Credit, PpoConfig};
use crate::error::Result;
use crate::evaluate;
use crate::runtime::RuntimeOptions;
use crate::task::camera::Camera;
use crate::task::sim::SimOptions;
use crate::tokenizer::Encoders;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Scripted-expert demonstrations as ROS 2 MCAP episodes plus dataset.toml.
    Generate {
        /// Episodes to generate.
        #[arg(long)]
        episodes: usize,
        /// Episode seeds are drawn from this seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The folder for the episodes (`episode_*.mcap`) and dataset.toml.
        #[arg(long)]
        output: PathBuf,
        /// Inject labelled anomalies (extra points, pushes) in half the episodes.
        #[arg(long)]
        anomalies: bool,
        /// Std (m) of a random translation of the point cloud per episode, as
        /// `task eval --pc-noise`: demonstrations under calibration error.
        #[arg(long, default_value_t = 0.0)]
        pc_noise: f64,
        /// Record the RGB camera at WIDTHxHEIGHT pixels (`/camera/color/image_raw`,
        /// and `dataset_rgb.toml` with an `rgb` modality).
        #[arg(long, value_name = "WxH", value_parser = parse_size)]
        rgb: Option<(usize, usize)>,
    },
    /// Closed-loop success rate of a policy over random configurations (MDF Table I).
    Eval(EvalArgs),
    /// Anomaly localisation on 10-step windows with one injected anomaly each (MDF Table II).
    AnomalyBench(BenchArgs),
    /// DAgger: policy-driven episodes relabelled by the expert, plus dataset.toml (docs/task.md).
    Dagger(DaggerArgs),
    /// DPPO: fine-tune a policy on the simulator's outcome (docs/dppo.md).
    Dppo(DppoArgs),
}

#[derive(clap::Args)]
pub struct DppoArgs {
    /// The policy to tune (`denoiser/1`, v_prediction or sample).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tokenizers the model reads through: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long)]
    tokenizer: Vec<PathBuf>,
    /// Where the tuned weights go, rewritten after every iteration.
    #[arg(long)]
    output: PathBuf,
    /// DPPO iterations (each: rollouts, then a PPO update).
    #[arg(long, default_value_t = 20)]
    iterations: usize,
    /// Scenes per iteration.
    #[arg(long, default_value_t = 16)]
    scenes: usize,
    /// Rollouts per scene (their mean return is the baseline).
    #[arg(long, default_value_t = 8)]
    group: usize,
    /// Scenes and plan noise come from this seed (keep it apart from the evaluation's).
    #[arg(long, default_value_t = 20000)]
    seed: u64,
    /// η of the plans' DDIM steps.
    #[arg(long, default_value_t = 1.0)]
    eta: f32,
    /// The floor under every step's σ, so the last step is a Gaussian too.
    #[arg(long, default_value_t = 0.05)]
    min_sigma: f32,
    /// Learning rate of the PPO update (constant over the run).
    #[arg(long, default_value_t = PpoConfig::default().lr)]
    lr: f32,
    /// PPO's ratio clip ε.
    #[arg(long, default_value_t = PpoConfig::default().clip)]
    clip: f32,
    /// Passes over each iteration's steps.
    #[arg(long, default_value_t = PpoConfig::default().epochs)]
    epochs: usize,
    /// DDIM steps of plans per optimiser step.
    #[arg(long, default_value_t = PpoConfig::default().minibatch)]
    minibatch: usize,
    /// How plans are credited: `outcome` (the episode's return) or `shaped`
    /// (discounted shaped rewards from the plan on, docs/dppo.md).
    #[arg(long, default_value = "shaped", value_parser = ["outcome", "shaped"])]
    credit: String,
    /// γ per control step of `--credit shaped`.
    #[arg(long, default_value_t = 0.95)]
    gamma: f32,
    /// Fraction of the steps each epoch trains on.
    #[arg(long, default_value_t = PpoConfig::default().fraction)]
    fraction: f64,
    /// Control steps per rollout at most.
    #[arg(long, default_value_t = crate::task::sim::MAX_STEPS)]
    max_steps: usize,
    /// DDIM steps per plan.
    #[arg(long, default_value_t = RuntimeOptions::default().steps)]
    steps: usize,
    /// Where the rollouts' forward passes run; the update runs on the CPU.
    #[arg(long, default_value = "cpu", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

#[derive(clap::Args)]
pub struct DaggerArgs {
    /// The policy that drives (`denoiser/1` or `fdp/1`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tokenizers the model reads through: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long)]
    tokenizer: Vec<PathBuf>,
    /// Episodes to run and relabel.
    #[arg(long)]
    episodes: usize,
    /// Episode seeds are drawn from this seed (keep it apart from the evaluation's 1000).
    #[arg(long, default_value_t = 5000)]
    seed: u64,
    /// The folder for the relabelled episodes and dataset.toml.
    #[arg(long)]
    output: PathBuf,
    /// Demonstrations to train on beside the relabelled episodes: a glob
    /// for dataset.toml, absolute or relative to --output.
    #[arg(long)]
    demos: Option<String>,
    /// Control steps per episode at most (a lost policy's tail teaches little).
    #[arg(long, default_value_t = crate::task::sim::MAX_STEPS)]
    max_steps: usize,
    #[command(flatten)]
    runtime: RuntimeArgs,
    /// Where the policy runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

/// The streaming runtime's options shared by `task eval` and `task dagger`
/// (defaults: `RuntimeOptions::default()`).
#[derive(clap::Args)]
pub struct RuntimeArgs {
    /// History rows, the current step included.
    #[arg(long, default_value_t = RuntimeOptions::default().history)]
    history: usize,
    /// Future action rows planned beyond the current step.
    #[arg(long, default_value_t = RuntimeOptions::default().future)]
    future: usize,
    /// Actions executed per plan before replanning [default: 0.2 s of them
    /// at the rate the model was trained at (`rate_hz` in its config), at
    /// most future + 1; 2 for a model that records no rate].
    #[arg(long)]
    execute: Option<usize>,
    /// DDIM steps per plan.
    #[arg(long, default_value_t = RuntimeOptions::default().steps)]
    steps: usize,
    /// η of the DDIM steps: 0 is deterministic given the initial noise, 1
    /// DDPM-like [default: the model's recorded sampler (`task dppo`), else 0].
    #[arg(long)]
    eta: Option<f32>,
    /// A floor under each DDIM step's σ [default: the model's recorded sampler, else 0].
    #[arg(long)]
    min_sigma: Option<f32>,
    /// Normalised observations clipped to ±X training stds, or `off`: the bound
    /// the model was trained with (`forcing train --obs-clip`).
    #[arg(long, default_value_t = ObsClip(RuntimeOptions::default().clip), value_parser = ObsClip::parse)]
    obs_clip: ObsClip,
}

impl RuntimeArgs {
    /// The options for `cfg`'s model: the flags, and where η and the σ
    /// floor are not given, the sampler the model records.
    pub(super) fn options(
        &self,
        cfg: &crate::config::Config,
        seed: u64,
        noisy: Vec<(String, usize)>,
    ) -> Result<RuntimeOptions> {
        let tuned = RuntimeOptions::for_model(cfg)?;
        Ok(RuntimeOptions {
            history: self.history,
            future: self.future,
            execute: match self.execute {
                Some(e) => e,
                None => RuntimeOptions::execute_for(cfg, self.future)?,
            },
            steps: self.steps,
            eta: self.eta.unwrap_or(tuned.eta),
            min_sigma: self.min_sigma.unwrap_or(tuned.min_sigma),
            seed,
            noisy,
            clip: self.obs_clip.0,
        })
    }
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// The policy (`denoiser/1` or `fdp/1`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tokenizers the model reads through: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long)]
    tokenizer: Vec<PathBuf>,
    /// Episodes, each from a random configuration.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Episode seeds are drawn from this seed (as `task generate` does).
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Std (m) of a random translation of the point cloud per episode.
    #[arg(long, default_value_t = 0.0)]
    pc_noise: f64,
    /// Clutter points replacing part of each point cloud.
    #[arg(long, default_value_t = 0)]
    pc_distractors: usize,
    /// Per-step probability that the point cloud drops out for a stretch.
    #[arg(long, default_value_t = 0.0)]
    pc_occlusion: f64,
    /// The wrench is discarded.
    #[arg(long)]
    no_wrench: bool,
    /// Block and table colours shifted per episode by this amount in [0, 1],
    /// in the RGB image only.
    #[arg(long, default_value_t = 0.0)]
    rgb_color: f64,
    /// Unseen coloured objects on the table per episode, in the RGB image only.
    #[arg(long, default_value_t = 0)]
    rgb_distractors: usize,
    /// Per-step probability that the RGB image goes black for a stretch.
    #[arg(long, default_value_t = 0.0)]
    rgb_occlusion: f64,
    /// Control steps an episode may take before it counts as failed.
    #[arg(long, default_value_t = crate::task::sim::MAX_STEPS)]
    max_steps: usize,
    /// Score composition (PoCo, SPEC §8): ε̂ = ε̂(this) + λ·ε̂(OTHER).
    #[arg(long, value_name = "OTHER_CK")]
    compose: Option<PathBuf>,
    /// λ of --compose.
    #[arg(long, default_value_t = 0.1, requires = "compose")]
    lambda: f32,
    /// Modality-level guidance (SPEC §8): these modalities' influence scaled by --guidance-w.
    #[arg(long, value_delimiter = ',', conflicts_with = "compose")]
    guide: Vec<String>,
    /// w of --guide: 0 ignores the guided modalities, 1 is the plain model.
    #[arg(long, default_value_t = 1.0)]
    guidance_w: f32,
    #[command(flatten)]
    runtime: RuntimeArgs,
    /// Conditions fed at a positive level, e.g. `wrench=300` (SPEC §4: the
    /// model is told the value is noisy).
    #[arg(long, value_delimiter = ',', value_parser = parse_noisy)]
    noisy: Vec<(String, usize)>,
    /// Where the policy runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Print `{"episodes", "success_rate", "plan_latency_ms": {"p50", "p99"}}`.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// The monitor (`denoiser/1` or `fdp/1`) that scores the windows.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tokenizers the model reads through: `pointnet-ae/1` for point clouds,
    /// `patch-ae/1` for camera frames (repeat the flag for both).
    #[arg(long)]
    tokenizer: Vec<PathBuf>,
    /// Labelled windows to score (60: the protocol docs/benchmarks.md reports).
    #[arg(long, default_value_t = 60)]
    windows: usize,
    /// Window length T.
    #[arg(long, default_value_t = 10)]
    window: usize,
    /// Levels I of the score, comma-separated (default: evaluate::BENCH_LEVELS, 10,30,50).
    #[arg(long)]
    levels: Option<String>,
    /// Noise samples per level.
    #[arg(long, default_value_t = evaluate::BENCH_SAMPLES)]
    samples: usize,
    /// Seed of the windows and their anomalies, and of the noise samples.
    #[arg(long, default_value_t = 2000)]
    seed: u64,
    /// Where the model runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Print `{"chance", "sweep": {kind: {"time", "time_mod"}}, "global": {…}}`.
    #[arg(long)]
    json: bool,
}

pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Generate {
            episodes,
            seed,
            output,
            anomalies,
            pc_noise,
            rgb,
        } => {
            let opts = crate::task::generate::DemoOptions {
                anomalies,
                pc_noise,
                camera: rgb.map(|(w, h)| Camera::new(w, h)).transpose()?,
            };
            let ok = crate::task::generate::generate(episodes, seed, &output, &opts)?;
            eprintln!(
                "wrote {episodes} episodes ({ok} inserted by the expert) and dataset.toml to {}",
                output.display()
            );
        }
        Command::Eval(a) => eval(a)?,
        Command::AnomalyBench(a) => bench(a)?,
        Command::Dagger(a) => dagger(a)?,
        Command::Dppo(a) => dppo(a)?,
    }
    Ok(())
}

fn dagger(a: DaggerArgs) -> Result<()> {
    let enc = Encoders::load(&a.tokenizer)?;
    let (model, engine) = super::inputs::open(&a.checkpoint, &a.device, false)?;
    let opts = a.runtime.options(&model.config, a.seed, Vec::new())?;
    let mut rt = crate::runtime::PolicyRuntime::with_engine(model.clone(), engine, enc, opts)?;
    let run = crate::dagger::DaggerRun {
        episodes: a.episodes,
        seed: a.seed,
        sim: SimOptions {
            max_steps: a.max_steps,
            ..SimOptions::default()
        },
        demos: a.demos,
    };
    let bar = progress::bar(a.episodes as u64, "episodes");
    let mut ok = 0;
    let inserted = crate::dagger::write_relabelled(
        &mut rt,
        &model.config,
        &run,
        &a.output,
        |done, success| {
            ok += success as usize;
            bar.set_position(done as u64);
            bar.set_message(format!("{ok}/{done} inserted by the policy"));
        },
    )?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {} relabelled episodes ({inserted} inserted by the policy) and dataset.toml to {}",
        a.episodes,
        a.output.display()
    );
    Ok(())
}

fn dppo(a: DppoArgs) -> Result<()> {
    let device = crate::device::DeviceChoice::parse(&a.device)?;
    let enc = Encoders::load(&a.tokenizer)?;
    let model = crate::checkpoint::load(&a.checkpoint)?;
    let run = crate::dppo::DppoRun {
        iterations: a.iterations,
        scenes: a.scenes,
        group: a.group,
        seed: a.seed,
        runtime: RuntimeOptions {
            eta: a.eta,
            min_sigma: a.min_sigma,
            steps: a.steps,
            ..RuntimeOptions::default()
        },
        sim: SimOptions {
            max_steps: a.max_steps,
            ..SimOptions::default()
        },
        ppo: PpoConfig {
            lr: a.lr,
            clip: a.clip,
            epochs: a.epochs,
            minibatch: a.minibatch,
            fraction: a.fraction,
            ..PpoConfig::default()
        },
        credit: match a.credit.as_str() {
            "outcome" => Credit::Outcome,
            _ => Credit::Shaped { gamma: a.gamma },
        },
    };
    let bar = progress::bar(a.iterations as u64, "iterations");
    let start = std::time::Instant::now();
    crate::dppo::finetune(model, &enc, device, &run, |it, model| {
        crate::checkpoint::save(model, &a.output)?;
        let u = &it.update;
        bar.suspend(|| eprintln!(
            "iteration {}: {}/{} inserted, {:.1} steps on average; loss {:+.4}, KL {:.2e}, clipped {:.1}%, |g| {:.3}; rollouts {:.0} s, update {:.0} s, {:.0} s in all",
            it.iteration,
            it.successes,
            it.episodes,
            it.mean_steps,
            u.loss,
            u.approx_kl,
            100.0 * u.clip_frac,
            u.grad_norm,
            it.rollout_s,
            it.update_s,
            start.elapsed().as_secs_f64()
        ));
        bar.set_position(it.iteration as u64);
        Ok(())
    })?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {}; it records its sampler (eta {}, min_sigma {}), which task eval and the runtime use",
        a.output.display(),
        a.eta,
        a.min_sigma
    );
    Ok(())
}

/// `WxH` of `--rgb`.
fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let bad = || format!("'{s}' is not WIDTHxHEIGHT (e.g. 64x64)");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok((w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?))
}

/// `NAME=LEVEL` of `--noisy`.
fn parse_noisy(s: &str) -> std::result::Result<(String, usize), String> {
    let (name, level) = s
        .split_once('=')
        .ok_or_else(|| format!("'{s}' is not NAME=LEVEL"))?;
    let level = level
        .parse()
        .map_err(|_| format!("'{level}' is not a level (an integer 0..=K)"))?;
    Ok((name.to_string(), level))
}

fn eval(a: EvalArgs) -> Result<()> {
    let enc = Encoders::load(&a.tokenizer)?;
    let (model, engine) = super::inputs::open(&a.checkpoint, &a.device, false)?;
    let sim = SimOptions {
        pc_noise: a.pc_noise,
        pc_distractors: a.pc_distractors,
        pc_occlusion: a.pc_occlusion,
        no_wrench: a.no_wrench,
        max_steps: a.max_steps,
        camera: evaluate::camera_for(&model.config, &enc)?,
        rgb_color: a.rgb_color,
        rgb_distractors: a.rgb_distractors,
        rgb_occlusion: a.rgb_occlusion,
    };
    let rt = a.runtime.options(&model.config, a.seed, a.noisy)?;
    let bar = progress::bar(a.episodes as u64, "episodes");
    let mut ok = 0;
    let run = evaluate::ClosedLoop {
        episodes: a.episodes,
        seed: a.seed,
        sim,
        runtime: rt,
    };
    let progress = |done: usize, success: bool| {
        ok += success as usize;
        bar.set_position(done as u64);
        bar.set_message(format!("{ok}/{done} inserted"));
    };
    let engine = super::inputs::baseline(
        &model,
        engine,
        a.compose.as_deref().map(|p| (p, a.lambda)),
        (&a.guide, a.guidance_w),
        &a.device,
        a.seed,
    )?;
    let r = evaluate::closed_loop_with(&model, engine, &enc, &run, progress)?;
    bar.finish_and_clear();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"episodes": r.episodes, "success_rate": r.success_rate, "plan_latency_ms": {"p50": r.latency.p50, "p99": r.latency.p99}})
        );
    } else {
        println!("episodes      {}", r.episodes);
        println!(
            "success rate  {:.1}% ({} inserted)",
            100.0 * r.success_rate,
            r.successes
        );
        println!("steps / ep    {:.1}", r.mean_steps);
        println!(
            "plan latency  p50 {:.2} ms, p99 {:.2} ms over {} plans",
            r.latency.p50, r.latency.p99, r.latency.plans
        );
    }
    Ok(())
}

fn bench(a: BenchArgs) -> Result<()> {
    let (model, mut engine) = super::inputs::open(&a.checkpoint, &a.device, false)?;
    let enc = Encoders::load(&a.tokenizer)?;
    let levels = match &a.levels {
        Some(l) => super::anomaly::parse_levels(l)?,
        None => evaluate::BENCH_LEVELS.to_vec(),
    };
    let spinner = progress::spinner(format!("rolling out {} anomalous windows", a.windows));
    let windows = evaluate::anomaly_windows(&model, &enc, a.window, a.windows, a.seed)?;
    spinner.finish_and_clear();
    let r = evaluate::anomaly_bench(engine.as_mut(), &windows, &levels, a.samples, a.seed)?;
    if a.json {
        println!("{}", serde_json::to_string(&r).expect("JSON"));
    } else {
        println!(
            "anomaly localisation, {} windows of {} steps × {} modalities (chance {:.2}%)",
            windows.len(),
            a.window,
            model.config.n_modalities(),
            100.0 * r.chance
        );
        println!("| scoring | anomaly | windows | Time | Time-Mod |");
        println!("| --- | --- | --- | --- | --- |");
        for (name, acc) in [("sweep", &r.sweep), ("global", &r.global)] {
            for (kind, v) in acc {
                println!(
                    "| {name} | {kind} | {} | {:.1}% | {:.1}% |",
                    v.windows,
                    100.0 * v.time,
                    100.0 * v.time_mod
                );
            }
        }
    }
    Ok(())
}
