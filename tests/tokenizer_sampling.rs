//! The DDPM sampler of `decode`, checked against the update written out here
//! in f64: with the decoder's last layer zeroed, ε̂ = x_t exactly (the
//! residual), so the whole 200-step chain, its RNG draw order and the inverse
//! affine are known in closed form.

use forcing::rng::Rng;
use forcing::tokenizer::{Affine, Tokenizer, TokenizerConfig};

#[test]
fn decode_follows_the_ddpm_update_with_sigma_squared_beta() {
    let cfg = TokenizerConfig {
        encoder_mlp: vec![8],
        encoder_head: vec![],
        z: 4,
        points: 16,
        decoder: vec![8, 8],
    };
    let mut tok = Tokenizer::init(cfg, 1).unwrap();
    let last = tok.layout.decoder.len() - 1;
    for part in ["lin.weight", "lin.bias", "hyper.weight"] {
        let slot = tok
            .layout
            .tensors
            .iter()
            .find(|s| s.name == format!("decoder.layers.{last}.{part}"))
            .unwrap()
            .clone();
        tok.params[slot.range()].fill(0.0);
    }
    tok.affine = Affine {
        scale: [2.0, 0.5, 4.0],
        shift: [1.0, -1.0, 0.25],
    };
    let (b, n, seed) = (2, 16, 42);
    let z = [0.3, -0.1, 0.7, 0.0, 1.0, 2.0, -3.0, 0.5];
    let got = tok.decode(&z, b, n, seed).unwrap();

    let beta = |t: usize| 1e-4 + (0.05 - 1e-4) * (t - 1) as f64 / 199.0;
    let mut rng = Rng::new(seed);
    let mut x: Vec<f64> = (0..b * n * 3).map(|_| rng.normal() as f32 as f64).collect();
    let mut abar = (1..=200).map(|t| 1.0 - beta(t)).product::<f64>();
    for t in (1..=200).rev() {
        let (bt, at) = (beta(t), 1.0 - beta(t));
        for v in x.iter_mut() {
            let eps = *v;
            *v = (*v - bt / (1.0 - abar).sqrt() * eps) / at.sqrt();
        }
        if t > 1 {
            for v in x.iter_mut() {
                *v += bt.sqrt() * rng.normal() as f32 as f64;
            }
        }
        abar /= at;
    }
    for (i, (&g, &w)) in got.iter().zip(&x).enumerate() {
        let a = i % 3;
        let want = (w - tok.affine.shift[a] as f64) / tok.affine.scale[a] as f64;
        assert!(
            (g as f64 - want).abs() < 1e-4 * want.abs().max(1.0),
            "value {i}: {g} vs {want}"
        );
    }
}
