//! `pointnet-ae/1` files: a round trip keeps everything, and every bad file
//! is refused with one line naming the problem. Also bad inputs to the API.

mod common;

use forcing::rng::Rng;
use forcing::tensors::{self, Out};
use forcing::tokenizer::{chamfer, LrSchedule, Tokenizer, TokenizerConfig};

fn small_config() -> TokenizerConfig {
    TokenizerConfig {
        encoder_mlp: vec![8, 16],
        encoder_head: vec![12],
        z: 6,
        points: 32,
        decoder: vec![16, 8],
    }
}

fn trained_like() -> Tokenizer {
    let mut tok = Tokenizer::init(small_config(), 3).unwrap();
    let mut rng = Rng::new(4);
    let clouds: Vec<f32> = (0..2 * 32 * 3)
        .map(|_| 2.0 + 3.0 * rng.normal() as f32)
        .collect();
    tok.fit_affine(&clouds, 2, 32).unwrap();
    tok
}

type Entry = common::StEntry;

/// The tensors and metadata of a tokenizer, to edit into bad files.
fn parts(tok: &Tokenizer) -> (Vec<Entry>, common::StMeta) {
    common::st_parts(&tok.to_bytes().unwrap())
}

use common::st_bytes as bytes;

fn refused(bytes: &[u8], want: &str) {
    let err = Tokenizer::from_bytes(bytes, "bad.safetensors").unwrap_err();
    common::assert_refused(&err.to_string(), "bad.safetensors", want);
}

#[test]
fn save_and_load_round_trip() {
    let tok = trained_like();
    let dir = std::env::temp_dir().join(format!("forcing-tok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tok.safetensors");
    tok.save(&path).unwrap();
    let back = Tokenizer::load(&path).unwrap();
    assert_eq!(back.config, tok.config);
    assert_eq!(back.params, tok.params);
    assert_eq!(back.affine, tok.affine);
    // No temporary file is left next to it.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
    // The names and shapes are SPEC §6's.
    let (entries, meta) = parts(&tok);
    assert_eq!(meta["forcing.format"], "pointnet-ae/1");
    let shape = |n: &str| entries.iter().find(|e| e.0 == n).map(|e| e.1.clone());
    assert_eq!(shape("encoder.mlp.0.weight"), Some(vec![8, 3]));
    assert_eq!(shape("encoder.mlp.1.bias"), Some(vec![16]));
    assert_eq!(shape("encoder.head.0.weight"), Some(vec![12, 16]));
    assert_eq!(shape("encoder.head.1.weight"), Some(vec![6, 12]));
    assert_eq!(shape("decoder.layers.0.lin.weight"), Some(vec![16, 3]));
    assert_eq!(shape("decoder.layers.0.gate.weight"), Some(vec![16, 9]));
    assert_eq!(shape("decoder.layers.2.hyper.weight"), Some(vec![3, 9]));
    assert_eq!(shape("decoder.layers.2.hyper.bias"), None);
    assert_eq!(shape("affine.scale"), Some(vec![3]));
    assert_eq!(entries.len(), 2 * 2 + 2 * 2 + 3 * 5 + 2);
}

#[test]
fn default_config_has_spec_decoder_widths() {
    let cfg = TokenizerConfig::from_json("{}").unwrap();
    assert_eq!(cfg.decoder, vec![128, 256, 512, 256, 128]);
    let tok = Tokenizer::init(cfg, 0).unwrap();
    assert_eq!(tok.layout.decoder.len(), 6);
    assert_eq!(
        tok.tensor("decoder.layers.2.lin.weight").unwrap().len(),
        512 * 256
    );
}

#[test]
fn missing_tensor_is_refused() {
    let (mut e, meta) = parts(&trained_like());
    e.retain(|t| t.0 != "decoder.layers.1.gate.bias");
    refused(
        &bytes(&e, meta),
        "missing tensor 'decoder.layers.1.gate.bias'",
    );
}

#[test]
fn missing_affine_is_refused() {
    let (mut e, meta) = parts(&trained_like());
    e.retain(|t| t.0 != "affine.shift");
    refused(&bytes(&e, meta), "missing tensor 'affine.shift'");
}

#[test]
fn extra_tensor_is_refused() {
    let (mut e, meta) = parts(&trained_like());
    e.push((
        "decoder.layers.0.hyper.bias".into(),
        vec![16],
        vec![0.0; 16],
    ));
    refused(
        &bytes(&e, meta),
        "unexpected tensor 'decoder.layers.0.hyper.bias'",
    );
}

#[test]
fn wrong_shape_is_refused() {
    let (mut e, meta) = parts(&trained_like());
    let t = e
        .iter_mut()
        .find(|t| t.0 == "encoder.mlp.1.weight")
        .unwrap();
    t.1 = vec![8, 16];
    refused(
        &bytes(&e, meta),
        "tensor 'encoder.mlp.1.weight' has shape [8, 16], expected [16, 8]",
    );
}

#[test]
fn wrong_dtype_is_refused() {
    let (e, meta) = parts(&trained_like());
    let ints = vec![0i32; 3];
    let out: Vec<(String, Vec<usize>, Out<'_>)> = e
        .iter()
        .map(|(n, s, v)| {
            if n == "affine.scale" {
                (n.clone(), s.clone(), Out::I32(&ints))
            } else {
                (n.clone(), s.clone(), Out::F32(v))
            }
        })
        .collect();
    refused(
        &tensors::to_bytes(&out, Some(meta)).unwrap(),
        "tensor 'affine.scale' has dtype I32, expected F32",
    );
}

#[test]
fn non_finite_value_is_refused() {
    let (mut e, meta) = parts(&trained_like());
    e.iter_mut()
        .find(|t| t.0 == "encoder.head.0.bias")
        .unwrap()
        .2[5] = f32::NAN;
    refused(
        &bytes(&e, meta),
        "tensor 'encoder.head.0.bias' has a non-finite value at index 5",
    );
}

#[test]
fn non_positive_affine_scale_is_refused() {
    let (mut e, meta) = parts(&trained_like());
    e.iter_mut().find(|t| t.0 == "affine.scale").unwrap().2[1] = 0.0;
    refused(
        &bytes(&e, meta),
        "tensor 'affine.scale' has a non-positive value at index 1",
    );
}

#[test]
fn wrong_or_missing_format_is_refused() {
    let (e, mut meta) = parts(&trained_like());
    meta.insert("forcing.format".into(), "denoiser/1".into());
    refused(
        &bytes(&e, meta.clone()),
        "format 'denoiser/1' is not supported (expected pointnet-ae/1)",
    );
    meta.remove("forcing.format");
    refused(&bytes(&e, meta), "no 'forcing.format' in the metadata");
}

#[test]
fn bad_config_is_refused() {
    let (e, mut meta) = parts(&trained_like());
    meta.remove("forcing.config");
    refused(
        &bytes(&e, meta.clone()),
        "no 'forcing.config' in the metadata",
    );
    meta.insert("forcing.config".into(), r#"{"z": 0}"#.into());
    refused(&bytes(&e, meta.clone()), "bad tokenizer config: z = 0");
    meta.insert("forcing.config".into(), r#"{"decoder": [16, 0]}"#.into());
    refused(
        &bytes(&e, meta.clone()),
        "bad tokenizer config: decoder[1] = 0",
    );
    meta.insert("forcing.config".into(), r#"{"z": 6, "pionts": 32}"#.into());
    refused(&bytes(&e, meta.clone()), "unknown field `pionts`");
    meta.insert("forcing.config".into(), "{not json".into());
    refused(&bytes(&e, meta), "bad tokenizer config");
}

#[test]
fn a_config_that_does_not_match_the_tensors_is_refused() {
    let (e, mut meta) = parts(&trained_like());
    let mut cfg = small_config();
    cfg.z = 7;
    meta.insert("forcing.config".into(), cfg.to_json());
    refused(
        &bytes(&e, meta),
        "tensor 'encoder.head.1.weight' has shape [6, 12], expected [7, 12]",
    );
}

#[test]
fn garbage_and_missing_files_are_refused() {
    refused(b"not a safetensors file", "not a valid safetensors file");
    let err = Tokenizer::load(std::path::Path::new("/nonexistent/tok.safetensors")).unwrap_err();
    assert!(
        err.to_string()
            .starts_with("/nonexistent/tok.safetensors: "),
        "{err}"
    );
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let mut tok = trained_like();
    let msg = |r: forcing::Result<Vec<f32>>| r.unwrap_err().to_string();
    assert!(msg(tok.encode(&[0.0; 10], 1, 3))
        .contains("encode: 10 values do not make 1 clouds of 3 points"));
    assert!(msg(tok.encode(&[], 0, 3)).contains("encode: need at least one cloud"));
    assert!(msg(tok.encode(&[0.0, f32::NAN, 0.0], 1, 1))
        .contains("encode: non-finite value at index 1"));
    assert!(msg(tok.decode(&[0.0; 5], 1, 8, 0))
        .contains("decode: 5 latent values do not make 1 latents of size 6"));
    assert!(msg(tok.decode(&[0.0; 6], 1, 0, 0))
        .contains("decode: need at least one latent and one point"));
    assert!(msg(tok.decode(&[f32::INFINITY; 6], 1, 4, 0))
        .contains("decode: non-finite latent value at index 0"));
    let e = tok
        .train(
            &[0.0; 9],
            1,
            3,
            1,
            0,
            LrSchedule::constant(1e-3),
            0,
            None,
            |_, _| {},
        )
        .unwrap_err();
    assert!(
        e.to_string().contains("train: batch must be positive"),
        "{e}"
    );
    let e = tok
        .train(
            &[0.0; 9],
            1,
            3,
            1,
            1,
            LrSchedule::constant(f32::NAN),
            0,
            None,
            |_, _| {},
        )
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("train: learning rate must be positive"),
        "{e}"
    );
    // Supervision: the targets must match the clouds and fit the latent,
    // and the weight must be a finite non-negative number.
    let sup = |targets: &'static [f32], dim, weight| {
        Some(forcing::tokenizer::Supervision {
            targets,
            dim,
            weight,
        })
    };
    let cfg_z = tok.config.z;
    for (s, want) in [
        (
            sup(&[0.0; 3], 2, 1.0),
            "train: 3 targets for 1 clouds of 2 supervised latent values",
        ),
        (
            sup(&[0.0; 1], 1, -1.0),
            "the supervision weight must be finite and not negative, got -1",
        ),
        (
            sup(&[0.0; 1], 1, f32::NAN),
            "the supervision weight must be finite and not negative, got NaN",
        ),
    ] {
        let e = tok
            .train(
                &[0.0; 9],
                1,
                3,
                1,
                1,
                LrSchedule::constant(1e-3),
                0,
                s,
                |_, _| {},
            )
            .unwrap_err();
        assert!(e.to_string().contains(want), "{e}");
    }
    let wide: &'static [f32] = Box::leak(vec![0.0; cfg_z + 1].into_boxed_slice());
    let e = tok
        .train(
            &[0.0; 9],
            1,
            3,
            1,
            1,
            LrSchedule::constant(1e-3),
            0,
            sup(wide, cfg_z + 1, 1.0),
            |_, _| {},
        )
        .unwrap_err();
    assert!(
        e.to_string()
            .contains(&format!("supervised latent values (z {cfg_z})")),
        "{e}"
    );
    let decaying_to = |end| LrSchedule { start: 1e-3, end };
    let e = tok
        .train(
            &[0.0; 9],
            1,
            3,
            1,
            1,
            decaying_to(-1e-4),
            0,
            None,
            |_, _| {},
        )
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("train: final learning rate must be positive, got -0.0001"),
        "{e}"
    );
    let e = tok
        .train(
            &[0.0; 8],
            1,
            3,
            1,
            1,
            LrSchedule::constant(1e-3),
            0,
            None,
            |_, _| {},
        )
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("train: 8 values do not make 1 clouds of 3 points"),
        "{e}"
    );
    let e = tok.fit_affine(&[1.0; 9], 1, 3).unwrap_err();
    assert!(
        e.to_string()
            .contains("fit_affine: the points have no spread"),
        "{e}"
    );
    let mut grad = vec![0.0; tok.params.len()];
    let e = tok
        .loss_and_grad(&[0.0; 9], 1, 3, &[0], &[0.0; 9], None, &mut grad)
        .unwrap_err();
    assert!(e.to_string().contains("step 0 is not in 1..=200"), "{e}");
    let e = chamfer(&[0.0; 6], 2, &[0.0; 5], 2).unwrap_err();
    assert!(e.to_string().contains("chamfer: 6 and 5 values"), "{e}");
    let e = Tokenizer::init(
        TokenizerConfig {
            encoder_mlp: vec![],
            ..small_config()
        },
        0,
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("encoder_mlp needs at least one width"),
        "{e}"
    );
}

#[test]
fn chamfer_is_zero_for_equal_clouds_and_known_for_a_shift() {
    let a = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
    assert_eq!(chamfer(&a, 2, &a, 2).unwrap(), 0.0);
    // b = a shifted by 0.1 in z: every nearest squared distance is 0.01.
    let b = [0.0, 0.0, 0.1, 1.0, 0.0, 0.1];
    assert!((chamfer(&a, 2, &b, 2).unwrap() - 0.02).abs() < 1e-7);
    // One point against two: every nearest squared distance is 0.25, both ways.
    let c = [0.5, 0.0, 0.0];
    assert!((chamfer(&a, 2, &c, 1).unwrap() - 0.5).abs() < 1e-7);
}

/// Luo & Hu's decay: the start rate through the first half, then a straight
/// line to the end rate at the last step; computed here from the definition
/// in f64 on odd and even run lengths.
#[test]
fn learning_rate_decays_linearly_over_the_second_half() {
    let s = LrSchedule {
        start: 1e-3,
        end: 1e-4,
    };
    for steps in [1usize, 2, 7, 10, 36000] {
        let half = steps / 2;
        for step in 1..=steps {
            let want = if step <= half {
                1e-3
            } else {
                1e-3 + (1e-4 - 1e-3) * (step - half) as f64 / (steps - half) as f64
            };
            let got = s.at(step, steps) as f64;
            assert!(
                (got - want).abs() < 1e-9,
                "step {step} of {steps}: {got} vs {want}"
            );
        }
        assert!((s.at(steps, steps) - 1e-4).abs() < 1e-10);
    }
    assert_eq!(LrSchedule::constant(2e-3).at(9, 10), 2e-3);
}
