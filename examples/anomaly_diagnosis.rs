//! Why a point cloud anomaly is missed: the sweep scores of the anomaly
//! benchmark's windows, per modality. Prints, per point cloud window, the
//! anomaly's own D, the argmax and the cloud's highest nominal D, then each
//! modality's nominal scores (every entry but the injected one) and how
//! often it outranks a point cloud anomaly (docs/benchmarks.md).
//!
//! `cargo run --release --example anomaly_diagnosis [SAMPLES] [LEVELS] [CHECKPOINT]`
//! (defaults: the benchmark's; `1 50,150,300` for `forcing anomaly`'s, on
//! the shipped policy `assets/demo/denoiser.safetensors`).

use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::device::{open_any, DeviceChoice};
use forcing::evaluate::{anomaly_windows, BENCH_LEVELS, BENCH_SAMPLES};
use forcing::tokenizer::Tokenizer;
use std::path::Path;

fn main() -> forcing::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let samples = args
        .first()
        .map_or(BENCH_SAMPLES, |s| s.parse().expect("SAMPLES"));
    let levels: Vec<usize> = args.get(1).map_or(BENCH_LEVELS.to_vec(), |s| {
        s.split(',').map(|v| v.parse().expect("LEVELS")).collect()
    });
    let ck = args
        .get(2)
        .map_or("assets/demo/denoiser.safetensors", String::as_str);
    let any = forcing::fdp::load_any(Path::new(ck))?;
    let model = any.denoiser().clone();
    let mut engine = open_any(any, DeviceChoice::parse("cpu")?)?;
    let tok = Tokenizer::load(Path::new("assets/demo/tokenizer.safetensors"))?;
    let cfg = &model.config;
    let (steps, mm) = (10, cfg.n_modalities());
    let windows = anomaly_windows(&model, &tok.into(), steps, 60, 2000)?;
    let batch: Vec<f32> = windows.iter().flat_map(|w| w.x.iter().copied()).collect();
    let opts = AnomalyOptions {
        levels,
        scoring: Scoring::Sweep,
        samples,
        seed: 2000,
    };
    let s = engine.anomaly(&batch, windows.len(), steps, None, &opts)?;
    // Per modality: sum and max of nominal scores, their count, and wins
    // over a point cloud anomaly.
    let mut nominal = vec![(0.0f64, 0.0f64, 0usize, 0usize); mm];
    let mut found = (0, 0);
    for (b, w) in windows.iter().enumerate() {
        let d = &s.score[b * steps * mm..(b + 1) * steps * mm];
        for t in 0..steps {
            for (m, n) in nominal.iter_mut().enumerate() {
                if (t, m) != (w.t, w.m) {
                    let v = d[t * mm + m] as f64;
                    n.0 += v;
                    n.1 = n.1.max(v);
                    n.2 += 1;
                }
            }
        }
        if w.kind == "point_cloud" {
            let (at, am) = s.argmax[b];
            let cloud_max = (0..steps)
                .filter(|&t| t != w.t)
                .map(|t| d[t * mm + w.m])
                .fold(0.0f32, f32::max);
            println!(
                "window {b}: anomaly at t {}, D {:.4}; argmax (t {at}, {}) D {:.4}; the cloud's highest nominal D {:.4}",
                w.t,
                d[w.t * mm + w.m],
                cfg.modalities[am].name,
                d[at * mm + am],
                cloud_max
            );
            found.1 += 1;
            if s.argmax[b] == (w.t, w.m) {
                found.0 += 1;
            } else {
                nominal[s.argmax[b].1].3 += 1;
            }
        }
    }
    println!(
        "samples {samples}, levels {:?}: {} of {} point cloud anomalies localised",
        opts.levels, found.0, found.1
    );
    println!("| modality | nominal mean D | nominal max D | outranks a point cloud anomaly |");
    println!("| --- | --- | --- | --- |");
    for (m, n) in nominal.iter().enumerate() {
        println!(
            "| {} | {:.4} | {:.4} | {} |",
            cfg.modalities[m].name,
            n.0 / n.2 as f64,
            n.1,
            n.3
        );
    }
    Ok(())
}
