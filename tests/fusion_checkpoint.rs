//! Fused models in files and at run time: the `fusion.*` tensors round-trip
//! through a `denoiser/1` checkpoint and are required on load, bad fusion
//! blocks are refused with one line, the sampler refuses a sense as target,
//! and sampling and anomaly scoring run unchanged on a fused model.

mod fusion_ref;

use forcing::anomaly::{anomaly, AnomalyOptions, Scoring};
use forcing::backend::Forward;
use forcing::checkpoint;
use forcing::config::Config;
use forcing::cpu::CpuDenoiser;
use forcing::level::{Block, Blocks};
use forcing::rng::Rng;
use forcing::sampler::{sample, SampleOptions};
use forcing::tensors;
use fusion_ref::{config, model, randn, SENSES};
use serde_json::json;

#[test]
fn fusion_tensors_round_trip_and_are_required() {
    let m = model(config(&SENSES, json!({"fuse": "mean"})), 1);
    let names: Vec<&str> = m.layout.tensors.iter().map(|s| s.name.as_str()).collect();
    for want in [
        "fusion.expert.wrench.0.weight",
        "fusion.expert.grip.3.bias",
        "fusion.decoder.joints.2.weight",
        "fusion.proj.grip.weight",
        "fusion.anchor.bias",
    ] {
        assert!(names.contains(&want), "no tensor {want}");
    }
    let bytes = checkpoint::to_bytes(&m).unwrap();
    let back = checkpoint::from_bytes(&bytes, "fused.safetensors").unwrap();
    assert_eq!(back.params, m.params);
    assert_eq!(back.config, m.config);
    assert_eq!(back.layout, m.layout);

    // Strict: one fusion tensor missing is refused by name.
    let list: Vec<_> = checkpoint::tensors_of(&m, "")
        .into_iter()
        .filter(|(n, _, _)| n != "fusion.proj.grip.weight")
        .collect();
    let meta = checkpoint::metadata(checkpoint::DENOISER_FORMAT, &m.config);
    let short = tensors::to_bytes(&list, Some(meta)).unwrap();
    let err = checkpoint::from_bytes(&short, "short.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("missing tensor 'fusion.proj.grip.weight'"),
        "{err}"
    );
    assert!(!err.contains('\n'));

    // A fused file read under a config without the block has extra tensors.
    let mut plain = m.config.clone();
    plain.fusion = None;
    let meta = checkpoint::metadata(checkpoint::DENOISER_FORMAT, &plain);
    let list: Vec<_> = checkpoint::tensors_of(&m, "")
        .into_iter()
        .filter(|(n, _, _)| n != "embed.fc1.weight")
        .collect();
    let mut list = list;
    let fc1 = vec![0.0f32; plain.d_model * plain.token_dim()];
    list.push((
        "embed.fc1.weight".into(),
        vec![plain.d_model, plain.token_dim()],
        tensors::Out::F32(&fc1),
    ));
    let err = checkpoint::from_bytes(&tensors::to_bytes(&list, Some(meta)).unwrap(), "x")
        .unwrap_err()
        .to_string();
    assert!(err.contains("unexpected tensor 'fusion."), "{err}");
}

#[test]
fn bad_fusion_blocks_are_refused_with_one_line() {
    let text = |v: serde_json::Value| {
        let mut c = serde_json::to_value(config(&SENSES, json!({}))).unwrap();
        c["fusion"] = v;
        c.to_string()
    };
    let base = json!({"senses": ["wrench"], "anchor": "cloud", "hidden": 4, "latent": 3, "dim": 2});
    let with = |k: &str, v: serde_json::Value| {
        let mut b = base.clone();
        b[k] = v;
        b
    };
    for (v, want) in [
        (with("senses", json!(["nose"])), "'nose' is not a modality"),
        (with("senses", json!([])), "no senses"),
        (with("senses", json!(["wrench", "wrench"])), "appears twice"),
        (with("anchor", json!("wrench")), "cannot also be a sense"),
        (with("dim", json!(0)), "dim must be positive"),
        (with("fuse", json!("median")), "unknown variant"),
        (with("drop", json!(1.0)), "drop must be in [0, 1)"),
        (with("lambda", json!([1.0, -1.0, 0.0])), "lambda[1]"),
        (with("fusee", json!("mean")), "unknown field"),
    ] {
        let err = Config::from_json(&text(v.clone())).unwrap_err().to_string();
        assert!(err.contains(want), "{v}: {err}");
        assert!(!err.contains('\n'), "{err}");
    }
    assert!(Config::from_json(&text(base)).is_ok());
}

#[test]
fn the_sampler_refuses_a_sense_as_target_and_samples_otherwise() {
    let m = model(config(&SENSES, json!({})), 2);
    let c = m.config.clone();
    let (batch, steps, mc) = (1, 4, c.n_modalities());
    let mut rng = Rng::new(3);
    let x = randn(&mut rng, batch * steps * c.feature_dim(), 1.0);
    let mut cpu = CpuDenoiser::new(m);
    // Dynamics-like: the anchor's future is the target; senses given, one missing.
    let mut blocks = Blocks::filled(batch, steps, mc, Block::Condition);
    for t in 2..steps {
        blocks.block[t * mc] = Block::Target;
        blocks.block[t * mc + 4] = Block::Discard;
    }
    let opts = SampleOptions::defaults(c.prediction(), 10);
    let out = sample(&mut cpu, &x, &blocks, None, &opts).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
    assert_ne!(
        out[2 * c.feature_dim()..][..4],
        x[2 * c.feature_dim()..][..4]
    );

    blocks.block[3 * mc + 3] = Block::Target;
    let err = sample(&mut cpu, &x, &blocks, None, &opts)
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        "modality 'joints' is a fused sense: its entries may be condition or discard, never target"
    );

    // Anomaly scoring needs nothing fusion-specific.
    let aopts = AnomalyOptions {
        levels: vec![5, 10],
        scoring: Scoring::Sweep,
        samples: 1,
        seed: 0,
    };
    let scores = anomaly(&mut cpu, &x, batch, steps, None, &aopts).unwrap();
    assert!(scores.score.iter().all(|v| v.is_finite()));
    let mut o = vec![0.0f32; x.len()];
    assert!(cpu
        .forward(&x, &vec![21; batch * steps * mc], batch, steps, &mut o)
        .is_err());
}
