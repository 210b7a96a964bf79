//! `forcing bench`: one forward and a whole policy sample (200 DDIM steps
//! by default) at B = 1 and B = 60 for the small and base configs (or one
//! checkpoint of either format), on the chosen device and, when that is a
//! GPU, on the CPU for comparison. Prints per-step time, dispatches per step
//! and host encode time per step.

use crate::backend::Engine;
use crate::config::Config;
use crate::cpu::CpuDenoiser;
use crate::device::DeviceChoice;
use crate::error::Result;
use crate::fdp::AnyModel;
use crate::gpu::{Gpu, GpuDenoiser};
use crate::level::{Mode, ModeSpec};
use crate::model::Denoiser;
use crate::rng::Rng;
use crate::sampler::SampleOptions;
use crate::{bail, ensure};
use std::io::Write;
use std::time::{Duration, Instant};

/// The two benchmark models (`presets`: E = 32, six modalities, mlp_ratio 4),
/// run on windows of T = 10.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchModel {
    /// d = 128, 4 layers, 4 heads.
    Small,
    /// d = 256, 8 layers, 8 heads.
    Base,
}

impl BenchModel {
    pub fn name(self) -> &'static str {
        match self {
            BenchModel::Small => "small",
            BenchModel::Base => "base",
        }
    }

    pub fn parse(s: &str) -> Result<BenchModel> {
        match s {
            "small" => Ok(BenchModel::Small),
            "base" => Ok(BenchModel::Base),
            _ => bail!("unknown bench model '{s}' (expected small or base)"),
        }
    }

    /// The preset of the core engine (`presets::small` / `presets::base`).
    pub fn config(self) -> Config {
        match self {
            BenchModel::Small => crate::presets::small(),
            BenchModel::Base => crate::presets::base(),
        }
    }
}

/// T, the window of every benchmark (2 history + 8 future steps).
pub const BENCH_STEPS: usize = 10;
const HISTORY: usize = 2;

#[derive(Clone, Debug, PartialEq)]
pub struct BenchOptions {
    pub models: Vec<BenchModel>,
    /// A `denoiser/1` or `fdp/1` file to run instead of `models`.
    pub checkpoint: Option<std::path::PathBuf>,
    pub batches: Vec<usize>,
    /// DDIM steps S of the policy sample.
    pub ddim_steps: usize,
    /// Timed calls per measurement after one warm-up; the fastest counts.
    pub repeats: usize,
}

impl Default for BenchOptions {
    /// The reference benchmark (docs/perf.md): small and base, B = 1 and 60, 200 steps.
    fn default() -> Self {
        BenchOptions {
            models: vec![BenchModel::Small, BenchModel::Base],
            checkpoint: None,
            batches: vec![1, 60],
            ddim_steps: 200,
            repeats: 3,
        }
    }
}

/// One line of the table.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchRow {
    pub device: String,
    /// The preset's name, or the checkpoint's file name.
    pub model: String,
    pub batch: usize,
    /// One forward, inputs written and output read back.
    pub forward: Duration,
    /// The whole policy sample of `ddim_steps` steps.
    pub sample: Duration,
    pub per_step: Duration,
    /// GPU only: kernel dispatches per denoising step.
    pub dispatches_per_step: Option<usize>,
    /// GPU only: host time recording commands, per step.
    pub encode_per_step: Option<Duration>,
}

enum Bench {
    /// An engine on the CPU and the label of its rows.
    Cpu(&'static str, Box<dyn Engine>),
    Gpu(Box<GpuDenoiser>),
}

impl Bench {
    fn engine(&mut self) -> &mut dyn Engine {
        match self {
            Bench::Cpu(_, c) => c.as_mut(),
            Bench::Gpu(g) => g.as_mut(),
        }
    }
}

fn fastest(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<Duration> {
    f()?;
    let mut best = Duration::MAX;
    for _ in 0..repeats.max(1) {
        let t0 = Instant::now();
        f()?;
        best = best.min(t0.elapsed());
    }
    Ok(best)
}

fn measure(bench: &mut Bench, model: &str, batch: usize, opts: &BenchOptions) -> Result<BenchRow> {
    let cfg = bench.engine().model().config.clone();
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let mut rng = Rng::new(batch as u64);
    let x: Vec<f32> = (0..batch * BENCH_STEPS * dx)
        .map(|_| rng.normal() as f32)
        .collect();
    let levels: Vec<u32> = (0..batch * BENCH_STEPS * m)
        .map(|_| rng.below(cfg.levels as u64 + 1) as u32)
        .collect();
    let mut out = vec![0.0; x.len()];
    let forward = fastest(opts.repeats, || {
        bench
            .engine()
            .forward(&x, &levels, batch, BENCH_STEPS, &mut out)
    })?;
    let blocks = ModeSpec::new(Mode::Policy, HISTORY, BENCH_STEPS - HISTORY)
        .plan(&cfg)?
        .repeat(batch);
    let sopts = SampleOptions::defaults(cfg.prediction(), opts.ddim_steps);
    let sample = fastest(opts.repeats, || {
        bench.engine().sample(&x, &blocks, None, &sopts).map(|_| ())
    })?;
    let s = opts.ddim_steps as u32;
    let (dispatches_per_step, encode_per_step) = match bench {
        Bench::Cpu(..) => (None, None),
        Bench::Gpu(g) => (
            Some(g.dispatches_per_step()),
            Some(g.last_encode_time() / s),
        ),
    };
    Ok(BenchRow {
        device: bench.engine().device_name(),
        model: model.to_string(),
        batch,
        forward,
        sample,
        per_step: sample / s,
        dispatches_per_step,
        encode_per_step,
    })
}

fn ms(d: Duration) -> String {
    format!("{:.3}", d.as_secs_f64() * 1e3)
}

/// Runs the benchmark on `device` (and on the CPU too when that is a GPU),
/// writing a table to `out` as rows finish; returns the rows.
pub fn run(
    device: DeviceChoice,
    opts: &BenchOptions,
    out: &mut dyn Write,
) -> Result<Vec<BenchRow>> {
    ensure!(
        (!opts.models.is_empty() || opts.checkpoint.is_some()) && !opts.batches.is_empty(),
        "bench: no models or batch sizes given"
    );
    let subjects: Vec<(String, AnyModel)> = match &opts.checkpoint {
        Some(path) => {
            let name = path.file_name().map_or_else(
                || path.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            );
            vec![(name, crate::fdp::load_any(path)?)]
        }
        None => opts
            .models
            .iter()
            .map(|m| {
                Ok((
                    m.name().to_string(),
                    AnyModel::Denoiser(Denoiser::init(m.config(), 1)?),
                ))
            })
            .collect::<Result<_>>()?,
    };
    ensure!(
        opts.batches.iter().all(|&b| b >= 1),
        "bench: batch sizes must be at least 1"
    );
    let gpu = match device {
        DeviceChoice::Cpu | DeviceChoice::CpuF16 | DeviceChoice::CpuBf16 => None,
        DeviceChoice::Gpu => Some(Gpu::open(true)?),
        DeviceChoice::Auto => Gpu::open(crate::gpu::software_allowed_by_env()).ok(),
    };
    let io = |e: std::io::Error| {
        crate::error::Error::Msg(format!("bench: writing the table failed: {e}"))
    };
    if let Some(g) = &gpu {
        writeln!(out, "GPU: {}", g.name()).map_err(io)?;
    }
    writeln!(
        out,
        "CPU: {}",
        CpuDenoiser::new(Denoiser::init(BenchModel::Small.config(), 0)?).device_name()
    )
    .map_err(io)?;
    writeln!(out, "policy sample: T = {BENCH_STEPS} ({HISTORY} history), S = {} DDIM steps; fastest of {} calls", opts.ddim_steps, opts.repeats.max(1))
        .map_err(io)?;
    writeln!(
        out,
        "{:<6} {:<5} {:>4} {:>12} {:>12} {:>12} {:>10} {:>14}",
        "device", "model", "B", "forward ms", "sample ms", "ms/step", "disp/step", "encode us/step"
    )
    .map_err(io)?;
    let mut rows = Vec::new();
    for (name, model) in subjects {
        let mut benches = Vec::new();
        if let Some(g) = &gpu {
            benches.push(Bench::Gpu(Box::new(GpuDenoiser::from_any(
                model.clone(),
                g.clone(),
            )?)));
        }
        // The f16 and bf16 CPUs run beside the f32 one, for the ratio.
        let reduced = match device {
            DeviceChoice::CpuF16 => Some(("cpu-f16", crate::cpu::Precision::F16)),
            DeviceChoice::CpuBf16 => Some(("cpu-bf16", crate::cpu::Precision::Bf16)),
            _ => None,
        };
        if let Some((label, precision)) = reduced {
            benches.push(Bench::Cpu(label, model.clone().into_cpu(precision)?));
        }
        benches.push(Bench::Cpu(
            "cpu",
            model.into_cpu(crate::cpu::Precision::F32)?,
        ));
        for bench in &mut benches {
            for &batch in &opts.batches {
                let row = measure(bench, &name, batch, opts)?;
                let kind = match bench {
                    Bench::Cpu(label, _) => *label,
                    Bench::Gpu(_) => "gpu",
                };
                writeln!(
                    out,
                    "{:<6} {:<5} {:>4} {:>12} {:>12} {:>12} {:>10} {:>14}",
                    kind,
                    row.model,
                    row.batch,
                    ms(row.forward),
                    ms(row.sample),
                    ms(row.per_step),
                    row.dispatches_per_step
                        .map_or("-".into(), |d| d.to_string()),
                    row.encode_per_step
                        .map_or("-".into(), |d| format!("{:.1}", d.as_secs_f64() * 1e6)),
                )
                .map_err(io)?;
                rows.push(row);
            }
        }
    }
    Ok(rows)
}
