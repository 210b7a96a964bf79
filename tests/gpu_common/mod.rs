//! Shared by the GPU tests: one device per test binary, and the skip rule.
//! With no adapter at all a test prints a notice and returns; with
//! `FORCING_REQUIRE_GPU=1` (CI, after installing mesa-vulkan-drivers) it fails.

#![allow(dead_code)] // each test binary uses part of this module

use forcing::config::{Config, Modality, Role};
use forcing::gpu::Gpu;
use forcing::rng::Rng;
use std::sync::{Arc, OnceLock};

pub fn gpu(test: &str) -> Option<Arc<Gpu>> {
    static GPU: OnceLock<Result<Arc<Gpu>, String>> = OnceLock::new();
    match GPU.get_or_init(|| Gpu::open(true).map_err(|e| e.to_string())) {
        Ok(g) => Some(g.clone()),
        Err(e) => {
            if std::env::var("FORCING_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("{test}: FORCING_REQUIRE_GPU=1 but no GPU: {e}");
            }
            eprintln!("SKIPPED {test}: no GPU adapter ({e}); set FORCING_REQUIRE_GPU=1 to make this a failure");
            None
        }
    }
}

pub fn randn(rng: &mut Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32 * scale).collect()
}

/// max |a − b| / max(1, max |b|): relative to the reference's magnitude.
pub fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let mut worst = 0f32;
    for (g, w) in got.iter().zip(want) {
        let e = (g - w).abs();
        // NaN (an unwritten, poisoned value) must fail.
        if e.is_nan() {
            return f32::INFINITY;
        }
        worst = worst.max(e);
    }
    worst / scale
}

pub fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    let e = rel_err(got, want);
    assert!(e < tol, "{what}: relative error {e:e} ≥ {tol:e}");
}

/// A tiny model: three modalities of 3, 2 and 4 features (one per role
/// the modes use), d = 16, 2 blocks, 2 heads, E = 8, K = 1000.
pub fn tiny_config(prediction: Option<forcing::config::Prediction>) -> Config {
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
            m("obs", 3, Role::Observation),
            m("priv", 2, Role::Privileged),
            m("act", 4, Role::Action),
        ],
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 8,
        max_len: 8,
        levels: 1000,
        prediction,
        fusion: None,
        extra: Default::default(),
    }
}

pub const POISON: f32 = f32::NAN;

/// A fresh seed per run for the kernel tests, printed so a failure can be
/// replayed with `FORCING_TEST_SEED` (as `tests/common`).
pub fn fresh_seed(tag: &str) -> u64 {
    let seed = match std::env::var("FORCING_TEST_SEED") {
        Ok(s) => s.parse().expect("FORCING_TEST_SEED is a u64"),
        Err(_) => std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64,
    };
    eprintln!("{tag}: seed {seed} (replay with FORCING_TEST_SEED={seed})");
    seed
}
