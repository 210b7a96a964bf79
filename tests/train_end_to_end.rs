//! The denoiser trained with the point cloud encoder (`tokenizer::end_to_end`):
//! the encoder's gradient against central differences of the loss, the
//! batch's fresh latents against the frozen trainer's when the encoder is
//! the one the windows were prepared with, and the CLI's refusals.

mod common;

use common::fresh_seed;
use forcing::config::{Config, Modality, Prediction, Role};
use forcing::level::Mode;
use forcing::model::{Denoiser, Stats};
use forcing::rng::Rng;
use forcing::tokenizer::end_to_end::{encoder_len, EndToEndTask, WindowClouds};
use forcing::tokenizer::{Tokenizer, TokenizerConfig};
use forcing::train::{TrainConfig, Trainable, Trainer, Training};

const POINTS: usize = 6;
const Z: usize = 3;
const T: usize = 4;

fn config() -> Config {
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
            m("hand", 2, Role::Observation),
            m("cloud", Z, Role::Observation),
            m("action", 2, Role::Action),
        ],
        d_model: 8,
        n_layers: 1,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 4,
        max_len: 6,
        levels: 100,
        prediction: Some(Prediction::VPrediction),
        fusion: None,
        extra: Default::default(),
    }
}

/// A model, a tokenizer, windows whose cloud entries are the tokenizer's
/// normalised latents of their rows' clouds, and those clouds.
struct Setup {
    model: Denoiser,
    tok: Tokenizer,
    windows: Vec<f32>,
    shape: [usize; 3],
    clouds: WindowClouds,
}

fn setup(seed: u64) -> Setup {
    let mut rng = Rng::new(seed);
    let cfg = config();
    let d = cfg.feature_dim();
    let mut model = Denoiser::init(cfg, seed).unwrap();
    // Away from the zero-initialised output, so that every path carries gradient.
    for v in &mut model.params {
        *v += 0.2 * rng.normal() as f32;
    }
    model.stats = Stats {
        mean: (0..d).map(|_| 0.3 * rng.normal() as f32).collect(),
        std: (0..d).map(|_| 0.5 + rng.uniform() as f32).collect(),
    };
    let tok_cfg = TokenizerConfig {
        encoder_mlp: vec![8, 16],
        encoder_head: vec![8],
        z: Z,
        decoder: vec![8],
        ..TokenizerConfig::default()
    };
    let tok = Tokenizer::init(tok_cfg, seed ^ 7).unwrap();
    let (n, u) = (3, 5);
    // Each cloud centred elsewhere, so their latents differ by more than
    // rounding and a wrong row-to-cloud map moves the loss clearly.
    let clouds: Vec<f32> = (0..u * POINTS * 3)
        .map(|i| rng.normal() as f32 + (i / (POINTS * 3)) as f32)
        .collect();
    // Neighbouring rows hold different clouds, so a shifted map is wrong everywhere.
    let off = rng.below(u as u64) as usize;
    let of_row: Vec<u32> = (0..n * T).map(|r| ((2 * r + off) % u) as u32).collect();
    let z = tok.encode(&clouds, u, POINTS).unwrap();
    let span = model.config.spans()[1].clone();
    let mut windows: Vec<f32> = (0..n * T * d).map(|_| rng.normal() as f32).collect();
    for (r, &c) in of_row.iter().enumerate() {
        for (i, j) in span.clone().enumerate() {
            let v = z[c as usize * Z + i];
            windows[r * d + j] = (v - model.stats.mean[j]) / model.stats.std[j];
        }
    }
    Setup {
        model,
        tok,
        windows,
        shape: [n, T, d],
        clouds: WindowClouds {
            modality: 1,
            points: POINTS,
            clouds,
            of_row,
        },
    }
}

fn train_config(seed: u64) -> TrainConfig {
    TrainConfig {
        // 256 rows: two parts on two threads (`train::split`), so the input
        // gradient's split across parts is checked too.
        batch: 64,
        total_steps: 10,
        warmup_steps: 2,
        mode_rate: 1.0,
        modes: vec![Mode::Policy],
        seed,
        ..TrainConfig::default()
    }
}

fn task(s: &Setup, seed: u64) -> EndToEndTask {
    task_with(s, 1, s.clouds.of_row.clone(), train_config(seed)).unwrap()
}

/// A task on `s` whose clouds are modality `modality`'s, rows mapped by `of_row`.
fn task_with(
    s: &Setup,
    modality: usize,
    of_row: Vec<u32>,
    cfg: TrainConfig,
) -> forcing::error::Result<EndToEndTask> {
    EndToEndTask::new(
        s.model.clone(),
        s.tok.clone(),
        s.windows.clone(),
        s.shape,
        vec![WindowClouds {
            modality,
            points: POINTS,
            clouds: s.clouds.clouds.clone(),
            of_row,
        }],
        None,
        cfg,
    )
}

/// The first step's loss of a fresh task at `params` (a step moves the
/// latents' running statistics, so each evaluation starts anew).
fn loss_at(s: &Setup, params: &[f32], seed: u64) -> f64 {
    let mut task = small_batch_task(s, seed);
    task.params_mut().copy_from_slice(params);
    let mut g = vec![0.0; params.len()];
    task.loss_and_grad(&mut Rng::new(seed ^ 1), &mut g).unwrap() as f64
}

/// A batch of two windows: each max-pool winner and ReLU whose side a
/// difference step could flip bends the loss, and a batch of 64 has
/// thousands (the input gradient's split over parts is checked in
/// train_grad.rs).
fn small_batch_task(s: &Setup, seed: u64) -> EndToEndTask {
    let cfg = TrainConfig {
        batch: 2,
        ..train_config(seed)
    };
    task_with(s, 1, s.clouds.of_row.clone(), cfg).unwrap()
}

#[test]
fn encoder_gradient_matches_central_differences() {
    let seed = fresh_seed("end_to_end_grad");
    let s = setup(seed);
    let mut t = small_batch_task(&s, seed);
    let p0 = t.params().to_vec();
    assert_eq!(t.config().seed, seed);
    let n_model = s.model.params.len();
    assert_eq!(p0.len(), n_model + encoder_len(&s.tok));
    let mut grads = vec![0.0; p0.len()];
    t.loss_and_grad(&mut Rng::new(seed ^ 1), &mut grads)
        .unwrap();
    let enc_norm: f64 = grads[n_model..].iter().map(|&g| (g as f64).powi(2)).sum();
    assert!(enc_norm > 0.0, "the encoder got no gradient");
    let mut rng = Rng::new(seed ^ 2);
    let mut resolved = 0;
    let n_enc = (p0.len() - n_model) as f64;
    for probe in 0..5 {
        // Directions over the encoder's parameters only (the denoiser's own
        // gradient is checked in train_grad.rs): first the gradient's own,
        // scaled to a random direction's length, whose slope stands above
        // the f32 loss's resolution where a random one's may not; then
        // random ones.
        let dir: Vec<f32> = (0..p0.len())
            .map(|i| {
                if i < n_model {
                    0.0
                } else if probe == 0 {
                    (grads[i] as f64 * (n_enc / enc_norm).sqrt()) as f32
                } else {
                    rng.normal() as f32
                }
            })
            .collect();
        let analytic: f64 = grads
            .iter()
            .zip(&dir)
            .map(|(&g, &v)| g as f64 * v as f64)
            .sum();
        // A max-pool winner or a ReLU that changes sides within a step
        // bends the loss: there the gradient is the one-sided difference on
        // its own side. Of central, forward and backward differences at two
        // step sizes, the best must agree.
        let l0 = loss_at(&s, &p0, seed);
        let err = [1e-3f32, 3e-4]
            .iter()
            .flat_map(|&eps| {
                let at = |sign: f32| -> Vec<f32> {
                    p0.iter()
                        .zip(&dir)
                        .map(|(&p, &v)| p + sign * eps * v)
                        .collect()
                };
                let (plus, minus) = (loss_at(&s, &at(1.0), seed), loss_at(&s, &at(-1.0), seed));
                let e = eps as f64;
                [
                    (plus - minus) / (2.0 * e),
                    (plus - l0) / e,
                    (l0 - minus) / e,
                ]
            })
            .map(|numeric| {
                let err = (analytic - numeric).abs() / analytic.abs().max(numeric.abs()).max(1e-4);
                (err, numeric)
            })
            .fold((f64::MAX, 0.0), |a, b| if b.0 < a.0 { b } else { a });
        // The loss is an f32: a difference over the larger step resolves the
        // slope only to about two of its ulps over the step, which a small
        // projection of the gradient can come near.
        let resolution = 2.0 * (l0.abs() * f32::EPSILON as f64) / 1e-3;
        let rel_resolution = resolution / analytic.abs().max(err.1.abs()).max(1e-4);
        resolved += (rel_resolution < 0.05) as usize;
        assert!(
            err.0 < 0.05 + rel_resolution,
            "probe {probe}: analytic {analytic:e} vs central difference {:e} (rel {:.3}, f32 resolution {rel_resolution:.3})",
            err.1,
            err.0
        );
    }
    assert!(
        resolved > 0,
        "no probe's slope stood above the f32 loss's resolution"
    );
}

#[test]
fn fresh_latents_of_the_prepared_encoder_give_the_frozen_trainers_loss() {
    // The windows hold the encoder's own latents, so encoding the batch's
    // clean clouds again changes nothing but rounding: the first steps'
    // losses are the frozen trainer's. A wrong row-to-cloud mapping would
    // put other clouds' latents in and move the loss.
    let seed = fresh_seed("end_to_end_frozen");
    let s = setup(seed);
    let mut e2e = Training::fresh(task(&s, seed), seed);
    let mut frozen = Trainer::new(
        s.model.clone(),
        s.windows.clone(),
        s.shape,
        train_config(seed),
    )
    .unwrap();
    let (a, b) = (e2e.step().unwrap(), frozen.step().unwrap());
    assert!(
        (a.loss - b.loss).abs() <= 1e-5 * b.loss.abs().max(1e-3),
        "end to end {} vs frozen {}",
        a.loss,
        b.loss
    );
    // A shuffled mapping is seen.
    let mut shuffled = s.clouds.of_row.clone();
    shuffled.rotate_left(1);
    let wrong = task_with(&s, 1, shuffled, train_config(seed)).unwrap();
    let c = Training::fresh(wrong, seed).step().unwrap();
    // The right map matched the frozen loss exactly in 40 runs; a wrong one
    // moved it by 1.5e-5 to 1e-2 of its value in the same runs (clipped
    // latents of a tiny model sway the loss little), so the bar sits above
    // f32 rounding and well below the smallest move seen.
    assert!(
        (c.loss - b.loss).abs() > 1e-6 * b.loss.abs(),
        "a shuffled row-to-cloud map gave the same loss {}",
        c.loss
    );
}

#[test]
fn bad_cloud_maps_are_refused() {
    let s = setup(3);
    let bad = |of_row: Vec<u32>, modality: usize| {
        task_with(&s, modality, of_row, train_config(1))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let rows = s.clouds.of_row.len();
    assert!(bad(vec![0; rows - 1], 1).contains("rows"));
    assert!(bad(vec![99; rows], 1).contains("not there"));
    assert!(bad(vec![0; rows], 0).contains("tokenizer's z"));
}

#[test]
fn the_latents_statistics_follow_the_encoder() {
    // Statistics far from the encoder's latents are pulled to theirs (the
    // learning rate is tiny, so the encoder itself barely moves).
    let seed = fresh_seed("end_to_end_stats");
    let mut s = setup(seed);
    let span = s.model.config.spans()[1].clone();
    let z = s
        .tok
        .encode(
            &s.clouds.clouds,
            s.clouds.clouds.len() / (3 * POINTS),
            POINTS,
        )
        .unwrap();
    // Every row of window w holds cloud w: however many steps of a window
    // are clean, the encoded latents are the windows' clouds in equal shares.
    s.clouds.of_row = (0..s.clouds.of_row.len()).map(|r| (r / T) as u32).collect();
    let rows: Vec<&[f32]> = (0..s.shape[0]).map(|w| &z[w * Z..(w + 1) * Z]).collect();
    let truth = |i: usize| {
        let col: Vec<f64> = rows.iter().map(|r| r[i] as f64).collect();
        let mean = col.iter().sum::<f64>() / col.len() as f64;
        let sd = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / col.len() as f64).sqrt();
        (mean, sd)
    };
    // Start three stds off, four times too wide.
    for (i, j) in span.clone().enumerate() {
        let (mean, sd) = truth(i);
        s.model.stats.mean[j] = (mean + 3.0 * sd) as f32;
        s.model.stats.std[j] = (4.0 * sd) as f32;
    }
    let mut cfg = train_config(seed);
    cfg.lr = 1e-7;
    cfg.total_steps = 600;
    let t = task_with(&s, 1, s.clouds.of_row.clone(), cfg).unwrap();
    let mut run = Training::fresh(t, seed);
    run.train(600, |_| {}).unwrap();
    let (model, _) = run.task().models(run.task().params());
    for (i, j) in span.enumerate() {
        let (mean, sd) = truth(i);
        let (m, d) = (model.stats.mean[j] as f64, model.stats.std[j] as f64);
        assert!(
            (m - mean).abs() < 0.25 * sd + 1e-3 && (d / sd - 1.0).abs() < 0.3,
            "feature {i}: running mean {m} std {d}, the latents' {mean} and {sd}"
        );
    }
}
