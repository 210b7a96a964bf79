//! `fdp/1` files (SPEC §8): exact round trip, `load_any` on both formats,
//! and strict refusal of bad files with one line that names the problem.

mod common;
mod fdp_common;

use common::{random_config, random_model};
use fdp_common::random_fdp;
use forcing::config::{Modality, Prediction, Role};
use forcing::fdp::{format, load_any, AnyModel, Fdp};
use forcing::rng::Rng;
use forcing::tensors::{self, Out};
use std::collections::HashMap;

fn model(seed: u64) -> Fdp {
    let mut rng = Rng::new(seed);
    let mut c = random_config(&mut rng, Prediction::VPrediction);
    c.modalities.push(Modality {
        name: "pc".into(),
        dim: 3,
        role: Role::Observation,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    });
    let mut base = random_model(c, seed);
    for (i, v) in base.stats.mean.iter_mut().enumerate() {
        *v = i as f32 * 0.5;
    }
    random_fdp(base, &mut rng, true)
}

fn tmp() -> common::Scratch {
    common::Scratch::new("fdp-format")
}

#[test]
fn round_trip_is_exact_and_load_any_reads_both_formats() {
    let f = model(3);
    let d = tmp();
    let path = d.join("m.fdp.safetensors");
    format::save(&f, &path).unwrap();
    let g = format::load(&path).unwrap();
    assert_eq!(g.params, f.params);
    assert_eq!(g.base.params, f.base.params);
    assert_eq!(g.base.stats, f.base.stats);
    assert_eq!(g.base.config, f.base.config);
    assert_eq!(g.fdp, f.fdp);
    assert_eq!(g.hidden, f.hidden);
    assert_eq!(format::to_bytes(&g).unwrap(), format::to_bytes(&f).unwrap());
    match load_any(&path).unwrap() {
        AnyModel::Fdp(h) => assert_eq!(h.params, f.params),
        AnyModel::Denoiser(_) => panic!("an fdp/1 file loaded as a denoiser"),
    }
    let dpath = d.join("m.denoiser.safetensors");
    forcing::checkpoint::save(&f.base, &dpath).unwrap();
    let any = load_any(&dpath).unwrap();
    assert_eq!(any.format(), "denoiser/1");
    assert_eq!(any.denoiser().params, f.base.params);
    // A denoiser/1 loader refuses an fdp/1 file by its format.
    let err = forcing::checkpoint::load(&path).unwrap_err().to_string();
    assert!(err.contains("fdp/1"), "{err}");
}

/// The file's tensors as owned (name, shape, values) and its metadata.
/// Owned tensors: name, shape, values.
type Tensors = Vec<(String, Vec<usize>, Vec<f32>)>;

fn parts(f: &Fdp) -> (Tensors, HashMap<String, String>) {
    let bytes = format::to_bytes(f).unwrap();
    let mut file = tensors::TensorFile::parse(&bytes, "x").unwrap();
    let meta = file.metadata.clone();
    let list = std::mem::take(&mut file.tensors)
        .into_iter()
        .map(|(n, t)| {
            let tensors::Data::F32(v) = t.data else {
                panic!("{n} is not f32")
            };
            (n, t.shape, v)
        })
        .collect();
    (list, meta)
}

fn build(
    list: &[(String, Vec<usize>, Vec<f32>)],
    meta: &HashMap<String, String>,
    ints: &[(&str, Vec<i32>)],
) -> Vec<u8> {
    let mut out: Vec<(String, Vec<usize>, Out)> = list
        .iter()
        .map(|(n, s, v)| (n.clone(), s.clone(), Out::F32(v)))
        .collect();
    for (n, v) in ints {
        out.push((n.to_string(), vec![v.len()], Out::I32(v)));
    }
    tensors::to_bytes(&out, Some(meta.clone())).unwrap()
}

#[test]
fn bad_files_are_refused_with_one_line_naming_the_problem() {
    let f = model(4);
    let (list, meta) = parts(&f);
    let without = |name: &str| {
        list.iter()
            .filter(|t| t.0 != name)
            .cloned()
            .collect::<Vec<_>>()
    };
    let with_cfg = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut m = meta.clone();
        let mut v: serde_json::Value = serde_json::from_str(&m["forcing.config"]).unwrap();
        edit(&mut v);
        m.insert("forcing.config".into(), v.to_string());
        m
    };
    let mut reshaped = list.clone();
    let i = reshaped
        .iter()
        .position(|t| t.0 == "residual.zero.0.weight")
        .unwrap();
    let s = reshaped[i].1.clone();
    reshaped[i].1 = vec![s[1], s[0]];
    let mut nan = list.clone();
    let j = nan
        .iter()
        .position(|t| t.0 == "residual.blocks.0.mlp.fc1.bias")
        .unwrap();
    nan[j].2[0] = f32::NAN;
    let mut wrong_format = meta.clone();
    wrong_format.insert("forcing.format".into(), "fdp/9".into());
    let dtype_list = without("residual.zero.0.bias");
    let dlen = f.base.config.d_model;
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            build(&without("residual.zero.0.bias"), &meta, &[]),
            "missing tensor 'residual.zero.0.bias'",
        ),
        (
            build(&without("base.stats.pc.std"), &meta, &[]),
            "missing tensor 'base.stats.pc.std'",
        ),
        (
            build(&list, &meta, &[("residual.extra", vec![1])]),
            "unexpected tensor 'residual.extra'",
        ),
        (
            build(&reshaped, &meta, &[]),
            "'residual.zero.0.weight' has shape",
        ),
        (
            build(&nan, &meta, &[]),
            "'residual.blocks.0.mlp.fc1.bias' has a non-finite value",
        ),
        (
            build(
                &dtype_list,
                &meta,
                &[("residual.zero.0.bias", vec![0; dlen])],
            ),
            "'residual.zero.0.bias' has dtype",
        ),
        (build(&list, &wrong_format, &[]), "format 'fdp/9'"),
        (
            build(
                &list,
                &with_cfg(&|v| v["fdp"]["hidden"] = serde_json::json!(["nope"])),
                &[],
            ),
            "unknown modality 'nope'",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| v["fdp"]["residual"]["n_head"] = serde_json::json!(2)),
                &[],
            ),
            "unknown field `n_head`",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| v["fdp"]["hiden"] = serde_json::json!(["pc"])),
                &[],
            ),
            "unknown field `hiden`",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| v["fdp"]["hidden"] = serde_json::json!([])),
                &[],
            ),
            "no hidden modality",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| {
                    v.as_object_mut().unwrap().remove("fdp");
                }),
                &[],
            ),
            "no 'fdp' key",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| v["fdp"]["residual"]["n_heads"] = serde_json::json!(7)),
                &[],
            ),
            "fdp.residual",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| {
                    v["fdp"]["residual"]
                        .as_object_mut()
                        .unwrap()
                        .remove("mlp_ratio");
                }),
                &[],
            ),
            "mlp_ratio",
        ),
        (
            build(
                &list,
                &with_cfg(&|v| {
                    v["fusion"] = serde_json::json!({"senses": ["pc"], "anchor": "m0",
                        "hidden": 2, "latent": 2, "dim": 2})
                }),
                &[],
            ),
            "a base with a fusion block is not supported",
        ),
    ];
    for (bytes, needle) in cases {
        let err = format::from_bytes(&bytes, "bad.safetensors")
            .expect_err("refused")
            .to_string();
        assert!(
            err.contains(needle) && !err.contains('\n'),
            "expected '{needle}' in: {err}"
        );
        let err = forcing::fdp::format::any_from_bytes(&bytes, "bad.safetensors")
            .expect_err("refused")
            .to_string();
        assert!(
            err.contains(needle),
            "load_any: expected '{needle}' in: {err}"
        );
    }
}
