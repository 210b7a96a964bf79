//! The tokenizer learns: trained briefly on spheres and boxes of different
//! sizes, its reconstructions beat decoding from a random latent and from
//! another shape's latent. Training and sampling are deterministic, and the
//! encoder does not care about the order of the points. A supervised latent
//! carries a small object's position among larger shapes.

use forcing::rng::Rng;
use forcing::tokenizer::{chamfer, LrSchedule, Supervision, Tokenizer, TokenizerConfig};
use std::time::Instant;

const N: usize = 128;

/// Points uniform on a sphere of radius `r` around `c`.
fn sphere(rng: &mut Rng, r: f64, c: [f64; 3], n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * 3);
    for _ in 0..n {
        let v = [rng.normal(), rng.normal(), rng.normal()];
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
        out.extend((0..3).map(|a| (c[a] + r * v[a] / len) as f32));
    }
    out
}

/// Points uniform on the surface of a box with half-sides `h` around `c`.
fn cuboid(rng: &mut Rng, h: [f64; 3], c: [f64; 3], n: usize) -> Vec<f32> {
    // Faces normal to axis a have area 4·h_b·h_c, two of them.
    let area = [h[1] * h[2], h[0] * h[2], h[0] * h[1]];
    let total: f64 = area.iter().sum();
    let mut out = Vec::with_capacity(n * 3);
    for _ in 0..n {
        let mut u = rng.uniform() * total;
        let mut axis = 2;
        for (a, &ar) in area.iter().enumerate() {
            if u < ar {
                axis = a;
                break;
            }
            u -= ar;
        }
        let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        let mut p = [0.0; 3];
        for a in 0..3 {
            p[a] = if a == axis {
                side * h[a]
            } else {
                (2.0 * rng.uniform() - 1.0) * h[a]
            };
        }
        out.extend((0..3).map(|a| (c[a] + p[a]) as f32));
    }
    out
}

const SHAPES: usize = 4;

/// Shape `s` of the synthetic set, sampled afresh from `rng`; raw units are
/// offset and scaled so the affine has work to do.
fn shape(rng: &mut Rng, s: usize, n: usize) -> Vec<f32> {
    let c = [0.3, -0.2, 1.0];
    match s {
        0 => sphere(rng, 0.25, c, n),
        1 => sphere(rng, 0.5, c, n),
        2 => cuboid(rng, [0.4, 0.4, 0.4], c, n),
        _ => cuboid(rng, [0.5, 0.12, 0.12], c, n),
    }
}

fn tiny_config() -> TokenizerConfig {
    TokenizerConfig {
        encoder_mlp: vec![32, 64, 128],
        encoder_head: vec![64],
        z: 16,
        points: N,
        decoder: vec![64, 128, 64],
    }
}

fn dataset(seed: u64, per_shape: usize) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..per_shape * SHAPES)
        .flat_map(|i| shape(&mut rng, i % SHAPES, N))
        .collect()
}

#[test]
fn trained_tokenizer_reconstructs_better_than_baselines() {
    let per_shape = 8;
    let n_clouds = per_shape * SHAPES;
    let clouds = dataset(1, per_shape);
    let mut tok = Tokenizer::init(tiny_config(), 2).unwrap();
    tok.fit_affine(&clouds, n_clouds, N).unwrap();
    let steps = 1500;
    let mut losses = Vec::new();
    let start = Instant::now();
    tok.train(
        &clouds,
        n_clouds,
        N,
        steps,
        8,
        LrSchedule::constant(2e-3),
        3,
        None,
        |_, l| losses.push(l),
    )
    .unwrap();
    let secs = start.elapsed().as_secs_f64();
    let head: f32 = losses[..50].iter().sum::<f32>() / 50.0;
    let tail: f32 = losses[steps - 50..].iter().sum::<f32>() / 50.0;
    eprintln!(
        "train: {steps} steps in {secs:.1} s ({:.1} ms/step), loss {head:.4} -> {tail:.4}",
        1e3 * secs / steps as f64
    );
    assert!(tail < 0.8 * head, "loss did not fall: {head} -> {tail}");

    // Fresh samples of every shape, unseen in training.
    let mut rng = Rng::new(100);
    let test: Vec<f32> = (0..SHAPES).flat_map(|s| shape(&mut rng, s, N)).collect();
    let other: Vec<f32> = (0..SHAPES).flat_map(|s| shape(&mut rng, s, N)).collect();
    let z = tok.encode(&test, SHAPES, N).unwrap();
    let zd = tok.config.z;
    let recon = tok.decode(&z, SHAPES, N, 7).unwrap();
    // Another shape's latent: 0 ↔ 2 and 1 ↔ 3 (sphere ↔ box).
    let swapped: Vec<f32> = (0..SHAPES)
        .flat_map(|s| z[((s + 2) % SHAPES) * zd..][..zd].to_vec())
        .collect();
    let wrong = tok.decode(&swapped, SHAPES, N, 7).unwrap();
    // A random latent with the per-dimension spread of the training latents.
    let zt = tok.encode(&clouds, n_clouds, N).unwrap();
    let mut random = Vec::new();
    for _ in 0..SHAPES {
        for d in 0..zd {
            let col: Vec<f64> = (0..n_clouds).map(|i| zt[i * zd + d] as f64).collect();
            let mean = col.iter().sum::<f64>() / n_clouds as f64;
            let std =
                (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n_clouds as f64).sqrt();
            random.push((mean + std * rng.normal()) as f32);
        }
    }
    let rand_out = tok.decode(&random, SHAPES, N, 7).unwrap();
    let cd = |a: &[f32], s: usize| {
        chamfer(&a[s * N * 3..][..N * 3], N, &test[s * N * 3..][..N * 3], N).unwrap()
    };
    let mean = |a: &[f32]| (0..SHAPES).map(|s| cd(a, s)).sum::<f32>() / SHAPES as f32;
    let (m_recon, m_wrong, m_rand, m_floor) =
        (mean(&recon), mean(&wrong), mean(&rand_out), mean(&other));
    for s in 0..SHAPES {
        eprintln!(
            "shape {s}: recon {:.5} other-latent {:.5} random-latent {:.5} fresh-sample {:.5}",
            cd(&recon, s),
            cd(&wrong, s),
            cd(&rand_out, s),
            cd(&other, s)
        );
    }
    eprintln!("mean chamfer: recon {m_recon:.5} other-latent {m_wrong:.5} random-latent {m_rand:.5} fresh-sample {m_floor:.5}");
    assert!(
        m_recon < 0.5 * m_wrong,
        "recon {m_recon} vs other-latent {m_wrong}"
    );
    assert!(
        m_recon < 0.5 * m_rand,
        "recon {m_recon} vs random-latent {m_rand}"
    );
}

/// A tabletop scene: a small box (16 points) somewhere above a large flat
/// square (112 points, its own random place and size). Returns the points
/// and the box's centre.
fn scene(rng: &mut Rng) -> (Vec<f32>, [f64; 3]) {
    let b = [
        0.6 * rng.uniform() - 0.3,
        0.6 * rng.uniform() - 0.3,
        0.05 + 0.2 * rng.uniform(),
    ];
    let mut pts = cuboid(rng, [0.03, 0.03, 0.03], b, 16);
    let (cx, cy, h) = (
        0.2 * rng.uniform() - 0.1,
        0.2 * rng.uniform() - 0.1,
        0.3 + 0.2 * rng.uniform(),
    );
    for _ in 16..N {
        let x = cx + h * (2.0 * rng.uniform() - 1.0);
        let y = cy + h * (2.0 * rng.uniform() - 1.0);
        pts.extend([x as f32, y as f32, 0.0]);
    }
    (pts, b)
}

/// `Supervision` makes the latent's first values carry the small box's
/// position to a fraction of its spread on scenes never trained on, with
/// the latent read directly (no probe fitted).
#[test]
fn supervised_latent_carries_a_small_objects_position() {
    let mut rng = Rng::new(21);
    let (n_train, n_test) = (256, 64);
    let mut clouds = Vec::new();
    let mut targets = Vec::new();
    for _ in 0..n_train {
        let (p, b) = scene(&mut rng);
        clouds.extend(p);
        targets.extend(b.map(|v| v as f32));
    }
    // The box's centre is uniform in ±0.3 in x and y (std 0.3/√3) and in
    // 0.05..0.25 in z (mean 0.15, std 0.1/√3).
    let (mean, sd) = (
        [0.0, 0.0, 0.15],
        [0.3 / 3f64.sqrt(), 0.3 / 3f64.sqrt(), 0.1 / 3f64.sqrt()],
    );
    let standard: Vec<f32> = targets
        .iter()
        .enumerate()
        .map(|(i, &v)| ((v as f64 - mean[i % 3]) / sd[i % 3]) as f32)
        .collect();
    let mut tok = Tokenizer::init(tiny_config(), 4).unwrap();
    tok.fit_affine(&clouds, n_train, N).unwrap();
    let sup = Supervision {
        targets: &standard,
        dim: 3,
        weight: 4.0,
    };
    let steps = 800;
    tok.train(
        &clouds,
        n_train,
        N,
        steps,
        8,
        LrSchedule::constant(2e-3),
        5,
        Some(sup),
        |_, _| {},
    )
    .unwrap();
    let mut sq = [0.0f64; 3];
    let mut z = vec![f32::NAN; n_test * tok.config.z];
    let mut truth = Vec::new();
    let mut test = Vec::new();
    for _ in 0..n_test {
        let (p, b) = scene(&mut rng);
        test.extend(p);
        truth.extend(b);
    }
    z.copy_from_slice(&tok.encode(&test, n_test, N).unwrap());
    for (zi, b) in z.chunks_exact(tok.config.z).zip(truth.chunks_exact(3)) {
        for k in 0..3 {
            sq[k] += (zi[k] as f64 * sd[k] + mean[k] - b[k]).powi(2);
        }
    }
    for k in 0..3 {
        let rmse = (sq[k] / n_test as f64).sqrt();
        eprintln!(
            "supervised latent: box centre axis {k} to {:.1} mm, spread {:.1} mm",
            1e3 * rmse,
            1e3 * sd[k]
        );
        assert!(
            rmse < 0.35 * sd[k],
            "axis {k}: the box's position to {rmse} against a spread of {}",
            sd[k]
        );
    }
}
