//! Parity with PyTorch + diffusers through the golden files of
//! `tests/fixtures/golden/` (one fixed small model; see its README).

mod common;

use common::*;
use forcing::anomaly::{anomaly, AnomalyOptions, Scoring};
use forcing::backend::Forward;
use forcing::checkpoint;
use forcing::cpu::CpuDenoiser;
use forcing::level::Blocks;
use forcing::sampler::{sample, SampleOptions};
use forcing::schedule::Schedule;

/// The forward, the sampler and the anomaly score against the golden files
/// again with the AVX2 and the scalar kernels.
#[test]
fn golden_on_narrower_isas() {
    on_narrower_isas(&[
        "the_isa_is_capped",
        "eval_matches_golden",
        "sample_matches_golden_with_blocks",
        "all_target_sample_matches_diffusers",
        "anomaly_matches_golden",
    ]);
}

#[test]
fn the_isa_is_capped() {
    check_isa_cap();
}

fn model() -> CpuDenoiser {
    CpuDenoiser::new(checkpoint::load(&golden("denoiser.safetensors")).unwrap())
}

#[test]
fn schedule_matches_golden_json() {
    let text = std::fs::read_to_string(golden("schedule_1000_200.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let abar: Vec<f64> = v["abar"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let levels: Vec<usize> = v["levels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    let s = Schedule::cosine(1000);
    assert_eq!(abar.len(), 1001);
    for (k, (&want, &got)) in abar.iter().zip(&s.abar).enumerate() {
        let rel = (got as f64 - want).abs() / want;
        assert!(rel < 1e-7, "abar({k}) = {got}, golden {want}");
    }
    assert_eq!(s.trailing_steps(200).unwrap(), levels);
}

#[test]
fn eval_matches_golden() {
    let mut m = model();
    let mut inp = read("eval_input.safetensors");
    let (shape, x) = f32s(&mut inp, "x");
    let (_, lv) = i32s(&mut inp, "levels");
    let lv: Vec<u32> = lv.iter().map(|&v| v as u32).collect();
    let mut out = vec![f32::NAN; x.len()];
    m.forward(&x, &lv, shape[0], shape[1], &mut out).unwrap();
    let mut want = read("eval_output.safetensors");
    let (_, o) = f32s(&mut want, "output");
    let e = rel_err(&out, &o);
    assert!(e < 1e-5, "eval output rel err {e}");
}

#[test]
fn sample_matches_golden_with_blocks() {
    let mut m = model();
    let mut inp = read("sample_input.safetensors");
    let (shape, x) = f32s(&mut inp, "x");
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
        let got = sample(&mut m, &x, &blocks, Some(&noise), &opts).unwrap();
        let (_, w) = f32s(&mut want, name);
        let e = rel_err(&got, &w);
        assert!(e < 1e-4, "{name}: rel err {e}");
        assert_eq!(got.len(), shape.iter().product::<usize>());
    }
}

#[test]
fn all_target_sample_matches_diffusers() {
    let mut m = model();
    let mut f = read("sample_all_targets_20steps.safetensors");
    let (shape, noise) = f32s(&mut f, "noise");
    let (_, want) = f32s(&mut f, "x");
    let blocks = Blocks::filled(shape[0], shape[1], 4, forcing::level::Block::Target);
    let opts = SampleOptions {
        steps: 20,
        eta: 0.0,
        min_sigma: 0.0,
        clip: None,
        seed: 0,
    };
    let x = vec![0.0; noise.len()];
    let got = sample(&mut m, &x, &blocks, Some(&noise), &opts).unwrap();
    let e = rel_err(&got, &want);
    assert!(e < 1e-4, "rel err {e}");
}

#[test]
fn anomaly_matches_golden() {
    let mut m = model();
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
        let got = anomaly(&mut m, &x, shape[0], shape[1], Some(&noise), &opts).unwrap();
        let (_, w) = f32s(&mut want, name);
        let e = rel_err(&got.score, &w);
        assert!(e < 1e-5, "{name}: rel err {e}");
    }
}
