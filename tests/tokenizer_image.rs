//! The image tokenizer (`tokenizer::image`): its forward against a naive f64
//! reference written here (direct loops over pixels, no patch rows), every
//! parameter gradient against central differences of that reference,
//! `patch-ae/1` round trips and bad files, configs, and training.

mod common;

use common::fresh_seed;
use forcing::rng::Rng;
use forcing::tokenizer::image::ImageLayout;
use forcing::tokenizer::layout::Lin;
use forcing::tokenizer::{Encoders, ImageTokenizer, ImageTokenizerConfig, LrSchedule};

fn small(channels: usize, side: usize, patch: usize) -> ImageTokenizerConfig {
    ImageTokenizerConfig {
        channels,
        height: side,
        width: side + patch,
        patch,
        embed: 3,
        hidden: 5,
        z: 4,
    }
}

/// A tokenizer with every parameter and statistic drawn from `seed`.
fn random_tokenizer(cfg: ImageTokenizerConfig, seed: u64) -> ImageTokenizer {
    let mut tok = ImageTokenizer::init(cfg, seed).unwrap();
    let mut rng = Rng::new(seed ^ 0x1A6E);
    for v in &mut tok.params {
        *v = (rng.normal() * 0.5) as f32;
    }
    for c in 0..tok.config.channels {
        tok.norm.mean[c] = (0.3 + 0.4 * rng.uniform()) as f32;
        tok.norm.std[c] = (0.1 + 0.3 * rng.uniform()) as f32;
    }
    tok
}

// ---------------------------------------------------------------- f64 reference

fn w(p: &[f64], l: Lin, o: usize, i: usize) -> f64 {
    p[l.w + o * l.inp + i]
}

fn bias(p: &[f64], l: Lin, o: usize) -> f64 {
    l.b.map_or(0.0, |b| p[b + o])
}

fn dense(p: &[f64], l: Lin, x: &[f64], relu: bool) -> Vec<f64> {
    (0..l.out)
        .map(|o| {
            let v = bias(p, l, o) + (0..l.inp).map(|i| w(p, l, o, i) * x[i]).sum::<f64>();
            if relu {
                v.max(0.0)
            } else {
                v
            }
        })
        .collect()
}

/// One normalised frame `[C, H, W]` through the encoder, with the patch
/// embedding as a strided convolution over pixels.
fn ref_encode(c: &ImageTokenizerConfig, lay: &ImageLayout, p: &[f64], x: &[f64]) -> Vec<f64> {
    let (s, h, wd) = (c.patch, c.height, c.width);
    let mut flat = Vec::new();
    for py in 0..h / s {
        for px in 0..wd / s {
            for j in 0..c.embed {
                let mut v = bias(p, lay.patch, j);
                for ch in 0..c.channels {
                    for dy in 0..s {
                        for dx in 0..s {
                            let k = (ch * s + dy) * s + dx;
                            v += w(p, lay.patch, j, k)
                                * x[(ch * h + py * s + dy) * wd + px * s + dx];
                        }
                    }
                }
                flat.push(v.max(0.0));
            }
        }
    }
    let hidden = dense(p, lay.fc, &flat, true);
    dense(p, lay.z, &hidden, false)
}

/// A latent through the decoder to a normalised frame `[C, H, W]`, the last
/// layer as a strided transposed convolution.
fn ref_decode(c: &ImageTokenizerConfig, lay: &ImageLayout, p: &[f64], z: &[f64]) -> Vec<f64> {
    let (s, h, wd) = (c.patch, c.height, c.width);
    let hidden = dense(p, lay.dfc, z, true);
    let grid = dense(p, lay.grid, &hidden, true);
    let mut out = vec![0.0; c.channels * h * wd];
    let gw = wd / s;
    for ch in 0..c.channels {
        for y in 0..h {
            for x in 0..wd {
                let patch = (y / s) * gw + x / s;
                let k = (ch * s + y % s) * s + x % s;
                let f = &grid[patch * c.embed..(patch + 1) * c.embed];
                out[(ch * h + y) * wd + x] = bias(p, lay.dpatch, k)
                    + (0..c.embed)
                        .map(|j| w(p, lay.dpatch, k, j) * f[j])
                        .sum::<f64>();
            }
        }
    }
    out
}

/// The mean squared reconstruction error of normalised frames.
fn ref_loss(c: &ImageTokenizerConfig, lay: &ImageLayout, p: &[f64], x: &[f64], b: usize) -> f64 {
    let d = c.frame_dim();
    let mut sum = 0.0;
    for f in x.chunks_exact(d).take(b) {
        let y = ref_decode(c, lay, p, &ref_encode(c, lay, p, f));
        sum += y.iter().zip(f).map(|(a, t)| (a - t).powi(2)).sum::<f64>();
    }
    sum / (b * d) as f64
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

fn normalise(tok: &ImageTokenizer, frames: &[f32]) -> Vec<f64> {
    let plane = tok.config.height * tok.config.width;
    let ch = tok.config.channels;
    frames
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let c = (i / plane) % ch;
            (v as f64 - tok.norm.mean[c] as f64) / tok.norm.std[c] as f64
        })
        .collect()
}

// ---------------------------------------------------------------- tests

#[test]
fn encode_and_decode_match_the_naive_reference() {
    let seed = fresh_seed("image tokenizer forward");
    let mut rng = Rng::new(seed);
    for (channels, side, patch) in [(3, 4, 2), (1, 6, 3), (3, 8, 4), (1, 2, 1)] {
        let tok = random_tokenizer(small(channels, side, patch), rng.next_u64());
        let (c, lay) = (&tok.config, &tok.layout);
        let b = 1 + rng.below(4) as usize;
        let frames: Vec<f32> = (0..b * c.frame_dim())
            .map(|_| rng.uniform() as f32)
            .collect();
        let z = tok.encode(&frames, b).unwrap();
        let p = f64s(&tok.params);
        let x = normalise(&tok, &frames);
        let mut want_z = Vec::new();
        for f in x.chunks_exact(c.frame_dim()) {
            want_z.extend(ref_encode(c, lay, &p, f));
        }
        let err = common::rel_err64(&z, &want_z);
        assert!(
            err < 1e-5,
            "{channels}×{side}, patch {patch}: encode rel err {err:e}"
        );
        let frames_back = tok.decode(&z, b).unwrap();
        let mut want = Vec::new();
        for zf in want_z.chunks_exact(c.z) {
            let y = ref_decode(c, lay, &p, zf);
            let plane = c.height * c.width;
            want.extend(y.iter().enumerate().map(|(i, &v)| {
                let ch = i / plane;
                v * tok.norm.std[ch] as f64 + tok.norm.mean[ch] as f64
            }));
        }
        let err = common::rel_err64(&frames_back, &want);
        assert!(
            err < 1e-5,
            "{channels}×{side}, patch {patch}: decode rel err {err:e}"
        );
    }
}

#[test]
fn every_gradient_matches_central_differences() {
    let seed = fresh_seed("image tokenizer gradient");
    let mut rng = Rng::new(seed);
    for (channels, side, patch) in [(3, 4, 2), (1, 6, 3)] {
        let tok = random_tokenizer(small(channels, side, patch), rng.next_u64());
        let (c, lay) = (&tok.config, &tok.layout);
        let b = 2;
        let x: Vec<f32> = (0..b * c.frame_dim())
            .map(|_| rng.normal() as f32)
            .collect();
        let mut grad = vec![0.0; tok.params.len()];
        let loss = tok.loss_and_grad(&x, b, &mut grad).unwrap();
        let (mut p, xs) = (f64s(&tok.params), f64s(&x));
        let want = ref_loss(c, lay, &p, &xs, b);
        assert!(
            ((loss as f64) - want).abs() <= 1e-5 * want.abs().max(1.0),
            "loss {loss} vs reference {want}"
        );
        const H: f64 = 1e-6;
        for i in 0..p.len() {
            let v = p[i];
            p[i] = v + H;
            let up = ref_loss(c, lay, &p, &xs, b);
            p[i] = v - H;
            let down = ref_loss(c, lay, &p, &xs, b);
            p[i] = v;
            let numeric = (up - down) / (2.0 * H);
            let err = (grad[i] as f64 - numeric).abs();
            assert!(
                err <= 1e-4 + 1e-3 * numeric.abs(),
                "{channels}×{side}, patch {patch}: parameter {i}: analytic {} vs numeric {numeric}",
                grad[i]
            );
        }
    }
}

#[test]
fn gradients_accumulate_into_the_buffer() {
    let tok = random_tokenizer(small(3, 4, 2), 9);
    let x: Vec<f32> = (0..tok.config.frame_dim())
        .map(|i| (i as f32).sin())
        .collect();
    let mut once = vec![0.0; tok.params.len()];
    tok.loss_and_grad(&x, 1, &mut once).unwrap();
    let mut twice = once.clone();
    tok.loss_and_grad(&x, 1, &mut twice).unwrap();
    for (a, b) in once.iter().zip(&twice) {
        assert!((2.0 * a - b).abs() <= 1e-6 * a.abs().max(1.0), "{a} {b}");
    }
}

/// Frames of one bright square on a dark ground at random places: what a
/// camera sees of a moving object.
fn squares(rng: &mut Rng, n: usize, c: &ImageTokenizerConfig) -> Vec<f32> {
    let mut out = vec![0.1f32; n * c.frame_dim()];
    for f in out.chunks_exact_mut(c.frame_dim()) {
        let (y0, x0) = (
            rng.below(c.height as u64 - 2) as usize,
            rng.below(c.width as u64 - 2) as usize,
        );
        for ch in 0..c.channels {
            for y in y0..y0 + 3 {
                for x in x0..x0 + 3 {
                    f[(ch * c.height + y) * c.width + x] = 0.5 + 0.2 * ch as f32;
                }
            }
        }
    }
    out
}

#[test]
fn training_lowers_the_reconstruction_error_and_repeats_bit_for_bit() {
    let cfg = ImageTokenizerConfig {
        embed: 8,
        hidden: 32,
        z: 8,
        ..ImageTokenizerConfig::for_frame(3, 8, 8)
    };
    let seed = fresh_seed("image tokenizer training");
    let mut rng = Rng::new(seed);
    let frames = squares(&mut rng, 64, &cfg);
    let run = || {
        let mut tok = ImageTokenizer::init(cfg.clone(), seed).unwrap();
        tok.fit_norm(&frames, 64).unwrap();
        let mut losses = Vec::new();
        tok.train(
            &frames,
            64,
            300,
            16,
            LrSchedule::constant(3e-3),
            seed,
            |_, l| losses.push(l),
        )
        .unwrap();
        (tok, losses)
    };
    let (tok, losses) = run();
    let first: f32 = losses[..10].iter().sum::<f32>() / 10.0;
    let last: f32 = losses[losses.len() - 10..].iter().sum::<f32>() / 10.0;
    assert!(last < 0.5 * first, "loss {first} → {last}");
    let (again, _) = run();
    assert_eq!(tok.params, again.params, "same seed, same weights");
    // The statistics are the frames' own.
    let plane = 64.0;
    let mean0: f32 = frames.chunks_exact(64).step_by(3).flatten().sum::<f32>() / (64.0 * plane);
    assert!((tok.norm.mean[0] - mean0).abs() < 1e-5);
}

type Entry = common::StEntry;
type Meta = common::StMeta;

fn parts(tok: &ImageTokenizer) -> (Vec<Entry>, Meta) {
    common::st_parts(&tok.to_bytes().unwrap())
}

#[test]
fn files_round_trip_and_bad_files_are_refused_in_one_line() {
    let tok = random_tokenizer(small(3, 4, 2), fresh_seed("image tokenizer file"));
    let dir = std::env::temp_dir().join(format!("forcing-imgtok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("img.safetensors");
    tok.save(&path).unwrap();
    let back = ImageTokenizer::load(&path).unwrap();
    assert_eq!(back.config, tok.config);
    assert_eq!(back.params, tok.params);
    assert_eq!(back.norm, tok.norm);
    // Either kind loads through `Encoders`, which tells them apart.
    let enc = Encoders::load(&[&path]).unwrap();
    assert!(enc.cloud.is_none());
    assert_eq!(enc.image.unwrap().params, tok.params);
    let err = Encoders::load(&[&path, &path]).unwrap_err().to_string();
    assert!(err.contains("a second image tokenizer"), "{err}");
    // A model file is not a tokenizer of either kind.
    let err = Encoders::load(&[std::path::Path::new("assets/demo/denoiser.safetensors")])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(
            "format 'denoiser/1' is not a tokenizer (expected pointnet-ae/1 or patch-ae/1)"
        ),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();

    let (entries, meta) = parts(&tok);
    assert_eq!(meta["forcing.format"], "patch-ae/1");
    let shape = |n: &str| entries.iter().find(|e| e.0 == n).map(|e| e.1.clone());
    assert_eq!(shape("encoder.patch.weight"), Some(vec![3, 12]));
    assert_eq!(shape("encoder.fc.weight"), Some(vec![5, 6 * 3]));
    assert_eq!(shape("decoder.patch.weight"), Some(vec![12, 3]));
    assert_eq!(shape("norm.std"), Some(vec![3]));

    let edit = |f: &dyn Fn(&mut Vec<Entry>, &mut Meta)| {
        let (mut e, mut m) = (entries.clone(), meta.clone());
        f(&mut e, &mut m);
        common::st_bytes(&e, m)
    };
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            edit(&|e, _| e.retain(|t| t.0 != "decoder.grid.bias")),
            "missing tensor 'decoder.grid.bias'",
        ),
        (
            edit(&|e, _| e.push(("extra".into(), vec![1], vec![0.0]))),
            "unexpected tensor 'extra'",
        ),
        (
            edit(&|e, _| {
                let t = e.iter_mut().find(|t| t.0 == "encoder.z.weight").unwrap();
                t.1 = vec![t.1[1], t.1[0]];
            }),
            "encoder.z.weight",
        ),
        (
            edit(&|e, _| e.iter_mut().find(|t| t.0 == "norm.std").unwrap().2[1] = 0.0),
            "'norm.std' has a non-positive value at index 1",
        ),
        (
            edit(&|e, _| e.iter_mut().find(|t| t.0 == "encoder.fc.bias").unwrap().2[0] = f32::NAN),
            "non-finite",
        ),
        (
            edit(&|_, m| {
                m.insert("forcing.format".into(), "patch-ae/9".into());
            }),
            "format 'patch-ae/9' is not supported",
        ),
        (
            edit(&|_, m| {
                m.insert(
                    "forcing.config".into(),
                    r#"{"channels":3,"height":4,"width":6,"patch":4}"#.into(),
                );
            }),
            "do not tile",
        ),
        (
            edit(&|_, m| {
                m.insert(
                    "forcing.config".into(),
                    r#"{"channels":3,"height":4,"width":6,"patch":2,"colour":1}"#.into(),
                );
            }),
            "unknown field `colour`",
        ),
        (
            edit(&|_, m| {
                m.insert(
                    "forcing.config".into(),
                    r#"{"channels":3,"height":4,"width":6,"patch":2,"hidden":1000000000}"#.into(),
                );
            }),
            "hidden = 1000000000 is not in",
        ),
    ];
    for (b, want) in cases {
        let err = ImageTokenizer::from_bytes(&b, "bad.safetensors").unwrap_err();
        common::assert_refused(&err.to_string(), "bad.safetensors", want);
    }
}

#[test]
fn configs_and_inputs_are_checked() {
    for (json, want) in [
        (
            r#"{"channels":2,"height":4,"width":4}"#,
            "channels = 2 is not 1 or 3",
        ),
        (r#"{"channels":3,"height":0,"width":4}"#, "height = 0"),
        (
            r#"{"channels":3,"height":6,"width":6,"patch":4}"#,
            "do not tile a 6 × 6 frame",
        ),
        (r#"{"channels":3,"height":4,"width":4,"z":0}"#, "z = 0"),
        (
            r#"{"channels":3,"height":4096,"width":4096,"patch":1,"embed":64}"#,
            "too large",
        ),
        ("[1]", "bad image tokenizer config"),
    ] {
        let err = ImageTokenizerConfig::from_json(json)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(want),
            "{json}: '{err}' does not mention '{want}'"
        );
    }
    let err = ImageTokenizerConfig::from_json_for(r#"{"height":8}"#, 3, 4, 4)
        .unwrap_err()
        .to_string();
    assert!(err.contains("height = 8 but the frames have 4"), "{err}");
    let cfg = ImageTokenizerConfig::from_json_for(r#"{"z":6}"#, 1, 4, 8).unwrap();
    assert_eq!((cfg.channels, cfg.height, cfg.width, cfg.z), (1, 4, 8, 6));

    let tok = random_tokenizer(small(3, 4, 2), 5);
    let d = tok.config.frame_dim();
    let err = tok.encode(&vec![0.5; d + 1], 1).unwrap_err().to_string();
    assert!(err.contains("do not make 1 frames of 3 × 4 × 6"), "{err}");
    let mut bad = vec![0.5; d];
    bad[7] = f32::INFINITY;
    let err = tok.encode(&bad, 1).unwrap_err().to_string();
    assert!(err.contains("non-finite value at index 7"), "{err}");
    let err = tok.decode(&[0.0; 3], 1).unwrap_err().to_string();
    assert!(err.contains("do not make 1 latents of size 4"), "{err}");
    let err = tok.decode(&[f32::NAN; 4], 1).unwrap_err().to_string();
    assert!(err.contains("non-finite latent"), "{err}");
}

/// SSIM of two planes written two-pass (means first, then centred sums),
/// another order of the same sums than the library's one-pass moments.
fn ref_ssim(a: &[f32], b: &[f32], c: usize, h: usize, w: usize) -> f64 {
    let (c1, c2) = (1e-4, 9e-4);
    let (wh, ww) = (7.min(h), 7.min(w));
    let n = (wh * ww) as f64;
    let mut per_channel = Vec::new();
    for ch in 0..c {
        let at = |v: &[f32], y: usize, x: usize| v[(ch * h + y) * w + x] as f64;
        let mut vals = Vec::new();
        for y0 in 0..=h - wh {
            for x0 in 0..=w - ww {
                let pts: Vec<(f64, f64)> = (y0..y0 + wh)
                    .flat_map(|y| (x0..x0 + ww).map(move |x| (y, x)))
                    .map(|(y, x)| (at(a, y, x), at(b, y, x)))
                    .collect();
                let ma = pts.iter().map(|p| p.0).sum::<f64>() / n;
                let mb = pts.iter().map(|p| p.1).sum::<f64>() / n;
                let va = pts.iter().map(|p| (p.0 - ma).powi(2)).sum::<f64>() / (n - 1.0);
                let vb = pts.iter().map(|p| (p.1 - mb).powi(2)).sum::<f64>() / (n - 1.0);
                let cov = pts.iter().map(|p| (p.0 - ma) * (p.1 - mb)).sum::<f64>() / (n - 1.0);
                vals.push(
                    (2.0 * ma * mb + c1) * (2.0 * cov + c2)
                        / ((ma * ma + mb * mb + c1) * (va + vb + c2)),
                );
            }
        }
        per_channel.push(vals.iter().sum::<f64>() / vals.len() as f64);
    }
    per_channel.iter().sum::<f64>() / c as f64
}

#[test]
fn frame_scores_match_their_definitions() {
    use forcing::tokenizer::image::metrics;
    let mut rng = Rng::new(fresh_seed("frame scores"));
    for (c, h, w) in [(3, 12, 16), (1, 7, 7), (3, 24, 24), (1, 5, 9)] {
        let a: Vec<f32> = (0..c * h * w).map(|_| rng.uniform() as f32).collect();
        let b: Vec<f32> = a
            .iter()
            .map(|&v| (v + 0.2 * rng.normal() as f32).clamp(0.0, 1.0))
            .collect();
        let got = metrics::ssim(&a, &b, c, h, w);
        let want = ref_ssim(&a, &b, c, h, w);
        assert!(
            (got - want).abs() < 1e-9,
            "{c}×{h}×{w}: ssim {got} vs {want}"
        );
        assert!(got < 0.99, "noisy frames are not near-identical: {got}");
        assert!((metrics::ssim(&a, &a, c, h, w) - 1.0).abs() < 1e-9);
        let mse = a
            .iter()
            .zip(&b)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        assert!((metrics::mse(&a, &b) - mse).abs() < 1e-12);
    }
    assert!((metrics::psnr(0.01) - 20.0).abs() < 1e-12);
    assert!((metrics::psnr(1e-4) - 40.0).abs() < 1e-9);
}
