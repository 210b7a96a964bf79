//! Dataset windows to model features: each step's point cloud is encoded
//! once however many windows share it, with the latents of encoding every
//! row on its own (to f32 rounding).

mod common;

use common::{fresh_seed, random_config};
use forcing::config::{Prediction, Role};
use forcing::data::Dataset;
use forcing::prepare;
use forcing::rng::Rng;
use forcing::tokenizer::{Encoders, Tokenizer, TokenizerConfig};

#[test]
fn shared_steps_are_encoded_once_with_unchanged_latents() {
    let ds = Dataset::load(
        format!("{}/tests/fixtures/fixture.toml", env!("CARGO_MANIFEST_DIR")).as_ref(),
    )
    .unwrap();
    let cfg = TokenizerConfig::from_json(
        r#"{"encoder_mlp":[8,8],"encoder_head":[4],"z":3,"decoder":[8]}"#,
    )
    .unwrap();
    let tok = Tokenizer::init(cfg, 3).unwrap();
    // Stride 1: every step appears in up to 3 windows.
    let w = ds.windows(3, 1).unwrap();
    let got = prepare::features(&ds, &w, &Encoders::from(tok.clone())).unwrap();
    let outs = ds.out_modalities();
    let model = prepare::model_modalities(&ds, &Encoders::from(tok.clone()));
    let d_model: usize = model.iter().map(|m| m.dim).sum();
    let (mut src, mut dst) = (0, 0);
    for (o, m) in outs.iter().zip(&model) {
        for r in 0..w.batch * w.steps {
            let want = if o.is_points() {
                tok.encode(&w.data[r * w.dim + src..][..o.dim], 1, o.dim / 3)
                    .unwrap()
            } else {
                w.data[r * w.dim + src..][..o.dim].to_vec()
            };
            // Batch size changes the matmul blocking, so only f32 rounding may differ.
            for (g, e) in got[r * d_model + dst..][..m.dim].iter().zip(&want) {
                assert!(
                    (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                    "row {r}, modality {}: {g} vs {e}",
                    m.name
                );
            }
        }
        src += o.dim;
        dst += m.dim;
    }
    assert!(
        outs.iter().any(|o| o.is_points()),
        "the fixture has a point cloud"
    );
}

/// `clip_observations` clamps exactly the observation features of every
/// row to ±clip and leaves the other roles' features as they were.
#[test]
fn clip_observations_clamps_only_observation_features() {
    let mut rng = Rng::new(fresh_seed("clip-observations"));
    for _ in 0..20 {
        let cfg = random_config(&mut rng, Prediction::VPrediction);
        let rows = 1 + rng.below(6) as usize;
        let d = cfg.feature_dim();
        let clip = (0.1 + 3.0 * rng.uniform()) as f32;
        let x: Vec<f32> = (0..rows * d).map(|_| 4.0 * rng.normal() as f32).collect();
        let mut got = x.clone();
        prepare::clip_observations(&cfg, &mut got, clip);
        for (i, (g, v)) in got.iter().zip(&x).enumerate() {
            let f = i % d;
            let m = (0..cfg.n_modalities())
                .find(|&m| cfg.span(m).contains(&f))
                .unwrap();
            let want = if cfg.modalities[m].role == Role::Observation {
                v.max(-clip).min(clip)
            } else {
                *v
            };
            assert_eq!(*g, want, "feature {f} of {:?}", cfg.modalities[m].role);
        }
    }
}

/// `shifted_features` moves every point of a window's observed clouds by
/// one shared N(0, σ²) draw per axis; privileged clouds and every other
/// feature stay as recorded, and the latents are those of the shifted points.
#[test]
fn shifted_clouds_move_by_one_draw_per_window() {
    use forcing::task::generate::{generate, DemoOptions};
    let dir = std::env::temp_dir().join(format!("forcing-shift-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    generate(
        3,
        fresh_seed("shift-episodes"),
        &dir,
        &DemoOptions::default(),
    )
    .unwrap();
    let ds = Dataset::load(&dir.join("dataset.toml")).unwrap();
    let w = ds.windows(4, 2).unwrap();
    let sigma = 0.005;
    let seed = fresh_seed("shift");
    let got = prepare::shifted_features(&ds, &w, &Encoders::none(), sigma, seed).unwrap();
    assert_eq!(got.len(), w.data.len());
    let (partial, full) = (0..384, 384..768);
    assert_eq!(ds.modalities()[0].role, Role::Observation);
    assert_eq!(ds.modalities()[1].role, Role::Privileged);
    let mut draws = Vec::new();
    for (g, raw) in got
        .chunks_exact(w.steps * w.dim)
        .zip(w.data.chunks_exact(w.steps * w.dim))
    {
        let shift: Vec<f32> = (0..3).map(|c| g[c] - raw[c]).collect();
        for (gr, rr) in g.chunks_exact(w.dim).zip(raw.chunks_exact(w.dim)) {
            for i in partial.clone() {
                let want = rr[i] + shift[i % 3];
                assert!((gr[i] - want).abs() <= 1e-6, "{} vs {want}", gr[i]);
            }
            assert_eq!(gr[full.clone()], rr[full.clone()]);
            assert_eq!(gr[768..], rr[768..]);
        }
        draws.extend(shift);
    }
    let n = draws.len() as f64;
    let std = (draws.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n).sqrt();
    assert!(
        n >= 90.0 && (std / sigma as f64 - 1.0).abs() < 0.3,
        "{n} draws, std {std}"
    );
    // The same seed draws the same shifts; with a tokenizer, each row's
    // latent is that of its own shifted cloud.
    assert_eq!(
        prepare::shifted_features(&ds, &w, &Encoders::none(), sigma, seed).unwrap(),
        got
    );
    let cfg = TokenizerConfig::from_json(
        r#"{"encoder_mlp":[8,8],"encoder_head":[4],"z":3,"decoder":[8]}"#,
    )
    .unwrap();
    let tok = Tokenizer::init(cfg, seed).unwrap();
    let z = prepare::shifted_features(&ds, &w, &Encoders::from(tok.clone()), sigma, seed).unwrap();
    let dz = 3 + 3 + (w.dim - 768);
    for (r, row) in got.chunks_exact(w.dim).enumerate().step_by(7) {
        let want = tok.encode(&row[partial.clone()], 1, 128).unwrap();
        for (a, b) in z[r * dz..][..3].iter().zip(&want) {
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "row {r}: {a} vs {b}"
            );
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
