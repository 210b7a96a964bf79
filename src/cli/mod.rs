//! The `forcing` command line. Every failure prints one line naming the
//! problem and exits non-zero; nothing is written unless the whole command
//! succeeded (outputs go through a temporary file and a rename).

mod anomaly;
mod bench;
mod data;
mod demo;
mod device_arg;
mod eval;
mod inputs;
mod inspect;
mod monitor;
mod obs_clip;
mod progress;
mod sample;
mod serve;
mod simulate;
mod task;
mod tokenizer;
mod train;

use crate::error::Result;
use clap::{CommandFactory, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "forcing",
    version,
    about = "Multimodal Diffusion Forcing for robot trajectories"
)]
struct Cli {
    /// Print what runs where (device, shapes, timings) on stderr.
    #[arg(long, global = true)]
    verbose: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a checkpoint with random weights for a config.
    Init {
        /// The model config JSON (as assets/demo/denoiser.json; docs/SPEC.md §3).
        #[arg(long)]
        config: PathBuf,
        /// Where the `denoiser/1` checkpoint goes.
        #[arg(long)]
        output: PathBuf,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Print a checkpoint's config, parameter count and tensors.
    Inspect {
        /// The checkpoint file to describe.
        checkpoint: PathBuf,
    },
    /// Rewrite a denoiser checkpoint with its weights in another precision
    /// (f16 halves the file; the statistics stay f32).
    Convert {
        /// The `denoiser/1` checkpoint to convert.
        #[arg(long)]
        input: PathBuf,
        /// Where the converted checkpoint goes.
        #[arg(long)]
        output: PathBuf,
        /// f32, f16 or bf16.
        #[arg(long)]
        dtype: String,
    },
    /// One denoiser forward: x and levels in, head output and ε̂ out.
    Eval(eval::Args),
    /// DDIM sampling over condition/target/discard blocks or a named mode.
    Sample(sample::Args),
    /// Anomaly scores per (timestep, modality), sweep or global.
    Anomaly(anomaly::Args),
    /// Print the noise schedule and the DDIM trailing levels as JSON.
    Schedule {
        /// K, the number of noise levels.
        #[arg(long, default_value_t = 1000)]
        levels: usize,
        /// S, the number of DDIM steps.
        #[arg(long, default_value_t = 200)]
        steps: usize,
    },
    /// Train a denoiser on a dataset config (MDF objective, AdamW, EMA).
    Train(train::Args),
    /// Train an FDP residual trunk over a frozen base (SPEC §8); writes an fdp/1 file.
    TrainResidual(train::ResidualArgs),
    /// Read ROS 2 MCAP datasets: inspect what a config reads, or its statistics.
    #[command(subcommand)]
    Data(data::Command),
    /// The point cloud tokenizer: train, encode, decode.
    #[command(subcommand)]
    Tokenizer(tokenizer::Command),
    /// The anomaly monitor: train and calibrate one on clean episodes, score a dataset, evaluate against labels.
    #[command(subcommand)]
    Monitor(monitor::Command),
    /// The peg-in-hole insertion task: generate demonstrations, evaluate policies and anomaly scores.
    #[command(subcommand)]
    Task(task::Command),
    /// Roll the model out as an action-conditioned simulator of point clouds (SPEC §9).
    Simulate(simulate::Args),
    /// Time a forward and a 200-step policy sample, GPU against CPU.
    Bench(bench::Args),
    /// Serve a policy over openpi's websocket protocol (msgpack-numpy frames, docs/serve.md).
    Serve(serve::Args),
    /// The shipped models end to end: closed-loop episodes, anomaly localisation, a world-action prediction, and a report folder.
    Demo(demo::Args),
}

/// Runs the CLI and returns the process exit code.
pub fn main() -> i32 {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
                return if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
                    2
                } else {
                    0
                };
            }
            eprintln!("{}", usage_error(&e.render().to_string(), &command_path()));
            return 2;
        }
    };
    match run(cli) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}

/// The whole command line, for tests and tools that walk its commands and flags.
pub fn command() -> clap::Command {
    Cli::command()
}

/// clap's usage error as one line: the problem, then what clap offers to fix
/// it (the possible values, "tip: a similar argument exists: '--seed'"),
/// then where the help is. The usage block and the blank lines are dropped;
/// the command's own errors stay one line too.
fn usage_error(text: &str, path: &str) -> String {
    let mut out = String::new();
    let mut listing = false;
    for line in text.lines() {
        let l = line.trim();
        if l.starts_with("Usage:") {
            break;
        }
        if l.is_empty() || l.starts_with("For more information") {
            continue;
        }
        // A list after "…provided:" joins with commas, "[possible values: …]"
        // with a space, anything else (a tip) with a semicolon.
        let aside = l.starts_with("tip:") || l.starts_with('[');
        let sep = match () {
            _ if out.is_empty() => "",
            _ if out.ends_with(':') || l.starts_with('[') => " ",
            _ if listing && !aside => ", ",
            _ => "; ",
        };
        if aside {
            listing = false;
        } else if l.ends_with(':') {
            listing = true;
        }
        out.push_str(sep);
        out.push_str(l);
    }
    if out.is_empty() {
        out.push_str("error: bad arguments");
    }
    format!("{out} (see '{path} --help')")
}

/// `forcing` and the subcommands named on the command line, e.g. `forcing task eval`.
fn command_path() -> String {
    let mut cmd = Cli::command();
    let mut path = vec!["forcing".to_string()];
    for a in std::env::args().skip(1) {
        if a.starts_with('-') {
            continue;
        }
        let Some(sub) = cmd.find_subcommand(&a).cloned() else {
            break;
        };
        path.push(a);
        cmd = sub;
    }
    path.join(" ")
}

fn run(cli: Cli) -> Result<()> {
    let verbose = cli.verbose;
    match cli.command {
        Command::Init {
            config,
            output,
            seed,
        } => inspect::init(&config, &output, seed),
        Command::Inspect { checkpoint } => inspect::inspect(&checkpoint),
        Command::Convert {
            input,
            output,
            dtype,
        } => inspect::convert(&input, &output, &dtype),
        Command::Eval(a) => eval::run(a, verbose),
        Command::Sample(a) => sample::run(a, verbose),
        Command::Anomaly(a) => anomaly::run(a, verbose),
        Command::Monitor(c) => monitor::run(c, verbose),
        Command::Schedule { levels, steps } => inspect::schedule(levels, steps),
        Command::Train(a) => train::run(a),
        Command::TrainResidual(a) => train::run_residual(a),
        Command::Data(c) => data::run(c),
        Command::Tokenizer(c) => tokenizer::run(c),
        Command::Task(c) => task::run(c),
        Command::Simulate(a) => simulate::run(a, verbose),
        Command::Bench(a) => bench::run(a),
        Command::Demo(a) => demo::run(a, verbose),
        Command::Serve(a) => serve::run(a),
    }
}
