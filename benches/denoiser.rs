//! CPU benchmarks of the denoiser: one forward and a 200-step policy
//! sample for the *small* and *base* presets at B = 1 and B = 60 (T = 10).
//! Then the attention of one window (forward, and backward from saved
//! probabilities) on one core, for both presets' widths.
//! Prints Markdown tables; `cargo bench --bench denoiser`.
//! `FORCING_BENCH_QUICK=1` runs fewer repetitions.

use forcing::backend::{Engine, Forward};
use forcing::cpu::grad::{attention_backward, attention_forward, AttnShape};
use forcing::cpu::CpuDenoiser;
use forcing::level::{Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::presets;
use forcing::rng::Rng;
use forcing::sampler::SampleOptions;
use std::time::Instant;

/// Median wall time in ms of `reps` runs after one warm-up.
fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[t.len() / 2]
}

fn main() {
    let quick = std::env::var("FORCING_BENCH_QUICK").is_ok();
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    println!("| config | B | forward (ms) | 200-step policy sample (ms) | per step (ms) |");
    println!("| --- | --- | --- | --- | --- |");
    for (name, cfg) in [("small", presets::small()), ("base", presets::base())] {
        if !filter.is_empty() && !filter.iter().any(|f| name.contains(f.as_str())) {
            continue;
        }
        let model = Denoiser::init(cfg.clone(), 1).unwrap();
        let mut cpu = CpuDenoiser::new(model);
        let (history, future) = (2, 8);
        let plan = ModeSpec::new(Mode::Policy, history, future)
            .plan(&cfg)
            .unwrap();
        for batch in [1usize, 60] {
            let t = history + future;
            let mut rng = Rng::new(7);
            let x = rng.normals(batch * t * cfg.feature_dim());
            let levels: Vec<u32> = (0..batch * t * cfg.n_modalities())
                .map(|_| rng.below(1001) as u32)
                .collect();
            let mut out = vec![0.0; x.len()];
            let reps = if quick {
                5
            } else if batch == 1 {
                400
            } else {
                30
            };
            let fwd = median_ms(reps, || {
                cpu.forward(&x, &levels, batch, t, &mut out).unwrap()
            });
            let blocks = plan.repeat(batch);
            let opts = SampleOptions::defaults(cfg.prediction(), 200);
            let reps = if quick || batch > 1 { 3 } else { 15 };
            let smp = median_ms(reps, || {
                cpu.sample(&x, &blocks, None, &opts).unwrap();
            });
            println!(
                "| {name} | {batch} | {fwd:.3} | {smp:.1} | {:.3} |",
                smp / 200.0
            );
        }
    }
    attention(quick);
}

/// One window's attention (T = 10) at the presets' widths; a single window
/// runs on the calling thread.
fn attention(quick: bool) {
    println!();
    println!("| attention, one window, T = 10 | forward (µs) | backward (µs) |");
    println!("| --- | --- | --- |");
    for (name, d, heads) in [
        ("small: d 128, 4 heads", 128, 4),
        ("base: d 256, 8 heads", 256, 8),
    ] {
        let s = AttnShape {
            batch: 1,
            steps: 10,
            d,
            heads,
        };
        let mut rng = Rng::new(11);
        let qkv = rng.normals(s.steps * 3 * d);
        let dout = rng.normals(s.steps * d);
        let mut out = vec![0.0; s.steps * d];
        let mut probs = vec![0.0; s.probs_len()];
        let mut dqkv = vec![0.0; qkv.len()];
        let mut scratch = vec![0.0; s.probs_len()];
        // Each timed run is 1000 calls, so the clock's resolution does not show.
        let calls = 1000;
        let reps = if quick { 3 } else { 21 };
        let fwd = median_ms(reps, || {
            for _ in 0..calls {
                attention_forward(&qkv, &mut out, &mut probs, s);
            }
        });
        let bwd = median_ms(reps, || {
            for _ in 0..calls {
                attention_backward(&qkv, &probs, &dout, &mut dqkv, &mut scratch, s);
            }
        });
        println!(
            "| {name} | {:.2} | {:.2} |",
            fwd * 1e3 / calls as f64,
            bwd * 1e3 / calls as f64
        );
    }
}
