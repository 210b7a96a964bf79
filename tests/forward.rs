//! The CPU forward against the independent naive f64 reference on random
//! configs, shapes and levels.

mod common;

use common::reference::RefModel;
use common::*;
use forcing::backend::Forward;
use forcing::checkpoint;
use forcing::config::Prediction;
use forcing::cpu::{CpuDenoiser, Precision};
use forcing::rng::Rng;

#[test]
fn forward_matches_f64_reference_on_random_configs() {
    let seed = fresh_seed("forward");
    let mut rng = Rng::new(seed);
    for case in 0..12 {
        let cfg = random_config(&mut rng, Prediction::Epsilon);
        let model = random_model(cfg.clone(), rng.next_u64());
        let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
        let mut cpu = CpuDenoiser::new(model);
        // Two shapes per model: the workspace must follow shape changes.
        for _ in 0..2 {
            let (e, batch, steps) = random_shape_err(&mut rng, &mut cpu, &reference);
            eprintln!("case {case}: rel err {e:.2e}");
            // f32 arithmetic alone: layer norms over as few as 2 features
            // are ill-conditioned (over 3600 random cases the largest was
            // 1.0e-5); a wrong formula is off by 1e-2 or more.
            assert!(
                e < 5e-5,
                "case {case}: rel err {e} (cfg {cfg:?}, B={batch}, T={steps})"
            );
        }
    }
}

/// `--device cpu-f16`: the forward on f16 linear weights matches the f64
/// reference run on the same weights rounded to f16 (by the tests' own
/// rounding), as closely as the f32 forward matches it on the originals.
#[test]
fn f16_weights_forward_matches_f64_reference_on_rounded_weights() {
    let seed = fresh_seed("forward f16");
    let mut rng = Rng::new(seed);
    for case in 0..6 {
        let cfg = random_config(&mut rng, Prediction::VPrediction);
        let model = random_model(cfg.clone(), rng.next_u64());
        let mut rounded = model.clone();
        for l in model.layout.linears() {
            for v in &mut rounded.params[l.w..l.w + l.out * l.inp] {
                *v = to_f16_and_back(*v);
            }
        }
        let reference = RefModel::from_bytes(&checkpoint::to_bytes(&rounded).unwrap());
        let mut cpu = match CpuDenoiser::with_precision(model, Precision::F16) {
            Ok(cpu) => cpu,
            Err(e) => {
                eprintln!("notice: f16 weights refused on this CPU ({e})");
                return;
            }
        };
        let (e, batch, steps) = random_shape_err(&mut rng, &mut cpu, &reference);
        assert!(
            e < 5e-5,
            "case {case}: rel err {e} (cfg {cfg:?}, B={batch}, T={steps})"
        );
    }
}

/// `--device cpu-bf16`: every product's weights and inputs are rounded to
/// bf16, so no exact reference exists; the forward stays near the f64
/// reference on the f32 weights, and away from it, so the bf16 path ran.
/// Random models are sensitive to rounding: the f64 reference on the same
/// weights rounded to bf16, inputs exact, is off by as much (a few 1e-3
/// typically, 5e-2 in the tail), so the bound is on the median of the
/// cases and a loose one on each (a wrong kernel is off by O(1)). Heads are
/// at least 32 wide: a LayerNorm over a few values flips with any rounding.
#[test]
fn bf16_forward_stays_near_the_f64_reference() {
    let seed = fresh_seed("forward bf16");
    let mut rng = Rng::new(seed);
    let mut errs = Vec::new();
    for case in 0..9 {
        let mut cfg = random_config(&mut rng, Prediction::VPrediction);
        cfg.d_model = cfg.n_heads * (cfg.d_model / cfg.n_heads).max(32);
        let model = random_model(cfg.clone(), rng.next_u64());
        let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
        let mut cpu = match CpuDenoiser::with_precision(model, Precision::Bf16) {
            Ok(cpu) => cpu,
            Err(e) => {
                eprintln!("notice: bf16 refused on this CPU ({e})");
                assert!(e.to_string().contains("AVX-512 BF16"), "{e}");
                return;
            }
        };
        let (e, batch, steps) = random_shape_err(&mut rng, &mut cpu, &reference);
        assert!(
            e > 1e-4 && e < 0.2,
            "case {case}: rel err {e} (cfg {cfg:?}, B={batch}, T={steps})"
        );
        errs.push(e);
    }
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    assert!(median < 1.5e-2, "median rel err {median} over {errs:?}");
}

/// The relative error of `cpu` against `reference` on a random batch,
/// window length, input and levels; with the batch and window length.
fn random_shape_err(
    rng: &mut Rng,
    cpu: &mut CpuDenoiser,
    reference: &RefModel,
) -> (f64, usize, usize) {
    let cfg = cpu.model().config.clone();
    let batch = 1 + rng.below(4) as usize;
    let steps = 1 + rng.below(cfg.max_len as u64) as usize;
    let x = rng.normals(batch * steps * cfg.feature_dim());
    let levels: Vec<u32> = (0..batch * steps * cfg.n_modalities())
        .map(|_| rng.below(cfg.levels as u64 + 1) as u32)
        .collect();
    let mut out = vec![f32::NAN; x.len()];
    cpu.forward(&x, &levels, batch, steps, &mut out).unwrap();
    let want = reference.forward(&to_f64(&x), &levels, batch, steps);
    (rel_err64(&out, &want), batch, steps)
}

#[test]
fn forward_is_exact_at_small_levels() {
    // With levels ≤ 10 the embedding arguments are exact enough that only
    // f32 arithmetic separates the two implementations.
    let seed = fresh_seed("forward-small-levels");
    let mut rng = Rng::new(seed);
    let cfg = random_config(&mut rng, Prediction::Epsilon);
    let model = random_model(cfg.clone(), seed);
    let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
    let mut cpu = CpuDenoiser::new(model);
    let (batch, steps) = (3, cfg.max_len);
    let x = rng.normals(batch * steps * cfg.feature_dim());
    let levels: Vec<u32> = (0..batch * steps * cfg.n_modalities())
        .map(|_| rng.below(11) as u32)
        .collect();
    let mut out = vec![f32::NAN; x.len()];
    cpu.forward(&x, &levels, batch, steps, &mut out).unwrap();
    let e = rel_err64(&out, &reference.forward(&to_f64(&x), &levels, batch, steps));
    assert!(e < 2e-6, "rel err {e}");
}

#[test]
fn forward_rejects_bad_shapes_and_levels() {
    let mut rng = Rng::new(1);
    let cfg = random_config(&mut rng, Prediction::Epsilon);
    let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), 1));
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let mut out = vec![0.0; dx];
    let too_long = cfg.max_len + 1;
    let x = vec![0.0; too_long * dx];
    let mut out_long = vec![0.0; too_long * dx];
    let err = cpu
        .forward(&x, &vec![0; too_long * m], 1, too_long, &mut out_long)
        .unwrap_err();
    assert!(
        err.to_string().contains("max_len") || err.to_string().contains("1 to"),
        "{err}"
    );
    let err = cpu
        .forward(
            &vec![0.0; dx],
            &vec![cfg.levels as u32 + 1; m],
            1,
            1,
            &mut out,
        )
        .unwrap_err();
    assert!(err.to_string().contains("outside"), "{err}");
    let err = cpu
        .forward(&vec![0.0; dx + 1], &vec![0; m], 1, 1, &mut out)
        .unwrap_err();
    assert!(err.to_string().contains("x has"), "{err}");
}

#[test]
fn large_batches_agree_with_one_window_at_a_time() {
    // B = 61 splits the batch into one part per thread (uneven on two
    // threads), each on faer's packed gemm; B = 1 runs the short-product
    // kernel. Both must give the same windows, at the parts' edges too.
    let seed = fresh_seed("forward-large-batch");
    let mut rng = Rng::new(seed);
    let cfg = forcing::presets::small();
    let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), seed));
    let (batch, steps, dx) = (61, 10, cfg.feature_dim());
    let x = rng.normals(batch * steps * dx);
    let levels: Vec<u32> = (0..batch * steps * cfg.n_modalities())
        .map(|_| rng.below(1001) as u32)
        .collect();
    let mut all = vec![f32::NAN; x.len()];
    cpu.forward(&x, &levels, batch, steps, &mut all).unwrap();
    let m = cfg.n_modalities();
    for b in (0..batch).step_by(7).chain([29, 30, 31, batch - 1]) {
        let mut one = vec![f32::NAN; steps * dx];
        cpu.forward(
            &x[b * steps * dx..(b + 1) * steps * dx],
            &levels[b * steps * m..(b + 1) * steps * m],
            1,
            steps,
            &mut one,
        )
        .unwrap();
        let e = rel_err(&all[b * steps * dx..(b + 1) * steps * dx], &one);
        assert!(e < 1e-5, "window {b}: rel err {e}");
    }
}

#[test]
fn mid_size_batches_match_the_f64_reference() {
    // B = 9 windows of T = 10: 90 rows. On AVX-512 the batch runs as two
    // uneven parts (40 and 50 rows), each on the short-product kernel on its
    // own thread; on AVX2 as one product on the kernel shared by the team.
    // B = 13 (130 rows) puts each AVX-512 part past 48 rows, the kernel's
    // taller tiles.
    let seed = fresh_seed("forward-mid-batch");
    let mut rng = Rng::new(seed);
    let cfg = forcing::presets::small();
    let model = random_model(cfg.clone(), seed);
    let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
    let mut cpu = CpuDenoiser::new(model);
    for batch in [9, 13] {
        let steps = 10;
        let x = rng.normals(batch * steps * cfg.feature_dim());
        let levels: Vec<u32> = (0..batch * steps * cfg.n_modalities())
            .map(|_| rng.below(1001) as u32)
            .collect();
        let mut out = vec![f32::NAN; x.len()];
        cpu.forward(&x, &levels, batch, steps, &mut out).unwrap();
        let want = reference.forward(&to_f64(&x), &levels, batch, steps);
        let e = rel_err64(&out, &want);
        assert!(e < 5e-5, "B = {batch}: rel err {e}");
    }
}
