//! The composed FDP forward (SPEC §8) against the naive f64 reference, the
//! zero-init identity with the base, and the FDP model in the sampler.

mod common;
mod fdp_common;

use common::{fresh_seed, random_config, random_model, rel_err64, to_f64};
use fdp_common::{random_fdp, RefFdp};
use forcing::backend::Forward;
use forcing::config::{Config, Modality, Prediction, Role};
use forcing::cpu::CpuDenoiser;
use forcing::fdp::{format, BaseView, CpuFdp};
use forcing::level::{Block, Blocks};
use forcing::rng::Rng;
use forcing::sampler::{sample, SampleOptions};

/// A random config with at least two modalities, so one can be hidden.
fn config(rng: &mut Rng, p: Prediction) -> Config {
    let mut c = random_config(rng, p);
    if c.modalities.len() < 2 {
        c.modalities.push(Modality {
            name: "extra".into(),
            dim: 1 + rng.below(4) as usize,
            role: Role::Observation,
            relative_to: None,
            relative_axes: Default::default(),
            bounds: None,
            image: None,
        });
    }
    c
}

fn inputs(rng: &mut Rng, c: &Config, batch: usize, steps: usize) -> (Vec<f32>, Vec<u32>) {
    let x = rng.normals(batch * steps * c.feature_dim());
    let levels = (0..batch * steps * c.n_modalities())
        .map(|_| rng.below(c.levels as u64 + 1) as u32)
        .collect();
    (x, levels)
}

#[test]
fn composed_forward_matches_the_naive_reference() {
    let mut rng = Rng::new(fresh_seed("fdp forward"));
    for _ in 0..6 {
        let c = config(&mut rng, Prediction::Epsilon);
        let base = random_model(c.clone(), rng.next_u64());
        let fdp = random_fdp(base, &mut rng, true);
        let reference = RefFdp::from_bytes(&format::to_bytes(&fdp).unwrap());
        let (batch, steps) = (
            1 + rng.below(3) as usize,
            1 + rng.below(c.max_len as u64) as usize,
        );
        let (x, levels) = inputs(&mut rng, &c, batch, steps);
        let mut engine = CpuFdp::new(fdp);
        let mut out = vec![0.0f32; x.len()];
        engine.forward(&x, &levels, batch, steps, &mut out).unwrap();
        let want = reference.forward(&to_f64(&x), &levels, steps);
        let e = rel_err64(&out, &want);
        // f32 arithmetic alone, through two trunks: layer norms over as
        // few as 2 features are ill-conditioned, and one case in about a
        // thousand reaches 2.6e-5 (tests/forward.rs allows the plain
        // forward as much); a wrong formula is off by 1e-2 or more.
        assert!(e < 5e-5, "rel err {e} (B={batch}, T={steps})");
        // The workspace is reused on a second call of the same shape.
        let mut again = vec![0.0f32; x.len()];
        engine
            .forward(&x, &levels, batch, steps, &mut again)
            .unwrap();
        assert_eq!(out, again);
    }
}

/// With every `Z_i` zero, `h += Z_i(r)` adds exact zeros and the base part
/// runs the ops of `CpuDenoiser` in its order on the same tokens, so the
/// output is the base's on the base view bit for bit — not just to f32
/// rounding. The hidden modalities' values must not matter at all.
#[test]
fn zero_init_equals_the_base_bit_for_bit() {
    let mut rng = Rng::new(fresh_seed("fdp zero init"));
    for _ in 0..6 {
        let p = [
            Prediction::Epsilon,
            Prediction::VPrediction,
            Prediction::Sample,
        ][rng.below(3) as usize];
        let c = config(&mut rng, p);
        let base = random_model(c.clone(), rng.next_u64());
        let fdp = random_fdp(base.clone(), &mut rng, false);
        let hidden = fdp.fdp.hidden.clone();
        let (batch, steps) = (
            1 + rng.below(9) as usize,
            1 + rng.below(c.max_len as u64) as usize,
        );
        let (x, levels) = inputs(&mut rng, &c, batch, steps);
        let mut composed = CpuFdp::new(fdp);
        let mut out = vec![0.0f32; x.len()];
        composed
            .forward(&x, &levels, batch, steps, &mut out)
            .unwrap();
        let mut plain = BaseView::new(Box::new(CpuDenoiser::new(base)), &hidden).unwrap();
        let mut want = vec![0.0f32; x.len()];
        plain.forward(&x, &levels, batch, steps, &mut want).unwrap();
        assert_eq!(out, want, "the composed output differs from the base");
        // By hand: the base view has zeros at level K on hidden entries.
        let mut xb = x.clone();
        let mut lb = levels.clone();
        forcing::fdp::apply_base_view(&c, &composed.fdp().hidden, &mut xb, &mut lb);
        let mut direct = CpuDenoiser::new(composed.fdp().base.clone());
        let mut d_out = vec![0.0f32; x.len()];
        direct.forward(&xb, &lb, batch, steps, &mut d_out).unwrap();
        assert_eq!(out, d_out);
        assert!(lb.iter().any(|&l| l as usize == c.levels));
    }
}

#[test]
fn fdp_samples_like_its_base_at_init_and_refuses_bad_shapes() {
    let mut rng = Rng::new(11);
    let c = config(&mut rng, Prediction::VPrediction);
    let base = random_model(c.clone(), 5);
    let fdp = random_fdp(base.clone(), &mut rng, false);
    let hidden = fdp.fdp.hidden.clone();
    let (batch, steps, m) = (2, c.max_len.min(4), c.n_modalities());
    let x = rng.normals(batch * steps * c.feature_dim());
    let mut codes = vec![1i32; batch * steps * m];
    codes[0] = 0;
    let blocks = Blocks::from_codes([batch, steps, m], &codes, None, c.levels).unwrap();
    assert_eq!(blocks.count(Block::Condition), 1);
    let noise = rng.normals(x.len());
    let opts = SampleOptions::defaults(c.prediction(), 10);
    let mut composed = CpuFdp::new(fdp);
    let got = sample(&mut composed, &x, &blocks, Some(&noise), &opts).unwrap();
    let mut plain = BaseView::new(Box::new(CpuDenoiser::new(base)), &hidden).unwrap();
    let want = sample(&mut plain, &x, &blocks, Some(&noise), &opts).unwrap();
    assert_eq!(got, want);

    let mut out = vec![0.0f32; x.len()];
    let bad_levels = vec![c.levels as u32 + 1; batch * steps * m];
    let err = composed
        .forward(&x, &bad_levels, batch, steps, &mut out)
        .unwrap_err()
        .to_string();
    assert!(err.contains("outside") && !err.contains('\n'), "{err}");
    let err = composed
        .forward(&x[1..], &bad_levels, batch, steps, &mut out)
        .unwrap_err()
        .to_string();
    assert!(err.contains("x has"), "{err}");
}
