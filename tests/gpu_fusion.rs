//! The fusion front-end (SPEC §9) on the GPU against the CPU fused forward:
//! the fused tokens and the whole head output for every fusion × interaction
//! on tiny random models (fresh seeds, outputs poisoned), with senses absent
//! (level K) at some steps, all of them at one, and a window whose anchor is
//! never clean; wide fusion blocks that take several passes of the kernels'
//! 64 threads; sampling and anomaly parity; the refusals.

mod fusion_ref;
mod gpu_common;

use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::backend::{Engine, Forward};
use forcing::config::Config;
use forcing::cpu::ops::level_embedding_table;
use forcing::cpu::CpuDenoiser;
use forcing::fdp::AnyModel;
use forcing::fusion::{self, Cache};
use forcing::gpu::{ops as gops, GpuDenoiser};
use forcing::level::{Block, Blocks};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::sampler::SampleOptions;
use fusion_ref::{config, model, SENSES};
use gpu_common::{assert_close, fresh_seed, gpu, randn, POISON};
use serde_json::{json, Value};

const TOL: f32 = 1e-4;

/// Every fusion × interaction, then wide blocks: a = 70 (two passes of 64
/// threads over channels and anchoring rows), concat of width 3·70.
fn variants() -> Vec<Value> {
    let mut v = Vec::new();
    for fuse in ["softmax", "mean", "max", "concat"] {
        for interaction in ["relaxed", "hard", "none"] {
            v.push(json!({"fuse": fuse, "interaction": interaction}));
        }
    }
    v.push(json!({"dim": 70, "latent": 9, "hidden": 33}));
    v.push(json!({"dim": 70, "fuse": "concat", "interaction": "hard"}));
    v
}

/// Levels `[B, T, M]` (modalities cloud, wrench, act, joints, grip) with
/// absences: each sense missing (level K) at a third of the entries, every
/// sense missing at step 1 of window 0, and the last window's anchor never
/// clean (c̄ then averages all its steps).
fn levels(c: &Config, rng: &mut Rng, batch: usize, steps: usize) -> Vec<u32> {
    let mut lv = fusion_ref::levels(c, rng, batch, steps);
    let (mc, k) = (c.n_modalities(), c.levels as u32);
    for r in 0..batch * steps {
        for m in [1, 3, 4] {
            if rng.uniform() < 1.0 / 3.0 {
                lv[r * mc + m] = k;
            }
        }
    }
    if steps > 1 {
        for m in [1, 3, 4] {
            lv[mc + m] = k;
        }
    }
    for t in 0..steps {
        lv[((batch - 1) * steps + t) * mc] = 1 + rng.below(k as u64 - 1) as u32;
    }
    lv
}

/// A model whose every parameter is off its init; the seed from `rng`.
fn random_model(v: &Value, rng: &mut Rng) -> Denoiser {
    model(config(&SENSES, v.clone()), rng.next_u64())
}

#[test]
fn gpu_fused_tokens_match_cpu() {
    let Some(g) = gpu("gpu_fused_tokens_match_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_fused_tokens_match_cpu"));
    for v in variants() {
        let m = random_model(&v, &mut rng);
        let c = m.config.clone();
        let slots = m.layout.fusion.as_ref().unwrap();
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        for (batch, steps) in [(2, 5), (3, 1)] {
            let x = randn(&mut rng, batch * steps * c.feature_dim(), 1.0);
            let lv = levels(&c, &mut rng, batch, steps);
            let mut cache = Cache::new(slots, &c, batch, steps);
            let mut want = vec![0.0; batch * steps * c.token_dim()];
            fusion::forward(&m.params, slots, &c, &table, &x, &lv, &mut cache, &mut want);
            let mut got = vec![POISON; want.len()];
            gops::tokens(&g, &m, &x, &lv, batch, steps, &mut got).unwrap();
            assert_close(&format!("{v} tokens B{batch} T{steps}"), &got, &want, TOL);
        }
    }
}

#[test]
fn gpu_fused_forward_matches_cpu() {
    let Some(g) = gpu("gpu_fused_forward_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_fused_forward_matches_cpu"));
    for v in variants() {
        let m = random_model(&v, &mut rng);
        let c = m.config.clone();
        let mut gpu = GpuDenoiser::new(m.clone(), g.clone()).unwrap();
        let senses = SENSES.len();
        assert_eq!(
            gpu.dispatches_per_step(),
            (5 * senses + 4) + 2 + 4 * c.n_layers + 1
        );
        let mut cpu = CpuDenoiser::new(m);
        let (batch, steps) = (2, 5);
        let x = randn(&mut rng, batch * steps * c.feature_dim(), 1.0);
        let lv = levels(&c, &mut rng, batch, steps);
        let mut want = vec![0.0; x.len()];
        cpu.forward(&x, &lv, batch, steps, &mut want).unwrap();
        let mut got = vec![POISON; x.len()];
        gpu.forward(&x, &lv, batch, steps, &mut got).unwrap();
        assert_close(&format!("{v} forward"), &got, &want, TOL);
    }
}

/// Dynamics-like blocks (SPEC §9: a sense is a condition or a discard):
/// history given, the anchor and the action sampled in the future, grip
/// missing there and wrench missing on one history step.
fn dynamics_blocks(c: &Config, batch: usize, steps: usize) -> Blocks {
    let mc = c.n_modalities();
    let mut b = Blocks::filled(batch, steps, mc, Block::Condition);
    for w in 0..batch {
        for t in 2..steps {
            let r = (w * steps + t) * mc;
            b.block[r] = Block::Target;
            b.block[r + 2] = Block::Target;
            b.block[r + 4] = Block::Discard;
        }
        b.block[(w * steps + 1) * mc + 1] = Block::Discard;
    }
    b
}

#[test]
fn gpu_fused_sample_and_anomaly_match_cpu() {
    let Some(g) = gpu("gpu_fused_sample_and_anomaly_match_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_fused_sample_and_anomaly_match_cpu"));
    for v in [
        json!({}),
        json!({"fuse": "concat", "interaction": "hard"}),
        json!({"fuse": "max", "interaction": "none"}),
    ] {
        let m = random_model(&v, &mut rng);
        let c = m.config.clone();
        let mut cpu = CpuDenoiser::new(m.clone());
        let mut gpu = GpuDenoiser::new(m, g.clone()).unwrap();
        let (batch, steps) = (2, 5);
        let blocks = dynamics_blocks(&c, batch, steps);
        let x = randn(&mut rng, batch * steps * c.feature_dim(), 1.0);
        for eta in [0.0, 1.0] {
            let mut opts = SampleOptions::defaults(c.prediction(), 6);
            opts.eta = eta;
            opts.seed = rng.next_u64();
            let want = cpu.sample(&x, &blocks, None, &opts).unwrap();
            let got = gpu.sample(&x, &blocks, None, &opts).unwrap();
            assert_close(&format!("{v} sample eta {eta}"), &got, &want, TOL);
        }
        for scoring in [Scoring::Sweep, Scoring::Global] {
            let opts = AnomalyOptions {
                levels: vec![2, 9],
                scoring,
                samples: 1,
                seed: rng.next_u64(),
            };
            let want = cpu.anomaly(&x, batch, steps, None, &opts).unwrap();
            let got = gpu.anomaly(&x, batch, steps, None, &opts).unwrap();
            let what = format!("{v} anomaly {scoring:?}");
            assert_close(&what, &got.score, &want.score, TOL);
            assert_eq!(got.argmax, want.argmax, "{what}: argmax");
        }
    }
}

#[test]
fn gpu_fusion_refusals() {
    let Some(g) = gpu("gpu_fusion_refusals") else {
        return;
    };
    let m = model(config(&SENSES, json!({})), 5);
    let c = m.config.clone();
    let mut gpu = GpuDenoiser::new(m, g.clone()).unwrap();
    let mut blocks = dynamics_blocks(&c, 1, 4);
    blocks.block[3 * c.n_modalities() + 3] = Block::Target;
    let x = vec![0.0; 4 * c.feature_dim()];
    let opts = SampleOptions::defaults(c.prediction(), 4);
    let err = gpu
        .sample(&x, &blocks, None, &opts)
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        "modality 'joints' is a fused sense: its entries may be condition or discard, never target"
    );
    // Wider than the kernels' workgroup arrays: one line, and `auto` takes the CPU.
    let wide = model(config(&SENSES, json!({"dim": 300})), 6);
    let err = GpuDenoiser::new(wide.clone(), g.clone())
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("fusion dim 300") && !err.contains('\n'),
        "{err}"
    );
    assert!(!GpuDenoiser::takes(&AnyModel::Denoiser(wide), &g));
}
