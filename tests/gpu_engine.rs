//! The GPU engine end to end against the CPU path on tiny random models:
//! one forward (eval), whole DDIM sampling calls and anomaly sweeps, for
//! every prediction type, plus the device choice and input errors. Seeds are
//! fixed here: an `epsilon` sample divides by sqrt(ᾱ(K)) ≈ 5e-5 at its
//! first step, so an unclipped x̂0 can amplify last-bit differences, and a
//! fixed seed keeps that from making the test flaky.

mod gpu_common;

use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::backend::{Engine, Forward};
use forcing::config::Prediction;
use forcing::cpu::CpuDenoiser;
use forcing::device::{self, DeviceChoice};
use forcing::gpu::GpuDenoiser;
use forcing::level::{Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::sampler::SampleOptions;
use gpu_common::*;

const TOL: f32 = 1e-4;
const PREDICTIONS: [Prediction; 3] = [
    Prediction::Epsilon,
    Prediction::VPrediction,
    Prediction::Sample,
];

fn pair(test: &str, prediction: Prediction, seed: u64) -> (CpuDenoiser, Option<GpuDenoiser>) {
    let model = Denoiser::init(tiny_config(Some(prediction)), seed).unwrap();
    let gpu = gpu(test).map(|g| GpuDenoiser::new(model.clone(), g).unwrap());
    (CpuDenoiser::new(model), gpu)
}

#[test]
fn gpu_forward_matches_cpu() {
    let (mut cpu, Some(mut gpu)) = pair("gpu_forward_matches_cpu", Prediction::Epsilon, 11) else {
        return;
    };
    let cfg = cpu.model().config.clone();
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let mut rng = Rng::new(12);
    for &(batch, steps) in &[(1, 1), (3, 5), (2, 8)] {
        let x = randn(&mut rng, batch * steps * dx, 1.0);
        let levels: Vec<u32> = (0..batch * steps * m)
            .map(|_| rng.below(cfg.levels as u64 + 1) as u32)
            .collect();
        let mut want = vec![0.0; x.len()];
        cpu.forward(&x, &levels, batch, steps, &mut want).unwrap();
        let mut got = vec![f32::NAN; x.len()];
        gpu.forward(&x, &levels, batch, steps, &mut got).unwrap();
        assert_close(&format!("forward B{batch} T{steps}"), &got, &want, TOL);
    }
    assert!(!gpu.device_name().is_empty());
}

/// The dispatch budget of one DDIM step of a plain denoiser: at most four
/// per block and three outside them, for the benchmark's small (4 blocks)
/// and base (8) presets. A forward of one step builds the plan, whose
/// recording checks that it has `dispatches_per_step` dispatches.
#[test]
fn gpu_dispatches_per_step_fit_the_budget() {
    let Some(g) = gpu("gpu_dispatches_per_step_fit_the_budget") else {
        return;
    };
    for (cfg, layers) in [
        (forcing::presets::small(), 4),
        (forcing::presets::base(), 8),
    ] {
        assert_eq!(cfg.n_layers, layers);
        let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
        let mut gpu = GpuDenoiser::new(Denoiser::init(cfg, 1).unwrap(), g.clone()).unwrap();
        let mut out = vec![0.0; dx];
        gpu.forward(&vec![0.5; dx], &vec![3; m], 1, 1, &mut out)
            .unwrap();
        assert!(
            gpu.dispatches_per_step() <= 4 * layers + 3,
            "{} dispatches per step for {layers} blocks",
            gpu.dispatches_per_step()
        );
        assert_eq!(gpu.dispatches_per_step(), 4 * layers + 3);
    }
}

#[test]
fn gpu_forward_rejects_bad_input() {
    let (_, Some(mut gpu)) = pair("gpu_forward_rejects_bad_input", Prediction::Epsilon, 13) else {
        return;
    };
    let cfg = gpu.model().config.clone();
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let mut out = vec![0.0; 2 * dx];
    let e = gpu
        .forward(
            &vec![0.0; 2 * dx],
            &vec![cfg.levels as u32 + 1; 2 * m],
            1,
            2,
            &mut out,
        )
        .unwrap_err();
    assert!(e.to_string().contains("outside"), "{e}");
    let e = gpu
        .forward(&vec![0.0; dx], &vec![0; 2 * m], 1, 2, &mut out)
        .unwrap_err();
    assert!(e.to_string().contains("x has"), "{e}");
    let long = cfg.max_len + 1;
    let e = gpu
        .forward(
            &vec![0.0; long * dx],
            &vec![0; long * m],
            1,
            long,
            &mut vec![0.0; long * dx],
        )
        .unwrap_err();
    assert!(e.to_string().contains("window"), "{e}");
}

#[test]
fn gpu_sample_matches_cpu() {
    for (pi, prediction) in PREDICTIONS.into_iter().enumerate() {
        let (mut cpu, Some(mut gpu)) = pair("gpu_sample_matches_cpu", prediction, 20 + pi as u64)
        else {
            return;
        };
        let cfg = cpu.model().config.clone();
        let dx = cfg.feature_dim();
        let mut spec = ModeSpec::new(Mode::Policy, 2, 3);
        spec.targets.push("obs".into());
        let blocks = spec.plan(&cfg).unwrap().repeat(2);
        let mut rng = Rng::new(30);
        let x = randn(&mut rng, 2 * spec.steps() * dx, 1.0);
        let noise = randn(&mut rng, x.len(), 1.0);
        for (eta, clip, given) in [
            (0.0, Some(5.0), false),
            (0.0, None, true),
            (1.0, Some(3.0), false),
        ] {
            let mut opts = SampleOptions::defaults(prediction, 8);
            opts.eta = eta;
            opts.clip = clip;
            opts.seed = 99;
            let n = given.then_some(&noise[..]);
            let want = cpu.sample(&x, &blocks, n, &opts).unwrap();
            let got = gpu.sample(&x, &blocks, n, &opts).unwrap();
            assert_close(
                &format!("sample {prediction:?} eta {eta} clip {clip:?}"),
                &got,
                &want,
                TOL,
            );
            // The pooled plan again: the same call gives the same result.
            assert_eq!(
                gpu.sample(&x, &blocks, n, &opts).unwrap(),
                got,
                "a repeated call differs"
            );
        }
    }
}

#[test]
fn gpu_sample_rejects_bad_options() {
    let (_, Some(mut gpu)) = pair(
        "gpu_sample_rejects_bad_options",
        Prediction::VPrediction,
        31,
    ) else {
        return;
    };
    let cfg = gpu.model().config.clone();
    let blocks = ModeSpec::new(Mode::Policy, 1, 1).plan(&cfg).unwrap();
    let x = vec![0.0; 2 * cfg.feature_dim()];
    let mut opts = SampleOptions::defaults(Prediction::VPrediction, 0);
    assert!(gpu.sample(&x, &blocks, None, &opts).is_err(), "0 steps");
    opts.steps = 4;
    opts.eta = f32::NAN;
    assert!(gpu.sample(&x, &blocks, None, &opts).is_err(), "NaN eta");
    opts.eta = 0.0;
    assert!(
        gpu.sample(&x[1..], &blocks, None, &opts).is_err(),
        "short x"
    );
}

#[test]
fn gpu_anomaly_matches_cpu() {
    for (pi, prediction) in PREDICTIONS.into_iter().enumerate() {
        let (mut cpu, Some(mut gpu)) = pair("gpu_anomaly_matches_cpu", prediction, 40 + pi as u64)
        else {
            return;
        };
        let cfg = cpu.model().config.clone();
        let (batch, steps) = (2, 4);
        let mut rng = Rng::new(50);
        let x = randn(&mut rng, batch * steps * cfg.feature_dim(), 1.0);
        let noise = randn(&mut rng, x.len(), 1.0);
        for scoring in [Scoring::Sweep, Scoring::Global, Scoring::Isolated] {
            for (samples, given) in [(1, true), (2, false)] {
                let opts = AnomalyOptions {
                    levels: vec![2, 50, 400],
                    scoring,
                    samples,
                    seed: 7,
                };
                let n = given.then_some(&noise[..]);
                let want = cpu.anomaly(&x, batch, steps, n, &opts).unwrap();
                let got = gpu.anomaly(&x, batch, steps, n, &opts).unwrap();
                let what = format!("anomaly {prediction:?} {scoring:?} samples {samples}");
                assert_close(&what, &got.score, &want.score, TOL);
                assert_eq!(got.argmax, want.argmax, "{what}: argmax");
            }
        }
        let bad = AnomalyOptions {
            levels: vec![1],
            scoring: Scoring::Sweep,
            samples: 1,
            seed: 0,
        };
        assert!(
            gpu.anomaly(&x, batch, steps, None, &bad).is_err(),
            "level 1 is refused"
        );
    }
}

#[test]
fn gpu_device_choice() {
    let Some(g) = gpu("gpu_device_choice") else {
        return;
    };
    let model = Denoiser::init(tiny_config(None), 60).unwrap();
    let engine = device::open(model.clone(), DeviceChoice::Gpu).unwrap();
    assert_eq!(engine.device_name(), g.name());
    // `auto` never takes a software adapter unless told to.
    if g.is_software() && !forcing::gpu::software_allowed_by_env() {
        let engine = device::open(model, DeviceChoice::Auto).unwrap();
        assert!(
            engine.device_name().starts_with("cpu"),
            "auto chose {}",
            engine.device_name()
        );
    }
}

#[test]
fn gpu_anomaly_sweep_in_chunks_matches_cpu() {
    // 30 windows × 3 levels × 4 steps × 3 modalities = 1080 corruptions:
    // two chunks of at most 1024, the second one partly padding.
    let (mut cpu, Some(mut gpu)) = pair(
        "gpu_anomaly_sweep_in_chunks_matches_cpu",
        Prediction::VPrediction,
        70,
    ) else {
        return;
    };
    let cfg = cpu.model().config.clone();
    let (batch, steps) = (30, 4);
    let mut rng = Rng::new(71);
    let x = randn(&mut rng, batch * steps * cfg.feature_dim(), 1.0);
    let opts = AnomalyOptions {
        levels: vec![3, 100, 900],
        scoring: Scoring::Sweep,
        samples: 1,
        seed: 72,
    };
    let want = cpu.anomaly(&x, batch, steps, None, &opts).unwrap();
    let got = gpu.anomaly(&x, batch, steps, None, &opts).unwrap();
    assert_close("chunked sweep", &got.score, &want.score, TOL);
    assert_eq!(got.argmax, want.argmax);
}

#[test]
fn gpu_forward_matches_cpu_on_the_small_preset() {
    // Realistic widths: D = 149, D_in = 341, d = 128, 4 heads of 32, MLP 512.
    let Some(g) = gpu("gpu_forward_matches_cpu_on_the_small_preset") else {
        return;
    };
    let model = Denoiser::init(forcing::presets::small(), 80).unwrap();
    let cfg = model.config.clone();
    let mut gpu = GpuDenoiser::new(model.clone(), g).unwrap();
    let mut cpu = CpuDenoiser::new(model);
    let (batch, steps) = (2, 10);
    let mut rng = Rng::new(81);
    let x = randn(&mut rng, batch * steps * cfg.feature_dim(), 1.0);
    let levels: Vec<u32> = (0..batch * steps * cfg.n_modalities())
        .map(|_| rng.below(cfg.levels as u64 + 1) as u32)
        .collect();
    let mut want = vec![0.0; x.len()];
    cpu.forward(&x, &levels, batch, steps, &mut want).unwrap();
    let mut got = vec![f32::NAN; x.len()];
    gpu.forward(&x, &levels, batch, steps, &mut got).unwrap();
    assert_close("small preset forward", &got, &want, TOL);
}
