//! `denoiser/1` round trips and every bad-file case of SPEC §6.

mod common;

use common::*;
use forcing::checkpoint::{self, metadata, tensors_of, DENOISER_FORMAT};
use forcing::config::Prediction;
use forcing::rng::Rng;
use forcing::tensors::{self, Out};
use std::collections::HashMap;

fn model() -> forcing::model::Denoiser {
    let mut rng = Rng::new(fresh_seed("checkpoint"));
    random_model(
        random_config(&mut rng, Prediction::VPrediction),
        rng.next_u64(),
    )
}

fn err_of(bytes: Vec<u8>) -> String {
    checkpoint::from_bytes(&bytes, "ck.safetensors")
        .unwrap_err()
        .to_string()
}

/// The model's tensors with `edit` applied, serialised with `meta`.
fn with<'a>(
    m: &'a forcing::model::Denoiser,
    meta: HashMap<String, String>,
    edit: impl FnOnce(&mut Vec<(String, Vec<usize>, Out<'a>)>),
) -> Vec<u8> {
    let mut t = tensors_of(m, "");
    edit(&mut t);
    tensors::to_bytes(&t, Some(meta)).unwrap()
}

/// A config key forcing does not know is refused by name at every level:
/// a typo must not silently build another model.
#[test]
fn unknown_config_keys_are_refused_by_name() {
    let m = model();
    let good: serde_json::Value = serde_json::from_str(&m.config.to_json()).unwrap();
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit); 5] = [
        ("predicton", |v| {
            v["predicton"] = serde_json::json!("sample");
        }),
        ("dimm", |v| {
            v["modalities"][0]["dimm"] = serde_json::json!(3);
        }),
        ("etaa", |v| {
            v["sampling"] = serde_json::json!({"eta": 1.0, "min_sigma": 0.0, "etaa": 1});
        }),
        ("sensez", |v| {
            v["fusion"] = serde_json::json!({"senses": ["a"], "anchor": "b", "hidden": 4,
                "latent": 4, "dim": 4, "sensez": 1});
        }),
        ("fdp", |v| {
            v["fdp"] = serde_json::json!({"hidden": ["a"], "residual":
                {"d_model": 8, "n_heads": 2, "mlp_ratio": 4}});
        }),
    ];
    for (key, edit) in cases {
        let mut v = good.clone();
        edit(&mut v);
        let mut meta = metadata(DENOISER_FORMAT, &m.config);
        meta.insert("forcing.config".into(), v.to_string());
        let e = err_of(with(&m, meta, |_| {}));
        assert!(e.contains(key) && !e.contains('\n'), "{key}: {e}");
        if key != "fdp" {
            let e = forcing::config::Config::from_json(&v.to_string())
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
    }
}

/// Whole-number fields are written as JSON integers (`4`, not `4.0`), so a
/// PyTorch reader can pass them to integer APIs; a fractional ratio stays a
/// number.
#[test]
fn whole_numbers_are_written_as_integers() {
    let mut m = model();
    let v: serde_json::Value = serde_json::from_str(&m.config.to_json()).unwrap();
    assert!(v["mlp_ratio"].is_u64(), "{}", v["mlp_ratio"]);
    m.config.mlp_ratio = 2.5;
    m.config.d_model = 8;
    let v: serde_json::Value = serde_json::from_str(&m.config.to_json()).unwrap();
    assert_eq!(v["mlp_ratio"].as_f64(), Some(2.5));
    assert!(!v["mlp_ratio"].is_u64());
}

#[test]
fn round_trip_is_exact() {
    let m = model();
    let dir = std::env::temp_dir().join(format!("forcing-ck-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    checkpoint::save(&m, &path).unwrap();
    let back = checkpoint::load(&path).unwrap();
    assert_eq!(back.config, m.config);
    assert_eq!(back.params, m.params);
    assert_eq!(back.stats, m.stats);
    // No temporary file is left beside it.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn golden_checkpoint_loads() {
    let m = checkpoint::load(&golden("denoiser.safetensors")).unwrap();
    assert_eq!(m.config.d_model, 32);
    assert_eq!(m.config.prediction(), Prediction::Epsilon);
}

#[test]
fn half_precision_tensors_are_accepted() {
    let m = model();
    for (kind, dtype) in [
        ("f16", safetensors::Dtype::F16),
        ("bf16", safetensors::Dtype::BF16),
    ] {
        let t = tensors_of(&m, "");

        let mut bufs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (name, shape, data) in &t {
            let Out::F32(v) = data else { unreachable!() };
            let bytes: Vec<u8> = v
                .iter()
                .flat_map(|&x| match kind {
                    "f16" => half::f16::from_f32(x).to_le_bytes(),
                    _ => half::bf16::from_f32(x).to_le_bytes(),
                })
                .collect();
            bufs.push((name.clone(), shape.clone(), bytes));
        }
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bufs
            .iter()
            .map(|(n, s, b)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(dtype, s.clone(), b).unwrap(),
                )
            })
            .collect();
        let bytes =
            safetensors::serialize(views, Some(metadata(DENOISER_FORMAT, &m.config))).unwrap();
        let back = checkpoint::from_bytes(&bytes, "half").unwrap();
        let tol = if kind == "f16" { 1e-3 } else { 8e-3 };
        let e = rel_err(&back.params, &m.params);
        assert!(e < tol, "{kind}: rel err {e}");
    }
}

#[test]
fn save_as_rounds_the_weights_and_keeps_the_statistics() {
    use checkpoint::Precision;
    let m = model();
    let dir = std::env::temp_dir().join(format!("forcing-ck-half-{}", std::process::id()));
    let path = dir.join("m.safetensors");
    for (precision, dtype) in [
        (Precision::F16, safetensors::Dtype::F16),
        (Precision::BF16, safetensors::Dtype::BF16),
    ] {
        checkpoint::save_as(&m, &path, precision).unwrap();
        let file = tensors::TensorFile::read(&path).unwrap();
        for (name, t) in &file.tensors {
            let want = if name.starts_with("stats.") {
                safetensors::Dtype::F32
            } else {
                dtype
            };
            assert_eq!(t.stored, want, "{name}");
        }
        let back = checkpoint::load(&path).unwrap();
        let rounded: Vec<f32> = m
            .params
            .iter()
            .map(|&w| match precision {
                Precision::F16 => half::f16::from_f32(w).to_f32(),
                _ => half::bf16::from_f32(w).to_f32(),
            })
            .collect();
        assert_eq!(back.params, rounded, "{precision:?}");
        assert_eq!(back.stats, m.stats);
        assert_eq!(back.config, m.config);
    }
    checkpoint::save_as(&m, &path, Precision::F32).unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        checkpoint::to_bytes(&m).unwrap()
    );
    // A weight f16 cannot hold is refused, nothing written; bf16 holds it.
    let mut big = m.clone();
    big.params[3] = 1e6;
    let out = dir.join("big.safetensors");
    let err = checkpoint::save_as(&big, &out, Precision::F16)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("weight 3") && err.contains("bf16") && !out.exists(),
        "{err}"
    );
    checkpoint::save_as(&big, &out, Precision::BF16).unwrap();
    // bf16 keeps 8 bits of mantissa: 1e6 comes back within 0.4%.
    let back = checkpoint::load(&out).unwrap().params[3];
    assert!((back - 1e6).abs() < 4e3, "{back}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn every_bad_file_is_refused_with_the_name_of_the_problem() {
    let m = model();
    let meta = || metadata(DENOISER_FORMAT, &m.config);
    let e = err_of(with(&m, meta(), |t| {
        t.retain(|(n, _, _)| n != "blocks.0.attn.qkv.weight");
    }));
    assert!(
        e.contains("missing tensor 'blocks.0.attn.qkv.weight'"),
        "{e}"
    );

    let extra = [1.0f32];
    let e = err_of(with(&m, meta(), |t| {
        t.push(("blocks.99.oops".into(), vec![1], Out::F32(&extra)))
    }));
    assert!(e.contains("unexpected tensor 'blocks.99.oops'"), "{e}");

    let e = err_of(with(&m, meta(), |t| {
        let i = t.iter().position(|(n, _, _)| n == "embed.pos").unwrap();
        let s = &mut t[i].1;
        s.swap(0, 1);
        if s[0] == s[1] {
            s.insert(0, 1);
        }
    }));
    assert!(e.contains("'embed.pos' has shape"), "{e}");

    let ints = vec![0i32; m.config.d_model];
    let e = err_of(with(&m, meta(), |t| {
        let i = t
            .iter()
            .position(|(n, _, _)| n == "head.norm.weight")
            .unwrap();
        t[i].2 = Out::I32(&ints);
    }));
    assert!(e.contains("'head.norm.weight' has dtype I32"), "{e}");

    let mut nan = m.tensor(&m.layout.tensors[3]).to_vec();
    nan[0] = f32::NAN;
    let name3 = m.layout.tensors[3].name.clone();
    let e = err_of(with(&m, meta(), |t| t[3].2 = Out::F32(&nan)));
    assert!(
        e.contains(&format!("'{name3}' has a non-finite value")),
        "{e}"
    );

    let zero_std = vec![0.0f32; m.config.modalities[0].dim];
    let std_name = format!("stats.{}.std", m.config.modalities[0].name);
    let e = err_of(with(&m, meta(), |t| {
        let i = t.iter().position(|(n, _, _)| *n == std_name).unwrap();
        t[i].2 = Out::F32(&zero_std);
    }));
    assert!(e.contains(&std_name), "{e}");

    let mut bad_cfg = m.config.clone();
    bad_cfg.n_heads = bad_cfg.d_model + 1;
    let e = err_of(with(&m, metadata(DENOISER_FORMAT, &bad_cfg), |_| {}));
    assert!(e.contains("bad config") && e.contains("n_heads"), "{e}");

    let mut broken = meta();
    broken.insert("forcing.config".into(), "{not json".into());
    assert!(err_of(with(&m, broken, |_| {})).contains("bad config"));

    let mut wrong = meta();
    wrong.insert("forcing.format".into(), "something/9".into());
    assert!(err_of(with(&m, wrong, |_| {})).contains("format 'something/9'"));

    let mut none = meta();
    none.remove("forcing.format");
    assert!(err_of(with(&m, none, |_| {})).contains("not a forcing checkpoint"));

    let good = checkpoint::to_bytes(&m).unwrap();
    for cut in [0, 7, 100, good.len() / 2, good.len() - 1] {
        let e = err_of(good[..cut].to_vec());
        assert!(e.contains("not a valid safetensors file"), "cut {cut}: {e}");
    }
}

/// `relative_to` (a cloud taken relative to a pose) survives a round trip,
/// is left out of configs without it, and must name a position modality.
#[test]
fn relative_to_round_trips_and_is_checked() {
    use forcing::config::Config;
    let mut rng = Rng::new(fresh_seed("checkpoint-relative"));
    let mut cfg = random_config(&mut rng, Prediction::VPrediction);
    // A pose (x y z first) and a cloud of two points beside it.
    cfg.modalities.truncate(1);
    cfg.modalities[0].dim = 3 + rng.below(5) as usize;
    let mut cloud = cfg.modalities[0].clone();
    (cloud.name, cloud.dim) = ("cloud".into(), 6);
    cfg.modalities.push(cloud);
    let mut m = random_model(cfg, rng.next_u64());
    assert!(!m.config.to_json().contains("relative_to"));
    let (pose, cloud) = (0, 1);
    m.config.modalities[cloud].relative_to = Some(m.config.modalities[pose].name.clone());
    let back = checkpoint::from_bytes(&checkpoint::to_bytes(&m).unwrap(), "ck").unwrap();
    assert_eq!(back.config, m.config);
    let json = m.config.to_json();
    let named = |name: &str| {
        json.replace(
            &format!("\"relative_to\":\"{}\"", m.config.modalities[pose].name),
            &format!("\"relative_to\":\"{name}\""),
        )
    };
    let e = Config::from_json(&named("nowhere"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("'nowhere', which is not a modality"), "{e}");
    let self_name = m.config.modalities[cloud].name.clone();
    let e = Config::from_json(&named(&self_name))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a position"), "{e}");
    // So does `relative_axes = "xy"`, only with `relative_to`.
    m.config.modalities[cloud].relative_axes = forcing::config::RelativeAxes::Xy;
    let back = checkpoint::from_bytes(&checkpoint::to_bytes(&m).unwrap(), "ck").unwrap();
    assert_eq!(back.config, m.config);
    let xy = m.config.to_json();
    assert!(xy.contains("\"relative_axes\":\"xy\""), "{xy}");
    let alone = xy.replace(
        &format!("\"relative_to\":\"{}\",", m.config.modalities[pose].name),
        "",
    );
    let e = Config::from_json(&alone).unwrap_err().to_string();
    assert!(e.contains("has relative_axes but no relative_to"), "{e}");
    m.config.modalities[cloud].relative_axes = Default::default();
    // A crop box rides along the same way and must be a box.
    assert!(!json.contains("bounds"));
    m.config.modalities[cloud].bounds = Some([[-1.0, -2.0, 0.005], [1.0, 2.0, 0.5]]);
    let back = checkpoint::from_bytes(&checkpoint::to_bytes(&m).unwrap(), "ck").unwrap();
    assert_eq!(back.config, m.config);
    let json = m.config.to_json();
    assert!(
        json.contains("\"bounds\":[[-1.0,-2.0,0.005],[1.0,2.0,0.5]]"),
        "{json}"
    );
    let flipped = json.replace(
        "[[-1.0,-2.0,0.005],[1.0,2.0,0.5]]",
        "[[1.0,-2.0,0.005],[-1.0,2.0,0.5]]",
    );
    let e = Config::from_json(&flipped).unwrap_err().to_string();
    assert!(e.contains("not a box"), "{e}");
}

/// A camera modality's `image` layout survives a round trip, is left out of
/// configs without one, and must account for the modality's dim.
#[test]
fn image_layout_round_trips_and_is_checked() {
    use forcing::config::{Config, ImageShape};
    let mut rng = Rng::new(fresh_seed("checkpoint-image"));
    let mut cfg = random_config(&mut rng, Prediction::Epsilon);
    let (w, h) = (1 + rng.below(6) as usize, 1 + rng.below(6) as usize);
    cfg.modalities[0].dim = 3 * w * h;
    let mut m = random_model(cfg, rng.next_u64());
    assert!(!m.config.to_json().contains("\"image\""));
    let shape = ImageShape {
        width: w,
        height: h,
        channels: 3,
        depth: false,
    };
    m.config.modalities[0].image = Some(shape);
    let back = checkpoint::from_bytes(&checkpoint::to_bytes(&m).unwrap(), "ck").unwrap();
    assert_eq!(back.config, m.config);
    let json = m.config.to_json();
    let with = |from: &str, to: &str| {
        assert!(json.contains(from), "{json}");
        Config::from_json(&json.replace(from, to))
            .unwrap_err()
            .to_string()
    };
    let e = with(&format!("\"width\":{w}"), &format!("\"width\":{}", w + 1));
    assert!(e.contains("but an image of"), "{e}");
    let e = with("\"depth\":false", "\"depth\":true");
    assert!(e.contains("(depth)"), "{e}");
    let e = with("\"channels\":3", "\"channels\":3,\"stride\":1");
    assert!(e.contains("stride"), "{e}");
}

/// Sizes no machine could allocate are refused before anything is built.
#[test]
fn oversized_configs_are_refused_by_their_size() {
    let base: serde_json::Value = serde_json::from_str(
        r#"{"modalities":[{"name":"a","dim":3,"role":"observation"}],"d_model":16,"n_layers":1,
            "n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":6}"#,
    )
    .unwrap();
    forcing::config::Config::from_json(&base.to_string()).unwrap();
    for (key, value, needle) in [
        ("levels", 1usize << 20, "levels (K = 1048576) exceeds 65536"),
        ("d_model", 1 << 20, "parameters, more than"),
        ("n_layers", 1 << 24, "parameters, more than"),
        ("max_len", 1 << 40, "parameters, more than"),
    ] {
        let mut v = base.clone();
        v[key] = serde_json::json!(value);
        if key == "d_model" {
            v["n_heads"] = serde_json::json!(1);
        }
        let e = forcing::config::Config::from_json(&v.to_string())
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle), "{key}: {e}");
    }
}
