//! Training throughput (windows/s) of the small config at T = 10, batch 64,
//! AdamW: `cargo bench --bench train`. Reference: PyTorch eager on the same
//! 2-core machine does 1600 windows/s.

use forcing::config::{Config, Modality, Role};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::train::{TrainConfig, Trainer};
use std::time::Instant;

fn small_config() -> Config {
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    Config {
        modalities: vec![
            m("pc_partial", 64, Role::Observation),
            m("pc_full", 64, Role::Privileged),
            m("wrench", 6, Role::Observation),
            m("action", 7, Role::Action),
            m("proprio", 7, Role::Observation),
            m("reward", 1, Role::Reward),
        ],
        d_model: 128,
        n_layers: 4,
        n_heads: 4,
        mlp_ratio: 4.0,
        level_embed_dim: 32,
        max_len: 32,
        levels: 1000,
        prediction: None,
        fusion: None,
        extra: Default::default(),
    }
}

fn main() {
    let (batch, steps, n) = (64, 10, 512);
    let cfg = small_config();
    let d = cfg.feature_dim();
    let model = Denoiser::init(cfg, 0).expect("valid config");
    let windows = Rng::new(1).normals(n * steps * d);
    let tc = TrainConfig {
        batch,
        total_steps: 1000,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(model, windows, [n, steps, d], tc).expect("valid trainer");
    trainer.train(5, |_| {}).expect("warm-up steps");
    let iters = 60;
    let t0 = Instant::now();
    trainer.train(iters, |_| {}).expect("training steps");
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "train small (d=128, 4 layers, T={steps}, batch {batch}, AdamW, {} threads): {:.1} ms/step, {:.0} windows/s",
        rayon::current_num_threads(),
        1e3 * secs / iters as f64,
        (iters as usize * batch) as f64 / secs
    );
}
