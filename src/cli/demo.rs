//! `forcing demo`: the shipped insertion-task models end to end — a few
//! closed-loop episodes, an anomaly localisation run and a world-action
//! prediction — with a summary table and a report folder (heatmap PNG,
//! summary, an MCAP of inputs, predictions and scores for Foxglove).

use crate::checkpoint;
use crate::data::{McapOut, OutModality};
use crate::device::{self, DeviceChoice};
use crate::ensure;
use crate::error::{Error, Result};
use crate::evaluate;
use crate::level::{Mode, ModeSpec};
use crate::runtime::RuntimeOptions;
use crate::sampler::SampleOptions;
use crate::task::generate::{episode_seeds, rollout};
use crate::task::sim::SimOptions;
use crate::tokenizer::{Encoders, Tokenizer};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Folder with denoiser.safetensors and tokenizer.safetensors.
    #[arg(long)]
    assets: Option<PathBuf>,
    /// Where the report goes.
    #[arg(long, default_value = "demo-report")]
    report: PathBuf,
    /// Closed-loop episodes of the policy on the simulator.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Labelled 10-step windows, one injected anomaly each, for the localisation score.
    #[arg(long, default_value_t = 20)]
    windows: usize,
    /// Where the models run.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// Seed of the episodes, the windows and the samplers' noise.
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

fn assets_dir(a: &Option<PathBuf>) -> PathBuf {
    match a {
        Some(p) => p.clone(),
        None => {
            let local = PathBuf::from("assets/demo");
            if local.join("denoiser.safetensors").exists() {
                local
            } else {
                Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo")
            }
        }
    }
}

pub fn run(a: Args, verbose: bool) -> Result<()> {
    let dir = assets_dir(&a.assets);
    let model = checkpoint::load(&dir.join("denoiser.safetensors"))?;
    let tok = Tokenizer::load(&dir.join("tokenizer.safetensors"))?;
    let enc = Encoders::from(tok.clone());
    // Anomaly localisation and world-action prediction run on the monitor:
    // MDF trained on raw observations (clipping them hides the tails that
    // anomalies live in), wider and twice as long (docs/benchmarks.md). A
    // folder without one uses the policy's model.
    let monitor_path = dir.join("monitor.safetensors");
    let monitor = if monitor_path.exists() {
        checkpoint::load(&monitor_path)?
    } else {
        model.clone()
    };
    ensure!(
        monitor.config.modalities == model.config.modalities,
        "{}: its modalities differ from the policy's",
        monitor_path.display()
    );
    let device = DeviceChoice::parse(&a.device)?;
    let cfg = model.config.clone();
    std::fs::create_dir_all(&a.report).map_err(|e| Error::io(&a.report, e))?;
    let t0 = Instant::now();
    println!(
        "forcing demo: MDF on the peg-in-hole insertion task ({})",
        dir.display()
    );
    println!(
        "  model d_model {}, {} layers, {} parameters, prediction {}; tokenizer z = {}",
        cfg.d_model,
        cfg.n_layers,
        model.param_count(),
        cfg.prediction().name(),
        tok.config.z
    );
    if monitor_path.exists() {
        println!(
            "  monitor (anomaly scores, world-action) d_model {}, {} layers, {} parameters",
            monitor.config.d_model,
            monitor.config.n_layers,
            monitor.param_count()
        );
    } else {
        println!("  no monitor.safetensors: the policy's model scores anomalies and predicts");
    }

    // 1. Closed loop: the streaming policy on fresh scenes.
    let rt = RuntimeOptions {
        seed: a.seed,
        ..RuntimeOptions::for_model(&model.config)?
    };
    let run = evaluate::ClosedLoop {
        episodes: a.episodes,
        seed: a.seed,
        sim: SimOptions::default(),
        runtime: rt,
    };
    let closed = evaluate::closed_loop(&model, &enc, device, &run, |i, ok| {
        println!(
            "  episode {i}: {}",
            if ok { "inserted" } else { "not inserted" }
        );
    })?;

    let phase = |name: &str, since: Instant| {
        if verbose {
            eprintln!("  {name}: {:.1} s", since.elapsed().as_secs_f64());
        }
    };
    phase("closed loop", t0);

    // 2. Anomaly localisation on labelled windows (on the monitor).
    let t1 = Instant::now();
    let windows = evaluate::anomaly_windows(&monitor, &enc, 10, a.windows, a.seed)?;
    let mut engine = device::open(monitor.clone(), device)?;
    let bench = evaluate::anomaly_bench(
        engine.as_mut(),
        &windows,
        &evaluate::BENCH_LEVELS,
        evaluate::BENCH_SAMPLES,
        a.seed,
    )?;
    let first = &windows[0];
    // The first window's sweep scores, as the benchmark computed them.
    let m_count = cfg.n_modalities();
    let first_scores = &bench.sweep_scores.score[..10 * m_count];
    let mut by_modality = vec![0.0f32; m_count * 10];
    for t in 0..10 {
        for m in 0..m_count {
            by_modality[m * 10 + t] = first_scores[t * m_count + m];
        }
    }
    let heatmap = a.report.join("anomaly_heatmap.png");
    let names: Vec<String> = cfg.modalities.iter().map(|m| m.name.clone()).collect();
    crate::plot::Heatmap {
        title: "Sweep anomaly scores of the first window (framed: the injected anomaly)",
        values: &by_modality,
        rows: &names,
        first_step: 0,
        col_label: "step in the window",
        value_label: "sweep score",
        mark: Some((first.m, first.t)),
    }
    .write(&heatmap)?;

    phase("anomaly localisation", t1);

    // 3. World-action prediction on a recorded window (on the monitor).
    let t2 = Instant::now();
    let r = rollout(episode_seeds(a.seed ^ 0x77, 1)[0], false)?;
    let (h, f) = (2, 8);
    let mut last = None;
    let mut x = Vec::new();
    for tick in r.ticks.iter().take(h + f) {
        x.extend(evaluate::tick_features(&cfg, tick, &mut last, &enc)?);
    }
    monitor.stats.normalize(&mut x);
    let plan = ModeSpec::new(Mode::WorldAction, h, f).plan(&cfg)?;
    let pred = engine.sample(
        &x,
        &plan,
        None,
        &SampleOptions {
            seed: a.seed,
            ..SampleOptions::defaults(cfg.prediction(), 50)
        },
    )?;
    let dx = cfg.feature_dim();
    let mut wa_rows = Vec::new();
    for (m, span) in cfg.spans().into_iter().enumerate() {
        let mut se = 0.0f64;
        let mut n = 0usize;
        for t in h..h + f {
            for j in span.clone() {
                se += ((pred[t * dx + j] - x[t * dx + j]) as f64).powi(2);
                n += 1;
            }
        }
        wa_rows.push((cfg.modalities[m].name.clone(), se / n as f64));
    }

    phase("world-action prediction", t2);

    // The MCAP: the recorded window, the prediction and the sweep scores.
    let mut mc = McapOut::new()?;
    let outs: Vec<OutModality> = cfg.modalities.iter().map(OutModality::of_model).collect();
    let stamps: Vec<u64> = (0..(h + f) as u64).map(|i| i * 100_000_000).collect();
    let mut raw_pred = pred.clone();
    monitor.stats.denormalize(&mut raw_pred);
    mc.predictions(&outs, &stamps, h + f, &raw_pred)?;
    let names: Vec<String> = cfg.modalities.iter().map(|m| m.name.clone()).collect();
    mc.anomaly(&names, &stamps, 10, first_scores)?;
    for (i, tick) in r.ticks.iter().take(h + f).enumerate() {
        if let Some(p) = &tick.obs.pc_partial {
            mc.point_cloud("/forcing/input/pc_partial", stamps[i], p)?;
        }
    }
    let mcap = a.report.join("demo.mcap");
    mc.finish(&mcap)?;

    // Summary.
    let mut md = String::from("# forcing demo report\n\n");
    md.push_str(&format!(
        "## Closed loop\n\n| episodes | success rate | plan latency p50 | p99 |\n| --- | --- | --- | --- |\n| {} | {:.0}% | {:.2} ms | {:.2} ms |\n\n",
        closed.episodes,
        100.0 * closed.success_rate,
        closed.latency.p50,
        closed.latency.p99
    ));
    md.push_str(&format!("## Anomaly localisation (the monitor; {} windows, chance {:.2}%)\n\n| scoring | anomaly | Time | Time-Mod |\n| --- | --- | --- | --- |\n", windows.len(), 100.0 * bench.chance));
    for (name, acc) in [("sweep", &bench.sweep), ("global", &bench.global)] {
        for (kind, v) in acc {
            md.push_str(&format!(
                "| {name} | {kind} | {:.0}% | {:.0}% |\n",
                100.0 * v.time,
                100.0 * v.time_mod
            ));
        }
    }
    md.push_str("\n`anomaly_heatmap.png`: sweep scores of the first window (rows: modalities in config order, columns: steps; the framed cell is the injected anomaly).\n\n");
    md.push_str("## World-action prediction (the monitor; 2 history, 8 future steps; MSE in normalised units)\n\n| modality | MSE |\n| --- | --- |\n");
    for (name, mse) in &wa_rows {
        md.push_str(&format!("| {name} | {mse:.3} |\n"));
    }
    crate::tensors::write_atomic(&a.report.join("summary.md"), md.as_bytes())?;
    print!("\n{md}");
    println!(
        "report: {} (summary.md, anomaly_heatmap.png, demo.mcap) in {:.1} s",
        a.report.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
