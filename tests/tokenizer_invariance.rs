//! Determinism of training and sampling from a seed, and the encoder's
//! invariance to the order of points and to how clouds are batched.

use forcing::rng::Rng;
use forcing::tokenizer::{LrSchedule, Tokenizer, TokenizerConfig};

fn config() -> TokenizerConfig {
    TokenizerConfig {
        encoder_mlp: vec![32, 64],
        encoder_head: vec![32],
        z: 8,
        points: 64,
        decoder: vec![32, 64, 32],
    }
}

fn clouds(seed: u64, count: usize, n: usize) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..count * n * 3)
        .map(|_| rng.normal() as f32 * 0.7 + 0.2)
        .collect()
}

/// Wide enough that the decoder's matmuls (1024 rows × 64 × 128) run on
/// both threads, so the check covers the parallel gemm too.
fn train_config() -> TokenizerConfig {
    TokenizerConfig {
        decoder: vec![64, 128, 64],
        ..config()
    }
}

fn trained(train_seed: u64) -> (Tokenizer, Vec<f32>) {
    let mut tok = Tokenizer::init(train_config(), 5).unwrap();
    let data = clouds(6, 6, 128);
    tok.fit_affine(&data, 6, 128).unwrap();
    let mut losses = Vec::new();
    tok.train(
        &data,
        6,
        128,
        15,
        8,
        LrSchedule::constant(1e-3),
        train_seed,
        None,
        |step, l| losses.push((step, l)),
    )
    .unwrap();
    assert_eq!(
        losses.iter().map(|p| p.0).collect::<Vec<_>>(),
        (1..=15).collect::<Vec<_>>()
    );
    (tok, losses.into_iter().map(|p| p.1).collect())
}

#[test]
fn training_is_deterministic_from_a_seed() {
    let (a, la) = trained(9);
    let (b, lb) = trained(9);
    assert_eq!(la, lb);
    assert_eq!(a.params, b.params);
    let (c, _) = trained(10);
    assert_ne!(a.params, c.params, "another seed trains differently");
    let init = Tokenizer::init(train_config(), 5).unwrap();
    assert_ne!(a.params, init.params, "training changed the weights");
    assert_eq!(
        Tokenizer::init(train_config(), 5).unwrap().params,
        init.params
    );
}

#[test]
fn decoding_is_deterministic_from_a_seed() {
    let tok = Tokenizer::init(config(), 1).unwrap();
    let z = clouds(2, 3, 8).into_iter().take(24).collect::<Vec<_>>();
    let a = tok.decode(&z, 3, 40, 77).unwrap();
    assert_eq!(a.len(), 3 * 40 * 3);
    assert!(a.iter().all(|v| v.is_finite()));
    assert_eq!(a, tok.decode(&z, 3, 40, 77).unwrap());
    assert_ne!(a, tok.decode(&z, 3, 40, 78).unwrap());
}

#[test]
fn encoder_is_invariant_to_point_order() {
    let tok = Tokenizer::init(config(), 3).unwrap();
    let n = 200;
    let x = clouds(4, 1, n);
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = Rng::new(8);
    for i in (1..n).rev() {
        order.swap(i, rng.below(i as u64 + 1) as usize);
    }
    let permuted: Vec<f32> = order
        .iter()
        .flat_map(|&i| x[i * 3..i * 3 + 3].to_vec())
        .collect();
    assert_ne!(x, permuted);
    let za = tok.encode(&x, 1, n).unwrap();
    let zb = tok.encode(&permuted, 1, n).unwrap();
    for (a, b) in za.iter().zip(&zb) {
        assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{za:?} vs {zb:?}");
    }
    // A different cloud does change the latent.
    let shifted: Vec<f32> = x.iter().map(|v| v + 0.5).collect();
    assert_ne!(za, tok.encode(&shifted, 1, n).unwrap());
}

#[test]
fn encoding_does_not_depend_on_batching() {
    let tok = Tokenizer::init(config(), 3).unwrap();
    // 150 clouds of 64 points span two internal chunks of 8192 points.
    let (count, n) = (150, 64);
    let x = clouds(5, count, n);
    let all = tok.encode(&x, count, n).unwrap();
    for i in [0, 1, 127, 128, 149] {
        let one = tok.encode(&x[i * n * 3..(i + 1) * n * 3], 1, n).unwrap();
        let part = &all[i * 8..(i + 1) * 8];
        for (a, b) in one.iter().zip(part) {
            assert!(
                (a - b).abs() <= 1e-5 * a.abs().max(1.0),
                "cloud {i}: {one:?} vs {part:?}"
            );
        }
    }
}
