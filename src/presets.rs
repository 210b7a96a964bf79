//! The reference configs of the benchmarks and the demo: *small* (d=128,
//! 4 layers, 4 heads) and *base* (d=256, 8 layers, 8 heads), both with E=32,
//! max_len 16 and the six modalities of the MDF insertion task.

use crate::config::{Config, Modality, Prediction, Role};

pub fn modalities() -> Vec<Modality> {
    let m = |name: &str, dim, role| Modality {
        name: name.to_string(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    vec![
        m("pc_partial", 64, Role::Observation),
        m("pc_full", 64, Role::Privileged),
        m("wrench", 6, Role::Observation),
        m("action", 7, Role::Action),
        m("proprio", 7, Role::Observation),
        m("reward", 1, Role::Reward),
    ]
}

fn config(d_model: usize, n_layers: usize, n_heads: usize) -> Config {
    Config {
        modalities: modalities(),
        d_model,
        n_layers,
        n_heads,
        mlp_ratio: 4.0,
        level_embed_dim: 32,
        max_len: 16,
        levels: 1000,
        prediction: Some(Prediction::VPrediction),
        fusion: None,
        extra: Default::default(),
    }
}

pub fn small() -> Config {
    config(128, 4, 4)
}

pub fn base() -> Config {
    config(256, 8, 8)
}

/// A preset by name.
pub fn by_name(name: &str) -> crate::Result<Config> {
    match name {
        "small" => Ok(small()),
        "base" => Ok(base()),
        _ => crate::bail!("unknown preset '{name}' (expected small or base)"),
    }
}
