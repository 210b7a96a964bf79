//! Time per training step, encode and decode of the tokenizer with SPEC §5's
//! widths (Luo & Hu's autoencoder config), on the CPU backend.
//! `cargo bench --bench tokenizer`.

use forcing::rng::Rng;
use forcing::tokenizer::{LrSchedule, Tokenizer, TokenizerConfig};
use std::time::Instant;

fn main() {
    let cfg = TokenizerConfig::default();
    let n = cfg.points;
    let mut tok = Tokenizer::init(cfg.clone(), 0).expect("default config is valid");
    println!(
        "config: encoder 3→{:?}→head {:?}→z {}, decoder 3→{:?}→3, {} parameters, {} threads",
        cfg.encoder_mlp,
        cfg.encoder_head,
        cfg.z,
        cfg.decoder,
        tok.params.len(),
        rayon::current_num_threads()
    );
    let mut rng = Rng::new(1);
    for &(batch, points) in &[(8usize, 512usize), (16, 512), (4, n)] {
        let clouds = rng.normals(batch * points * 3);
        let mut train = |steps| {
            let lr = LrSchedule::constant(1e-3);
            tok.train(&clouds, batch, points, steps, batch, lr, 0, None, |_, _| {})
                .expect("train")
        };
        // One warm-up step, then a timed run.
        train(1);
        let steps = 5;
        let start = Instant::now();
        train(steps);
        let s = start.elapsed().as_secs_f64() / steps as f64;
        println!(
            "train step, batch {batch} × {points} points: {:.0} ms ({:.0} points/s)",
            1e3 * s,
            (batch * points) as f64 / s
        );
    }
    let clouds = rng.normals(32 * n * 3);
    let start = Instant::now();
    let z = tok.encode(&clouds, 32, n).expect("encode");
    println!(
        "encode, 32 clouds × {n} points: {:.0} ms",
        1e3 * start.elapsed().as_secs_f64()
    );
    let start = Instant::now();
    tok.decode(&z[..cfg.z], 1, n, 0).expect("decode");
    println!(
        "decode (200 DDPM steps), 1 cloud × {n} points: {:.2} s",
        start.elapsed().as_secs_f64()
    );
}
