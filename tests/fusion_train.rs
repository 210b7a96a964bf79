//! A short run of `Trainer` on a fused model lowers the fused loss
//! `λ1·L_diffusion + λ2·L_SSL + λ3·L_NORM` on a fixed held-out batch, and
//! the trainer drops senses at the configured rate.

mod fusion_ref;

use forcing::cpu::ops::level_embedding_table;
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::train::objective::{noise_batch, sample_levels};
use forcing::train::{loss_and_grad, TrainConfig, Trainer, Workspace};
use fusion_ref::{config, SENSES};
use serde_json::json;

const T: usize = 5;

/// Windows of a small system: the senses are smooth random signals, the
/// action a fixed linear function of them, the anchor integrates the action.
fn windows(rng: &mut Rng, n: usize) -> Vec<f32> {
    let d = 12;
    let mut out = Vec::with_capacity(n * T * d);
    for _ in 0..n {
        let mut cloud = [0.0f64; 4];
        let base: Vec<f64> = (0..6).map(|_| rng.normal()).collect();
        for t in 0..T {
            let ph = t as f64 * 0.6;
            let wrench: Vec<f64> = (0..3).map(|i| (base[i] + ph).sin()).collect();
            let joints: Vec<f64> = (0..2).map(|i| (base[3 + i] - ph).cos()).collect();
            let grip = (base[5] + 0.5 * ph).sin();
            let act = [
                0.6 * wrench[0] - 0.4 * joints[1] + 0.3 * grip,
                0.5 * wrench[2] + 0.5 * joints[0],
            ];
            for (i, c) in cloud.iter_mut().enumerate() {
                *c += 0.5 * act[i % 2];
            }
            out.extend(cloud.iter().map(|&v| v as f32));
            out.extend(wrench.iter().map(|&v| v as f32));
            out.extend(act.iter().map(|&v| v as f32));
            out.extend(joints.iter().map(|&v| v as f32));
            out.push(grip as f32);
        }
    }
    out
}

/// The fused loss of `m` on a fixed batch (levels, noise and drops drawn
/// from one seed).
fn held_out_loss(m: &Denoiser, x0: &[f32], batch: usize) -> (f32, f32, f32) {
    let c = &m.config;
    let mut rng = Rng::new(99);
    let mc = c.n_modalities();
    let mut lv = vec![0u32; batch * T * mc];
    sample_levels(&mut rng, c.levels, mc, T, 0.5, &mut lv);
    let f = m.layout.fusion.as_ref().unwrap();
    forcing::fusion::drop_senses(&mut rng, &f.fusion, c.levels, T, &mut lv);
    let noise: Vec<f32> = (0..x0.len()).map(|_| rng.normal() as f32).collect();
    let mut x = vec![0.0; x0.len()];
    noise_batch(c, &m.schedule, x0, &noise, &lv, &mut x);
    let table = level_embedding_table(c.levels, c.level_embed_dim);
    let mut ws = Workspace::new(c, batch, T);
    let mut g = vec![0.0; m.params.len()];
    let mut d = vec![0.0; x0.len()];
    let loss = loss_and_grad(m, &table, &mut ws, &x, &lv, x0, &noise, &mut d, &mut g);
    let cache = ws.fusion().unwrap();
    (loss, cache.ssl, cache.norm)
}

#[test]
fn a_short_fused_run_lowers_the_fused_loss() {
    let t0 = std::time::Instant::now();
    let mut cfg = config(&SENSES, json!({"hidden": 16, "latent": 8, "dim": 8}));
    cfg.d_model = 32;
    cfg.n_heads = 4;
    cfg.n_layers = 2;
    cfg.levels = 100;
    let model = Denoiser::init(cfg, 5).unwrap();
    let mut rng = Rng::new(6);
    let data = windows(&mut rng, 128);
    let held = windows(&mut rng, 32);
    let before = held_out_loss(&model, &held, 32);
    let tc = TrainConfig {
        batch: 32,
        total_steps: 400,
        lr: 3e-3,
        warmup_steps: 20,
        seed: 1,
        ..TrainConfig::default()
    };
    let mut tr = Trainer::new(model, data, [128, T, 12], tc).unwrap();
    tr.train(400, |_| {}).unwrap();
    let after = held_out_loss(tr.model(), &held, 32);
    eprintln!(
        "fused loss {:.4} → {:.4}, L_SSL {:.4} → {:.4}, L_NORM {:.4} → {:.4} ({:.1?})",
        before.0,
        after.0,
        before.1,
        after.1,
        before.2,
        after.2,
        t0.elapsed()
    );
    assert!(after.0 < 0.5 * before.0, "loss {} → {}", before.0, after.0);
    assert!(after.1 < 0.5 * before.1, "L_SSL {} → {}", before.1, after.1);
}

#[test]
fn the_trainer_drops_senses_per_window_at_the_configured_rate() {
    let cfg = config(&SENSES, json!({"drop": 0.3}));
    let m = Denoiser::init(cfg, 1).unwrap();
    let f = m.layout.fusion.as_ref().unwrap();
    let (n, mc, k) = (4000, m.config.n_modalities(), m.config.levels as u32);
    let mut lv = vec![7u32; n * T * mc];
    forcing::fusion::drop_senses(&mut Rng::new(2), &f.fusion, m.config.levels, T, &mut lv);
    let mut dropped = 0;
    for win in lv.chunks(T * mc) {
        for &s in &f.fusion.senses {
            let col: Vec<u32> = win.chunks(mc).map(|r| r[s]).collect();
            assert!(col.iter().all(|&l| l == col[0]) && (col[0] == 0 || col[0] == k));
            dropped += usize::from(col[0] == k);
        }
        assert!(
            win.chunks(mc).all(|r| r[0] == 7 && r[2] == 7),
            "non-senses touched"
        );
    }
    let rate = dropped as f64 / (n * 3) as f64;
    assert!((rate - 0.3).abs() < 0.02, "drop rate {rate}");
}
