//! How precisely a tokenizer's latent holds the hole's position: a linear
//! least-squares probe from the latent of the cloud at reset to the block
//! centre, fit on 500 scenes and tested on 100 others (RMSE in mm, x and y,
//! for the partial and the full cloud; docs/benchmarks.md).
//!
//! With `relative` after the tokenizer, the clouds are taken relative to the
//! tip and so is the target (what a tokenizer trained on the task's
//! `relative_to = "proprio"` clouds sees, as the shipped one is).
//!
//! `cargo run --release --example latent_probe -- [TOKENIZER [relative]]`

use forcing::task::generate::episode_seeds;
use forcing::task::sim::{SimOptions, Simulator};
use forcing::tokenizer::Tokenizer;
use std::path::Path;

/// Solves the normal equations (AᵀA + λI) w = Aᵀy by Cholesky, in f64.
fn least_squares(a: &[Vec<f64>], y: &[f64]) -> Vec<f64> {
    let n = a[0].len();
    let mut m = vec![0.0; n * n];
    let mut r = vec![0.0; n];
    for (row, &v) in a.iter().zip(y) {
        for i in 0..n {
            r[i] += row[i] * v;
            for j in 0..n {
                m[i * n + j] += row[i] * row[j];
            }
        }
    }
    for i in 0..n {
        m[i * n + i] += 1e-9;
    }
    // Cholesky m = L Lᵀ in place (lower triangle).
    for j in 0..n {
        for k in 0..j {
            m[j * n + j] -= m[j * n + k] * m[j * n + k];
        }
        m[j * n + j] = m[j * n + j].sqrt();
        for i in j + 1..n {
            for k in 0..j {
                m[i * n + j] -= m[i * n + k] * m[j * n + k];
            }
            m[i * n + j] /= m[j * n + j];
        }
    }
    for i in 0..n {
        for k in 0..i {
            r[i] -= m[i * n + k] * r[k];
        }
        r[i] /= m[i * n + i];
    }
    for i in (0..n).rev() {
        for k in i + 1..n {
            r[i] -= m[k * n + i] * r[k];
        }
        r[i] /= m[i * n + i];
    }
    r
}

fn main() -> forcing::Result<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or("assets/demo/tokenizer.safetensors".into());
    let relative = std::env::args().nth(2).is_some_and(|a| a == "relative");
    let tok = Tokenizer::load(Path::new(&path))?;
    let mut sim = Simulator::new(SimOptions::default())?;
    // Features [z, 1] and targets (block x, y) per scene, for both clouds.
    let mut rows = [Vec::new(), Vec::new()];
    let mut targets = Vec::new();
    for s in episode_seeds(77, 600) {
        let obs = sim.reset(s);
        let b = sim.physics().block;
        let origin: &[f32] = if relative {
            &obs.proprio[..3]
        } else {
            &[0.0; 3]
        };
        targets.push([b.x - origin[0] as f64, b.y - origin[1] as f64]);
        let mut clouds = [
            obs.pc_partial.clone().expect("a cloud at reset"),
            obs.pc_full.clone(),
        ];
        for c in &mut clouds {
            forcing::data::frame::relative_to(c, origin, Default::default());
        }
        for (k, pts) in clouds.iter().enumerate() {
            let z = tok.encode(pts, 1, pts.len() / 3)?;
            let mut f: Vec<f64> = z.iter().map(|&v| v as f64).collect();
            f.push(1.0);
            rows[k].push(f);
        }
    }
    println!("| cloud | RMSE x (mm) | RMSE y (mm) |");
    println!("| --- | --- | --- |");
    for (k, name) in ["partial", "full"].iter().enumerate() {
        let mut rmse = [0.0; 2];
        for (c, r) in rmse.iter_mut().enumerate() {
            let y: Vec<f64> = targets[..500].iter().map(|t| t[c]).collect();
            let w = least_squares(&rows[k][..500], &y);
            let se: f64 = rows[k][500..]
                .iter()
                .zip(&targets[500..])
                .map(|(f, t)| (f.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>() - t[c]).powi(2))
                .sum();
            *r = (se / 100.0).sqrt() * 1e3;
        }
        println!("| {name} | {:.1} | {:.1} |", rmse[0], rmse[1]);
    }
    Ok(())
}
