//! The GPU path against the PyTorch + diffusers golden files of
//! `tests/fixtures/golden/` (the same cases and bounds as `tests/golden.rs`):
//! an independent reference, not just agreement with the CPU path.

mod common;
mod gpu_common;

use common::{f32s, golden, i32s, read, rel_err};
use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::backend::{Engine, Forward};
use forcing::checkpoint;
use forcing::gpu::GpuDenoiser;
use forcing::level::{Block, Blocks};
use forcing::sampler::SampleOptions;

fn model(test: &str) -> Option<GpuDenoiser> {
    let g = gpu_common::gpu(test)?;
    let m = checkpoint::load(&golden("denoiser.safetensors")).unwrap();
    Some(GpuDenoiser::new(m, g).unwrap())
}

#[test]
fn gpu_eval_matches_golden() {
    let Some(mut m) = model("gpu_eval_matches_golden") else {
        return;
    };
    let mut inp = read("eval_input.safetensors");
    let (shape, x) = f32s(&mut inp, "x");
    let (_, lv) = i32s(&mut inp, "levels");
    let lv: Vec<u32> = lv.iter().map(|&v| v as u32).collect();
    let mut out = vec![f32::NAN; x.len()];
    m.forward(&x, &lv, shape[0], shape[1], &mut out).unwrap();
    let (_, o) = f32s(&mut read("eval_output.safetensors"), "output");
    let e = rel_err(&out, &o);
    assert!(e < 1e-5, "eval output rel err {e}");
}

#[test]
fn gpu_sample_matches_golden() {
    let Some(mut m) = model("gpu_sample_matches_golden") else {
        return;
    };
    let mut inp = read("sample_input.safetensors");
    let (_, x) = f32s(&mut inp, "x");
    let (bshape, codes) = i32s(&mut inp, "block");
    let (_, lv) = i32s(&mut inp, "levels");
    let (_, noise) = f32s(&mut inp, "noise");
    let blocks =
        Blocks::from_codes([bshape[0], bshape[1], bshape[2]], &codes, Some(&lv), 1000).unwrap();
    let mut want = read("sample_output_20steps.safetensors");
    for (name, clip) in [("clip_off", None), ("clip_3", Some(3.0))] {
        let opts = SampleOptions {
            steps: 20,
            eta: 0.0,
            min_sigma: 0.0,
            clip,
            seed: 0,
        };
        let got = m.sample(&x, &blocks, Some(&noise), &opts).unwrap();
        let (_, w) = f32s(&mut want, name);
        let e = rel_err(&got, &w);
        assert!(e < 1e-4, "{name}: rel err {e}");
    }
    let mut f = read("sample_all_targets_20steps.safetensors");
    let (shape, noise) = f32s(&mut f, "noise");
    let (_, want) = f32s(&mut f, "x");
    let blocks = Blocks::filled(shape[0], shape[1], 4, Block::Target);
    let opts = SampleOptions {
        steps: 20,
        eta: 0.0,
        min_sigma: 0.0,
        clip: None,
        seed: 0,
    };
    let got = m
        .sample(&vec![0.0; noise.len()], &blocks, Some(&noise), &opts)
        .unwrap();
    let e = rel_err(&got, &want);
    assert!(
        e < 1e-4,
        "all targets (diffusers DDIMScheduler): rel err {e}"
    );
}

#[test]
fn gpu_anomaly_matches_golden() {
    let Some(mut m) = model("gpu_anomaly_matches_golden") else {
        return;
    };
    let mut inp = read("anomaly_input.safetensors");
    let (shape, x) = f32s(&mut inp, "x");
    let (_, noise) = f32s(&mut inp, "noise");
    let mut want = read("anomaly_output_levels_50_150_300.safetensors");
    for (name, scoring) in [("sweep", Scoring::Sweep), ("global", Scoring::Global)] {
        let opts = AnomalyOptions {
            levels: vec![50, 150, 300],
            scoring,
            samples: 1,
            seed: 0,
        };
        let got = m
            .anomaly(&x, shape[0], shape[1], Some(&noise), &opts)
            .unwrap();
        let (_, w) = f32s(&mut want, name);
        let e = rel_err(&got.score, &w);
        assert!(e < 1e-5, "{name}: rel err {e}");
    }
}
