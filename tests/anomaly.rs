//! Anomaly scores: a constructed model whose ε̂ is known in closed form, and
//! the sweep, isolated sweep and global scores against the f64 reference on
//! random models.

mod common;

use common::reference::{abar, x0_eps, RefModel};
use common::*;
use forcing::anomaly::{anomaly, AnomalyOptions, Scoring};
use forcing::checkpoint;
use forcing::config::Prediction;
use forcing::cpu::CpuDenoiser;
use forcing::rng::Rng;

/// KL weight of level i from SPEC §4 in f64.
fn weight(ab: &[f64], i: usize) -> f64 {
    let alpha = ab[i] / ab[i - 1];
    let beta = 1.0 - alpha;
    let post = (1.0 - ab[i - 1]) / (1.0 - ab[i]) * beta;
    beta * beta / (2.0 * post * alpha * (1.0 - ab[i]))
}

#[test]
fn constant_epsilon_model_gives_closed_form_scores_and_localises() {
    // All weights zero and head.out.bias = c: the model answers ε̂ = c for
    // every entry, so D[t,m] = mean_i w(i) ‖ε_{t,m} − c_m‖² / d_m exactly.
    let seed = fresh_seed("anomaly-constructed");
    let mut rng = Rng::new(seed);
    let cfg = random_config(&mut rng, Prediction::Epsilon);
    let mut model = forcing::model::Denoiser::init(cfg.clone(), 3).unwrap();
    model.params.fill(0.0);
    let out = model.layout.head_out;
    let c: Vec<f32> = rng.normals(cfg.feature_dim());
    model.params[out.b..out.b + out.out].copy_from_slice(&c);
    let mut cpu = CpuDenoiser::new(model);
    let (batch, steps) = (2, cfg.max_len);
    let dx = cfg.feature_dim();
    let x = rng.normals(batch * steps * dx);
    let mut noise = rng.normals(x.len());
    // Plant the largest noise/answer mismatch at a known entry per batch element.
    let m_hot = rng.below(cfg.n_modalities() as u64) as usize;
    let t_hot: Vec<usize> = (0..batch)
        .map(|_| rng.below(steps as u64) as usize)
        .collect();
    for (b, &t) in t_hot.iter().enumerate() {
        for j in cfg.span(m_hot) {
            noise[(b * steps + t) * dx + j] = c[j] + 50.0;
        }
    }
    let levels = vec![2, cfg.levels / 3 + 2, cfg.levels];
    let ab = abar(cfg.levels);
    // The model ignores its input, so hiding a step changes nothing here.
    for scoring in [Scoring::Sweep, Scoring::Global, Scoring::Isolated] {
        let opts = AnomalyOptions {
            levels: levels.clone(),
            scoring,
            samples: 1,
            seed: 0,
        };
        let got = anomaly(&mut cpu, &x, batch, steps, Some(&noise), &opts).unwrap();
        let mut want = Vec::new();
        for bt in 0..batch * steps {
            for span in cfg.spans() {
                let err: f64 = span
                    .clone()
                    .map(|j| (noise[bt * dx + j] as f64 - c[j] as f64).powi(2))
                    .sum();
                let d: f64 = levels
                    .iter()
                    .map(|&i| weight(&ab, i) * err / span.len() as f64)
                    .sum::<f64>()
                    / levels.len() as f64;
                want.push(d);
            }
        }
        let e = rel_err64(&got.score, &want);
        assert!(e < 1e-5, "{scoring:?}: rel err {e}");
        for (b, &t) in t_hot.iter().enumerate() {
            assert_eq!(got.argmax[b], (t, m_hot), "{scoring:?} batch {b}");
        }
    }
}

/// SPEC §4 in f64 over the reference model.
fn reference_scores(
    r: &RefModel,
    x: &[f32],
    eps: &[f32],
    batch: usize,
    steps: usize,
    levels: &[usize],
    scoring: Scoring,
) -> Vec<f64> {
    let c = &r.cfg;
    let (dx, m_count) = (c.feature_dim(), c.modalities.len());
    let ab = abar(c.levels);
    let spans = c.spans();
    let mut score = vec![0.0; batch * steps * m_count];
    for &i in levels {
        let a = ab[i];
        let noised = |v: f32, e: f32| a.sqrt() * v as f64 + (1.0 - a).sqrt() * e as f64;
        if scoring != Scoring::Global {
            for b in 0..batch {
                for t in 0..steps {
                    for (m, span) in spans.iter().enumerate() {
                        let mut xin = to_f64(&x[b * steps * dx..(b + 1) * steps * dx]);
                        let mut lv = vec![0u32; steps * m_count];
                        for j in span.clone() {
                            xin[t * dx + j] =
                                noised(x[(b * steps + t) * dx + j], eps[(b * steps + t) * dx + j]);
                        }
                        lv[t * m_count + m] = i as u32;
                        if scoring == Scoring::Isolated {
                            // The step's other modalities at K.
                            let top = ab[c.levels];
                            for (mo, other) in spans.iter().enumerate().filter(|&(mo, _)| mo != m) {
                                for j in other.clone() {
                                    let at = (b * steps + t) * dx + j;
                                    xin[t * dx + j] = top.sqrt() * x[at] as f64
                                        + (1.0 - top).sqrt() * eps[at] as f64;
                                }
                                lv[t * m_count + mo] = c.levels as u32;
                            }
                        }
                        let o = r.forward(&xin, &lv, 1, steps);
                        let err: f64 = span
                            .clone()
                            .map(|j| {
                                (eps[(b * steps + t) * dx + j] as f64
                                    - x0_eps(c.prediction(), a, xin[t * dx + j], o[t * dx + j]).1)
                                    .powi(2)
                            })
                            .sum();
                        score[(b * steps + t) * m_count + m] +=
                            weight(&ab, i) * err / span.len() as f64 / levels.len() as f64;
                    }
                }
            }
        } else {
            let xin: Vec<f64> = x.iter().zip(eps).map(|(&v, &e)| noised(v, e)).collect();
            let o = r.forward(&xin, &vec![i as u32; batch * steps * m_count], batch, steps);
            for bt in 0..batch * steps {
                for (m, span) in spans.iter().enumerate() {
                    let err: f64 = span
                        .clone()
                        .map(|j| {
                            (eps[bt * dx + j] as f64
                                - x0_eps(c.prediction(), a, xin[bt * dx + j], o[bt * dx + j]).1)
                                .powi(2)
                        })
                        .sum();
                    score[bt * m_count + m] +=
                        weight(&ab, i) * err / span.len() as f64 / levels.len() as f64;
                }
            }
        }
    }
    score
}

#[test]
fn sweep_isolated_and_global_match_the_reference_for_every_prediction_type() {
    let seed = fresh_seed("anomaly-reference");
    let mut rng = Rng::new(seed);
    for p in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ] {
        let mut cfg = random_config(&mut rng, p);
        cfg.max_len = cfg.max_len.min(5);
        // A LayerNorm over 2 values keeps only their order, so the narrowest
        // models ignore most of a change of input; widen them (the heads
        // still divide the width) so that hiding a step shows.
        while cfg.d_model < 8 {
            cfg.d_model *= 2;
        }
        let model = random_model(cfg.clone(), rng.next_u64());
        let reference = RefModel::from_bytes(&checkpoint::to_bytes(&model).unwrap());
        let mut cpu = CpuDenoiser::new(model);
        let (batch, steps) = (2, cfg.max_len);
        let x = rng.normals(batch * steps * cfg.feature_dim());
        let eps = rng.normals(x.len());
        let levels = vec![
            2 + rng.below(cfg.levels as u64 - 1) as usize,
            cfg.levels / 2,
        ];
        let mut seen = Vec::new();
        for scoring in [Scoring::Sweep, Scoring::Global, Scoring::Isolated] {
            let opts = AnomalyOptions {
                levels: levels.clone(),
                scoring,
                samples: 1,
                seed: 0,
            };
            let got = anomaly(&mut cpu, &x, batch, steps, Some(&eps), &opts).unwrap();
            let want = reference_scores(&reference, &x, &eps, batch, steps, &levels, scoring);
            let e = rel_err64(&got.score, &want);
            assert!(e < 1e-3, "{p:?} {scoring:?} levels {levels:?}: rel err {e}");
            seen.push(want);
        }
        // With a step holding other modalities to hide, the isolated sweep
        // is another computation than the sweep (with one modality, the same).
        let sweep: Vec<f32> = seen[0].iter().map(|&v| v as f32).collect();
        let apart = rel_err64(&sweep, &seen[2]);
        if cfg.n_modalities() > 1 {
            assert!(apart > 1e-3, "{p:?}: isolated = sweep ({apart})");
        } else {
            assert!(
                apart < 1e-5,
                "{p:?}: one modality, isolated {apart} from sweep"
            );
        }
    }
}

#[test]
fn drawn_samples_are_seeded_and_averaged() {
    let mut rng = Rng::new(fresh_seed("anomaly-samples"));
    let cfg = random_config(&mut rng, Prediction::VPrediction);
    let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), 5));
    let steps = cfg.max_len;
    let x = rng.normals(steps * cfg.feature_dim());
    let opts = |samples, seed| AnomalyOptions {
        levels: vec![10.min(cfg.levels)],
        scoring: Scoring::Global,
        samples,
        seed,
    };
    let a = anomaly(&mut cpu, &x, 1, steps, None, &opts(3, 1)).unwrap();
    let b = anomaly(&mut cpu, &x, 1, steps, None, &opts(3, 1)).unwrap();
    let c = anomaly(&mut cpu, &x, 1, steps, None, &opts(3, 2)).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.score, c.score);
    // Three samples average the scores of the three noise draws in order.
    let mut draw = Rng::new(1);
    let mut mean = vec![0.0f64; a.score.len()];
    for _ in 0..3 {
        let eps = draw.normals(x.len());
        let one = anomaly(&mut cpu, &x, 1, steps, Some(&eps), &opts(1, 0)).unwrap();
        for (m, v) in mean.iter_mut().zip(&one.score) {
            *m += *v as f64 / 3.0;
        }
    }
    assert!(rel_err64(&a.score, &mean) < 1e-5);
}

#[test]
fn rejects_bad_levels_and_noise_with_samples() {
    let mut rng = Rng::new(2);
    let cfg = random_config(&mut rng, Prediction::Epsilon);
    let mut cpu = CpuDenoiser::new(random_model(cfg.clone(), 2));
    let x = vec![0.0; cfg.feature_dim()];
    let mk = |levels: Vec<usize>, samples| AnomalyOptions {
        levels,
        scoring: Scoring::Sweep,
        samples,
        seed: 0,
    };
    let e = anomaly(&mut cpu, &x, 1, 1, None, &mk(vec![1], 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside 2..="), "{e}");
    let e = anomaly(&mut cpu, &x, 1, 1, None, &mk(vec![cfg.levels + 1], 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside"), "{e}");
    let e = anomaly(&mut cpu, &x, 1, 1, Some(&x.clone()), &mk(vec![2], 2))
        .unwrap_err()
        .to_string();
    assert!(e.contains("samples"), "{e}");
}
