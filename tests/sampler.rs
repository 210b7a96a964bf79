//! DDIM sampler invariants and an independent closed-form DDIM loop in f64.

mod common;

use common::reference::{abar, x0_eps, RefModel};
use common::*;
use forcing::backend::Forward;
use forcing::checkpoint;
use forcing::config::Prediction;
use forcing::cpu::CpuDenoiser;
use forcing::level::{Block, Blocks};
use forcing::rng::Rng;
use forcing::sampler::{sample, SampleOptions};

fn random_blocks(rng: &mut Rng, batch: usize, steps: usize, m: usize, k: usize) -> Blocks {
    let codes: Vec<i32> = (0..batch * steps * m)
        .map(|_| rng.below(3) as i32)
        .collect();
    let levels: Vec<i32> = (0..batch * steps * m)
        .map(|_| rng.below(k as u64 / 10 + 1) as i32)
        .collect();
    Blocks::from_codes([batch, steps, m], &codes, Some(&levels), k).unwrap()
}

#[test]
fn conditions_come_back_bit_identical_and_discards_stay_noise() {
    let seed = fresh_seed("sampler-blocks");
    let mut rng = Rng::new(seed);
    for p in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ] {
        let cfg = random_config(&mut rng, p);
        let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), rng.next_u64()));
        let (batch, steps) = (2, cfg.max_len);
        let blocks = random_blocks(&mut rng, batch, steps, cfg.n_modalities(), cfg.levels);
        let x = rng.normals(batch * steps * cfg.feature_dim());
        let noise = rng.normals(x.len());
        let opts = SampleOptions {
            steps: 7,
            eta: 0.5,
            min_sigma: 0.0,
            clip: Some(4.0),
            seed: rng.next_u64(),
        };
        let out = sample(&mut cpu, &x, &blocks, Some(&noise), &opts).unwrap();
        let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
        for bt in 0..batch * steps {
            for (mi, span) in cfg.spans().into_iter().enumerate() {
                let r = bt * dx + span.start..bt * dx + span.end;
                match blocks.block[bt * m + mi] {
                    Block::Condition => assert_eq!(
                        out[r.clone()]
                            .iter()
                            .map(|v| v.to_bits())
                            .collect::<Vec<_>>(),
                        x[r].iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                    ),
                    Block::Discard => assert_eq!(&out[r.clone()], &noise[r]),
                    Block::Target => assert!(out[r].iter().all(|v| v.is_finite())),
                }
            }
        }
    }
}

/// The noise of a stochastic run: η, the floor under σ, and the seed whose
/// stream gives each noisy step's z.
#[derive(Clone, Copy)]
struct Noisy {
    eta: f64,
    min_sigma: f64,
    seed: u64,
}

const DETERMINISTIC: Noisy = Noisy {
    eta: 0.0,
    min_sigma: 0.0,
    seed: 0,
};

/// DDIM with every entry a target, written out in f64 from SPEC §4 over the
/// reference model; σ = max(η·σ_DDIM, floor).
fn closed_form(
    reference: &RefModel,
    noise: &[f32],
    batch: usize,
    steps: usize,
    s: usize,
    clip: Option<f64>,
    noisy: Noisy,
) -> Vec<f64> {
    let c = &reference.cfg;
    let k = c.levels;
    let ab = abar(k);
    let stride = k as f64 / s as f64;
    let mut trail: Vec<usize> = (0..s)
        .map(|j| (k as f64 - j as f64 * stride).round_ties_even() as usize)
        .collect();
    trail.push(0);
    let mut x = to_f64(noise);
    let m_count = c.modalities.len();
    let mut rng = Rng::new(noisy.seed);
    for w in trail.windows(2) {
        let (from, to) = (w[0], w[1]);
        let levels = vec![from as u32; batch * steps * m_count];
        let o = reference.forward(&x, &levels, batch, steps);
        let (a, a_next) = (ab[from], ab[to]);
        let sigma =
            (noisy.eta * ((1.0 - a_next) / (1.0 - a)).sqrt() * (1.0 - a / a_next).max(0.0).sqrt())
                .max(noisy.min_sigma);
        let z = if sigma > 0.0 {
            rng.normals(x.len())
        } else {
            vec![0.0; x.len()]
        };
        for i in 0..x.len() {
            let (mut x0, eps) = x0_eps(c.prediction(), a, x[i], o[i]);
            if let Some(cl) = clip {
                x0 = x0.clamp(-cl, cl);
            }
            x[i] = a_next.sqrt() * x0
                + (1.0 - a_next - sigma * sigma).max(0.0).sqrt() * eps
                + sigma * z[i] as f64;
        }
    }
    x
}

#[test]
fn all_target_run_equals_closed_form_ddim() {
    let seed = fresh_seed("sampler-closed-form");
    let mut rng = Rng::new(seed);
    for (p, clip) in [
        (Prediction::Epsilon, Some(3.0)),
        (Prediction::VPrediction, None),
        (Prediction::Sample, None),
    ] {
        let cfg = random_config(&mut rng, p);
        let model = random_model(cfg.clone(), rng.next_u64());
        let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
        let mut cpu = CpuDenoiser::new(model);
        let (batch, steps) = (2, 1 + rng.below(cfg.max_len as u64) as usize);
        let s = 1 + rng.below(12.min(cfg.levels as u64)) as usize;
        let noise = rng.normals(batch * steps * cfg.feature_dim());
        let blocks = Blocks::filled(batch, steps, cfg.n_modalities(), Block::Target);
        let opts = SampleOptions {
            steps: s,
            eta: 0.0,
            min_sigma: 0.0,
            clip: clip.map(|c| c as f32),
            seed: 0,
        };
        let got = sample(
            &mut cpu,
            &vec![0.0; noise.len()],
            &blocks,
            Some(&noise),
            &opts,
        )
        .unwrap();
        let want = closed_form(&reference, &noise, batch, steps, s, clip, DETERMINISTIC);
        let e = rel_err64(&got, &want);
        assert!(e < 1e-4, "{p:?} S={s}: rel err {e}");
    }
}

/// With η > 0 and a floor under σ (as `dppo` samples) the run is the closed
/// form with each step's z drawn from the seed's stream in order.
#[test]
fn a_floor_under_sigma_equals_closed_form_stochastic_ddim() {
    let seed = fresh_seed("sampler-min-sigma");
    let mut rng = Rng::new(seed);
    for (eta, min_sigma) in [(0.0, 0.1), (1.0, 0.05), (0.5, 0.3)] {
        let cfg = random_config(&mut rng, Prediction::VPrediction);
        let model = random_model(cfg.clone(), rng.next_u64());
        let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
        let mut cpu = CpuDenoiser::new(model);
        let (batch, steps) = (2, 1 + rng.below(cfg.max_len as u64) as usize);
        let s = 1 + rng.below(8.min(cfg.levels as u64)) as usize;
        let noise = rng.normals(batch * steps * cfg.feature_dim());
        let blocks = Blocks::filled(batch, steps, cfg.n_modalities(), Block::Target);
        let opts = SampleOptions {
            steps: s,
            eta,
            min_sigma,
            clip: None,
            seed: rng.next_u64(),
        };
        let zero = vec![0.0; noise.len()];
        let got = sample(&mut cpu, &zero, &blocks, Some(&noise), &opts).unwrap();
        let noisy = Noisy {
            eta: eta as f64,
            min_sigma: min_sigma as f64,
            seed: opts.seed,
        };
        let want = closed_form(&reference, &noise, batch, steps, s, None, noisy);
        let e = rel_err64(&got, &want);
        assert!(e < 1e-4, "eta {eta}, floor {min_sigma}, S={s}: rel err {e}");
        // The floor is felt: without it the run differs.
        let plain = SampleOptions {
            min_sigma: 0.0,
            ..opts
        };
        assert_ne!(
            sample(&mut cpu, &zero, &blocks, Some(&noise), &plain).unwrap(),
            got
        );
    }
}

#[test]
fn eta_zero_is_deterministic_and_eta_positive_follows_the_seed() {
    let seed = fresh_seed("sampler-eta");
    let mut rng = Rng::new(seed);
    let cfg = random_config(&mut rng, Prediction::VPrediction);
    let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), seed));
    let (batch, steps) = (2, cfg.max_len);
    let blocks = Blocks::filled(batch, steps, cfg.n_modalities(), Block::Target);
    let x = vec![0.0; batch * steps * cfg.feature_dim()];
    let noise = rng.normals(x.len());
    let run = |cpu: &mut CpuDenoiser, eta: f32, seed: u64, noise: Option<&[f32]>| {
        sample(
            cpu,
            &x,
            &blocks,
            noise,
            &SampleOptions {
                steps: 5,
                eta,
                min_sigma: 0.0,
                clip: None,
                seed,
            },
        )
        .unwrap()
    };
    // η = 0 with given noise: the seed plays no part.
    assert_eq!(
        run(&mut cpu, 0.0, 1, Some(&noise)),
        run(&mut cpu, 0.0, 2, Some(&noise))
    );
    // Drawn noise follows the seed.
    assert_eq!(run(&mut cpu, 0.0, 3, None), run(&mut cpu, 0.0, 3, None));
    assert_ne!(run(&mut cpu, 0.0, 3, None), run(&mut cpu, 0.0, 4, None));
    // η > 0 adds seeded z each step.
    assert_eq!(
        run(&mut cpu, 1.0, 5, Some(&noise)),
        run(&mut cpu, 1.0, 5, Some(&noise))
    );
    assert_ne!(
        run(&mut cpu, 1.0, 5, Some(&noise)),
        run(&mut cpu, 1.0, 6, Some(&noise))
    );
}

#[test]
fn rejects_bad_options() {
    let mut rng = Rng::new(9);
    let cfg = random_config(&mut rng, Prediction::Epsilon);
    let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), 9));
    let blocks = Blocks::filled(1, 1, cfg.n_modalities(), Block::Target);
    let x = vec![0.0; cfg.feature_dim()];
    let mut bad = |opts: SampleOptions| {
        sample(&mut cpu, &x, &blocks, None, &opts)
            .unwrap_err()
            .to_string()
    };
    assert!(bad(SampleOptions {
        steps: 0,
        eta: 0.0,
        min_sigma: 0.0,
        clip: None,
        seed: 0
    })
    .contains("steps"));
    assert!(bad(SampleOptions {
        steps: cfg.levels + 1,
        eta: 0.0,
        min_sigma: 0.0,
        clip: None,
        seed: 0
    })
    .contains("steps"));
    assert!(bad(SampleOptions {
        steps: 2,
        eta: -1.0,
        min_sigma: 0.0,
        clip: None,
        seed: 0
    })
    .contains("eta"));
    assert!(bad(SampleOptions {
        steps: 2,
        eta: 0.0,
        min_sigma: 0.0,
        clip: Some(0.0),
        seed: 0
    })
    .contains("clip"));
    let _ = cpu.model();
}

#[test]
fn trailing_steps_follow_the_spec() {
    let s = forcing::schedule::Schedule::cosine(1000);
    let lv = s.trailing_steps(200).unwrap();
    assert_eq!(lv.len(), 201);
    assert_eq!(&lv[..3], &[1000, 995, 990]);
    assert_eq!(&lv[198..], &[10, 5, 0]);
    // K/S = 62.5: half-way values round to even, as numpy does.
    let lv = s.trailing_steps(16).unwrap();
    assert_eq!(&lv[..4], &[1000, 938, 875, 812]);
    assert_eq!(s.trailing_steps(1).unwrap(), vec![1000, 0]);
}
