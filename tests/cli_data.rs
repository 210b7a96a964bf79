//! The dataset-driven commands end to end on the committed MCAP fixtures:
//! `data inspect`, `train` (with a bit-for-bit `--resume`), `tokenizer`,
//! and `sample`/`anomaly` with `--dataset` and `--output-mcap`.

mod common;

use common::*;
use forcing::tensors::{self, Out, TensorFile};
use std::path::{Path, PathBuf};

fn tmp(tag: &str) -> common::Scratch {
    common::Scratch::new(&format!("clidata-{tag}"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The flags of a 4-step training run on `dataset` (windows of 3, batch 4).
fn tiny_run<'a>(dataset: &'a str, seed: &'a str) -> [&'a str; 10] {
    [
        "--dataset",
        dataset,
        "--steps",
        "4",
        "--batch",
        "4",
        "--window",
        "3",
        "--seed",
        seed,
    ]
}

fn fixture() -> String {
    format!("{}/tests/fixtures/fixture.toml", env!("CARGO_MANIFEST_DIR"))
}

/// `train` of the tiny config on the fixture with `extra` flags, into `d/name`.
fn tiny_train(
    d: &Path,
    seed: &str,
    name: &str,
    extra: &[&str],
) -> ((i32, String, String), PathBuf) {
    let cfg = d.join("cfg.json");
    std::fs::write(&cfg, CFG).unwrap();
    let (fx, out) = (fixture(), d.join(name));
    let mut a = vec!["train", "--config", s(&cfg)];
    a.extend(tiny_run(&fx, seed));
    a.extend(["--output", s(&out)]);
    a.extend(extra);
    (forcing(&a), out)
}

/// A refused command: a non-zero exit, one line naming `needle`, and
/// nothing written at `output`.
fn refused((code, _, err): (i32, String, String), output: &Path, needle: &str) {
    assert_ne!(code, 0);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains(needle), "{err}");
    assert!(!output.exists(), "{} was written", output.display());
}

const CFG: &str =
    r#"{"d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":4}"#;

#[test]
fn inspect_prints_the_issue_keys() {
    let v: serde_json::Value =
        serde_json::from_str(&ok(&["data", "inspect", "--dataset", &fixture()])).unwrap();
    assert_eq!(v["episodes"], 3);
    assert!(v["steps"].as_u64().unwrap() > 0);
    for m in v["modalities"].as_array().unwrap() {
        for k in ["name", "topic", "type", "dim", "messages", "gaps"] {
            assert!(m.get(k).is_some(), "{k} missing in {m}");
        }
    }
    let st: serde_json::Value =
        serde_json::from_str(&ok(&["data", "stats", "--dataset", &fixture()])).unwrap();
    assert_eq!(st["modalities"][0]["mean"].as_array().unwrap().len(), 6);
}

#[test]
fn train_resume_is_bit_for_bit_and_the_checkpoint_samples() {
    let d = tmp("train");
    let cfg = d.join("cfg.json");
    std::fs::write(&cfg, CFG).unwrap();
    let (one, two) = (d.join("one.safetensors"), d.join("two.safetensors"));
    let base = [
        "train",
        "--dataset",
        &fixture(),
        "--config",
        s(&cfg),
        "--steps",
        "12",
        "--batch",
        "4",
        "--window",
        "3",
        "--save-every",
        "5",
        "--seed",
        "7",
    ];
    let with = |out: &Path, extra: &[&str]| {
        let mut a: Vec<&str> = base.to_vec();
        a.extend(["--output", s(out)]);
        a.extend(extra);
        ok(&a);
    };
    with(&one, &[]);
    with(&two, &["--stop-after", "6"]);
    assert!(std::fs::read(&one).unwrap() != std::fs::read(&two).unwrap());
    with(&two, &["--resume"]);
    assert!(
        std::fs::read(&one).unwrap() == std::fs::read(&two).unwrap(),
        "resumed checkpoint differs"
    );
    // `inspect` reads the training state as well as the checkpoint.
    let out = ok(&["inspect", s(&d.join("two.state.safetensors"))]);
    assert!(
        out.contains("train-state/1") && out.contains("step 12 of 12") && out.contains("params"),
        "{out}"
    );
    let csv = std::fs::read_to_string(d.join("two.loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 13, "{csv}");
    assert_eq!(
        csv,
        std::fs::read_to_string(d.join("one.loss.csv")).unwrap()
    );
    // The loss curve decodes at its documented size (its pixels: tests/plot.rs).
    let png = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(d.join("one.loss.png")).unwrap(),
    ))
    .read_info()
    .unwrap();
    let info = png.info();
    assert_eq!((info.width, info.height), forcing::plot::LOSS_SIZE);

    // The trained checkpoint runs on the dataset's own windows.
    let out = d.join("s.safetensors");
    let mcap = d.join("s.mcap");
    ok(&[
        "sample",
        "--checkpoint",
        s(&one),
        "--dataset",
        &fixture(),
        "--mode",
        "inverse-dynamics",
        "--history",
        "3",
        "--future",
        "0",
        "--steps",
        "5",
        "--output",
        s(&out),
        "--output-mcap",
        s(&mcap),
    ]);
    let mut f = TensorFile::read(&out).unwrap();
    let (shape, x) = f32s(&mut f, "x");
    assert_eq!(shape[1..], [3, 32]);
    assert!(x.iter().all(|v| v.is_finite()));
    assert!(std::fs::read(&mcap).unwrap().starts_with(b"\x89MCAP0\r\n"));
    let out = d.join("a.safetensors");
    ok(&[
        "anomaly",
        "--checkpoint",
        s(&one),
        "--dataset",
        &fixture(),
        "--window",
        "3",
        "--levels",
        "20,100",
        "--output",
        s(&out),
        "--output-mcap",
        s(&mcap),
    ]);
    let (shape, _) = f32s(&mut TensorFile::read(&out).unwrap(), "score");
    assert_eq!(shape[1..], [3, 6]);

    // A model for other modalities is refused with the mismatch named.
    let (code, _, err) = forcing(&[
        "anomaly",
        "--checkpoint",
        s(&golden("denoiser.safetensors")),
        "--dataset",
        &fixture(),
        "--window",
        "3",
        "--output",
        s(&out),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("modalities") || err.contains("does not match"),
        "{err}"
    );
}

/// `train --obs-clip`: a bound no normalised feature reaches trains the
/// very checkpoint `off` does, a tight one trains another, and a bad bound
/// is refused in one line before anything is written.
#[test]
fn train_clips_observations_as_the_runtime_does() {
    let d = tmp("clip");
    let train = |name: &str, clip: &str| tiny_train(&d, "3", name, &["--obs-clip", clip]);
    let read = |p: &Path| std::fs::read(p).unwrap();
    let ((code, _, err), off) = train("off.safetensors", "off");
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), wide) = train("wide.safetensors", "1e6");
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), tight) = train("tight.safetensors", "0.2");
    assert_eq!(code, 0, "{err}");
    assert!(
        read(&off) == read(&wide),
        "an unreached bound changed training"
    );
    assert!(read(&off) != read(&tight), "a tight bound changed nothing");
    let (out, never) = train("never.safetensors", "0");
    refused(out, &never, "neither a positive number of stds nor 'off'");
}

/// `--cloud-shift` (train and tokenizer train): 0 is the default run, a
/// shift trains another model, and a negative one is refused in one line.
#[test]
fn cloud_shift_changes_training_and_bad_values_are_refused() {
    let d = tmp("shift");
    let train = |name: &str, shift: Option<&str>| {
        let flag = shift.map(|m| format!("--cloud-shift={m}"));
        let extra: Vec<&str> = flag.iter().map(String::as_str).collect();
        tiny_train(&d, "5", name, &extra)
    };
    let read = |p: &Path| std::fs::read(p).unwrap();
    let ((code, _, err), plain) = train("plain.safetensors", None);
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), zero) = train("zero.safetensors", Some("0"));
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), moved) = train("moved.safetensors", Some("0.5"));
    assert_eq!(code, 0, "{err}");
    assert!(
        read(&plain) == read(&zero),
        "--cloud-shift 0 changed training"
    );
    assert!(read(&plain) != read(&moved), "a shift changed nothing");
    let (out, never) = train("never.safetensors", Some("-1"));
    refused(out, &never, "--cloud-shift must be a non-negative distance");
    let tok = d.join("tok.safetensors");
    let out = forcing(&[
        "tokenizer",
        "train",
        "--dataset",
        &fixture(),
        "--output",
        s(&tok),
        "--steps",
        "2",
        "--cloud-shift",
        "nan",
    ]);
    refused(out, &tok, "--cloud-shift must be a non-negative distance");
}

/// A tiny point cloud tokenizer config with a latent of `z` values, at `path`.
fn tiny_tokenizer_config(path: &Path, z: usize) {
    let json = format!(r#"{{"encoder_mlp":[16,16],"encoder_head":[8],"z":{z},"decoder":[16,16]}}"#);
    std::fs::write(path, json).unwrap();
}

/// `tokenizer train --supervise`: a vector modality supervises the latent
/// (another tokenizer than the plain run's), and a name that is missing, a
/// point cloud, or wider than the latent is refused in one line.
#[test]
fn tokenizer_supervision_trains_and_bad_names_are_refused() {
    let d = tmp("supervise");
    let tcfg = d.join("tok.json");
    tiny_tokenizer_config(&tcfg, 8);
    let data = fixture();
    let train = |output: &Path, extra: &[&str]| {
        let mut args = vec![
            "tokenizer",
            "train",
            "--dataset",
            &data,
            "--config",
            s(&tcfg),
            "--output",
            s(output),
            "--steps",
            "3",
            "--batch",
            "2",
        ];
        args.extend_from_slice(extra);
        forcing(&args)
    };
    let (plain, sup) = (d.join("plain.safetensors"), d.join("sup.safetensors"));
    let (code, _, err) = train(&plain, &[]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = train(&sup, &["--supervise", "pose", "--supervise-weight", "2"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        std::fs::read(&plain).unwrap() != std::fs::read(&sup).unwrap(),
        "supervision changed nothing"
    );
    let never = d.join("never.safetensors");
    // The dataset is read first (a progress line per episode), then the
    // error is the one line after.
    let refused = |(code, _, err): (i32, String, String), output: &Path, needle: &str| {
        assert_ne!(code, 0);
        let last = err.trim().lines().last().unwrap_or_default();
        assert!(
            last.starts_with("error: ") && last.contains(needle),
            "{err}"
        );
        assert!(
            err.lines()
                .filter(|l| !l.starts_with("forcing: reading"))
                .count()
                == 1,
            "{err}"
        );
        assert!(!output.exists());
    };
    refused(
        train(&never, &["--supervise", "nope"]),
        &never,
        "no modality named 'nope'",
    );
    refused(
        train(&never, &["--supervise", "cloud"]),
        &never,
        "'cloud' is a point cloud or camera modality",
    );
    tiny_tokenizer_config(&tcfg, 4);
    refused(
        train(&never, &["--supervise", "pose"]),
        &never,
        "'pose' has 7 values, more than the latent's 4",
    );
}

#[test]
fn tokenizer_trains_encodes_decodes_and_feeds_training() {
    let d = tmp("tok");
    let tcfg = d.join("tok.json");
    tiny_tokenizer_config(&tcfg, 5);
    let tok = d.join("tok.safetensors");
    let never = d.join("never.safetensors");
    let train = |output: &Path, lr_end: &str| {
        forcing(&[
            "tokenizer",
            "train",
            "--dataset",
            &fixture(),
            "--config",
            s(&tcfg),
            "--output",
            s(output),
            "--steps",
            "5",
            "--batch",
            "2",
            "--lr-end",
            lr_end,
        ])
    };
    let (code, _, err) = train(&tok, "1e-4");
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = train(&never, "0");
    assert_ne!(code, 0);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("final learning rate must be positive"),
        "{err}"
    );
    assert!(!never.exists());
    let pts: Vec<f32> = (0..2 * 4 * 3).map(|i| (i as f32 * 0.3).sin()).collect();
    let inp = d.join("pts.safetensors");
    tensors::write(
        &inp,
        &[("points".into(), vec![2, 4, 3], Out::F32(&pts))],
        None,
    )
    .unwrap();
    let z = d.join("z.safetensors");
    ok(&[
        "tokenizer",
        "encode",
        "--tokenizer",
        s(&tok),
        "--input",
        s(&inp),
        "--output",
        s(&z),
    ]);
    let (shape, _) = TensorFile::read(&z)
        .unwrap()
        .take_f32("z", &[None, None])
        .unwrap();
    assert_eq!(shape, vec![2, 5]);
    let back = d.join("back.safetensors");
    ok(&[
        "tokenizer",
        "decode",
        "--tokenizer",
        s(&tok),
        "--input",
        s(&z),
        "--output",
        s(&back),
        "--points",
        "7",
    ]);
    let (shape, _) = TensorFile::read(&back)
        .unwrap()
        .take_f32("points", &[None, None, None])
        .unwrap();
    assert_eq!(shape, vec![2, 7, 3]);

    let cfg = d.join("cfg.json");
    std::fs::write(&cfg, CFG).unwrap();
    let ck = d.join("m.safetensors");
    ok(&[
        "train",
        "--dataset",
        &fixture(),
        "--config",
        s(&cfg),
        "--tokenizer",
        s(&tok),
        "--output",
        s(&ck),
        "--steps",
        "3",
        "--batch",
        "2",
        "--window",
        "2",
    ]);
    let info = ok(&["inspect", s(&ck)]);
    let cloud = info
        .lines()
        .find(|l| l.trim_start().starts_with("cloud"))
        .unwrap();
    assert!(cloud.contains(" 5 "), "cloud latent of 5: {cloud}");

    // `--train-encoder`: the encoder trains with the policy, the decoder
    // stays, and the trained tokenizer is written beside the checkpoint.
    let e2e = d.join("e2e.safetensors");
    let fx = fixture();
    let end_to_end = |extra: &[&str]| {
        let mut a = vec![
            "train",
            "--dataset",
            &fx,
            "--config",
            s(&cfg),
            "--output",
            s(&e2e),
            "--steps",
            "3",
            "--batch",
            "2",
            "--window",
            "2",
            "--mode-rate",
            "1",
            "--modes",
            "policy",
            "--train-encoder",
        ];
        a.extend(extra);
        forcing(&a)
    };
    refused(
        end_to_end(&[]),
        &e2e,
        "--train-encoder needs a point cloud tokenizer",
    );
    refused(
        end_to_end(&["--tokenizer", s(&tok), "--resume"]),
        &e2e,
        "cannot be resumed",
    );
    let (code, _, err) = end_to_end(&["--tokenizer", s(&tok)]);
    assert_eq!(code, 0, "{err}");
    let load = |p: &Path| {
        forcing::tokenizer::Encoders::load(&[p])
            .unwrap()
            .cloud
            .unwrap()
    };
    let (before, after) = (load(&tok), load(&d.join("e2e.tokenizer.safetensors")));
    for slot in &before.layout.tensors {
        let same = before.tensor(&slot.name) == after.tensor(&slot.name);
        if slot.name.starts_with("encoder.") {
            assert!(!same, "{} did not train", slot.name);
        } else {
            assert!(same, "{} changed", slot.name);
        }
    }
    assert_eq!(before.affine, after.affine);
    ok(&["inspect", s(&e2e)]);
}

#[test]
fn fdp_trains_over_a_hidden_base_and_samples_like_any_model() {
    let d = tmp("fdp");
    let cfg = d.join("cfg.json");
    std::fs::write(&cfg, CFG).unwrap();
    let base = d.join("base.safetensors");
    let fx = fixture();
    let common = tiny_run(&fx, "2");
    let mut a = vec![
        "train",
        "--config",
        s(&cfg),
        "--output",
        s(&base),
        "--hide",
        "cloud",
    ];
    a.extend(common);
    ok(&a);
    let fdp = d.join("fdp.safetensors");
    let mut a = vec![
        "train-residual",
        "--base",
        s(&base),
        "--hide",
        "cloud",
        "--residual-d-model",
        "8",
        "--residual-heads",
        "2",
        "--output",
        s(&fdp),
    ];
    a.extend(common);
    ok(&a);
    assert!(ok(&["inspect", s(&base)]).contains("denoiser/1"));
    let out = d.join("s.safetensors");
    let fx = fixture();
    let sample = |extra: &[&str]| {
        let mut a = vec![
            "sample",
            "--checkpoint",
            s(&fdp),
            "--dataset",
            &fx,
            "--mode",
            "policy",
            "--history",
            "2",
            "--future",
            "1",
            "--steps",
            "4",
            "--output",
            s(&out),
        ];
        a.extend(extra);
        ok(&a);
        f32s(&mut TensorFile::read(&out).unwrap(), "x").1
    };
    let plain = sample(&[]);
    assert!(plain.iter().all(|v| v.is_finite()));
    let composed = sample(&["--compose", s(&base), "--lambda", "0.1"]);
    let guided = sample(&["--guide", "cloud", "--guidance-w", "1.5"]);
    assert_ne!(plain, composed);
    assert_ne!(plain, guided);
    let (code, _, err) = forcing(&[
        "train-residual",
        "--base",
        s(&base),
        "--output",
        s(&fdp),
        "--dataset",
        &fixture(),
        "--steps",
        "2",
        "--window",
        "3",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("--hide"), "{err}");
}

#[test]
fn inspect_of_a_damaged_recording_is_one_line_and_exits_non_zero() {
    let d = tmp("damaged");
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let bytes = std::fs::read(src.join("ros2_le.mcap")).unwrap();
    // The first chunk's uncompressed size (body bytes 16..24) set to the
    // value that made mcap 0.26 abort.
    let mut pos = 8;
    let chunk = loop {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            break pos;
        }
        pos += 9 + len;
    };
    let mut bad = bytes.clone();
    bad[chunk + 9 + 16..chunk + 9 + 24].copy_from_slice(&7547423460310316493u64.to_le_bytes());
    for (name, b) in [("ros2_a.mcap", &bytes), ("ros2_b.mcap", &bad)] {
        std::fs::write(d.join(name), b).unwrap();
    }
    let toml = std::fs::read_to_string(src.join("fixture.toml")).unwrap();
    std::fs::write(d.join("dataset.toml"), toml).unwrap();
    let (code, out, err) = forcing(&["data", "inspect", "--dataset", s(&d.join("dataset.toml"))]);
    assert_ne!(code, 0);
    assert!(out.is_empty(), "{out}");
    // The progress lines, then one error line.
    let last: Vec<&str> = err
        .lines()
        .filter(|l| !l.contains("reading episode"))
        .collect();
    assert_eq!(last.len(), 1, "{err}");
    assert!(
        last[0].contains("ros2_b.mcap")
            && last[0].contains(&format!(
                "damaged MCAP record at byte {chunk} (opcode 0x06 Chunk)"
            )),
        "{err}"
    );
}

/// `train --epochs E` runs ceil(E · windows / batch) steps, the same run
/// as `--steps` of that count, and a bad or doubled length is refused in one line.
#[test]
fn epochs_set_the_steps_from_the_windows() {
    let d = tmp("epochs");
    let windows = forcing::data::Dataset::load(Path::new(&fixture()))
        .unwrap()
        .windows(3, 1)
        .unwrap()
        .batch;
    assert!(windows >= 1, "{windows} windows");
    // 2.1 passes at batch 2: a fraction of a step left over, so rounding
    // down or to the nearest would train fewer steps.
    let steps = (2.1 * windows as f64 / 2.0).ceil() as usize;
    assert!(steps as f64 > 2.1 * windows as f64 / 2.0, "{steps}");
    let steps_flag = steps.to_string();
    let run = |name: &str, length: &[&str]| {
        let cfg = d.join("cfg.json");
        std::fs::write(&cfg, CFG).unwrap();
        let out = d.join(name);
        let mut a = vec!["train", "--config", s(&cfg), "--dataset"];
        let fx = fixture();
        a.extend([fx.as_str(), "--batch", "2", "--window", "3", "--seed", "3"]);
        a.extend(length);
        a.extend(["--output", s(&out)]);
        (forcing(&a), out)
    };
    let ((code, _, err), by_epochs) = run("epochs.safetensors", &["--epochs", "2.1"]);
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), by_steps) = run("steps.safetensors", &["--steps", &steps_flag]);
    assert_eq!(code, 0, "{err}");
    let csv = std::fs::read_to_string(d.join("epochs.loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), steps + 1, "{csv}");
    assert!(std::fs::read(&by_epochs).unwrap() == std::fs::read(&by_steps).unwrap());
    // The checkpoint records the dataset's rate, which times the runtime's plans.
    let model = forcing::checkpoint::load(&by_epochs).unwrap();
    assert_eq!(model.config.rate_hz().unwrap(), Some(10.0));
    for bad in ["0", "-2", "nan", "many"] {
        let flag = format!("--epochs={bad}");
        let (out, never) = run("never.safetensors", &[&flag]);
        refused(out, &never, "--epochs must be a number of passes");
    }
    let cfg = d.join("cfg.json");
    let never = d.join("never.safetensors");
    let fx = fixture();
    let out = forcing(&[
        "train",
        "--config",
        s(&cfg),
        "--dataset",
        &fx,
        "--epochs",
        "1",
        "--steps",
        "3",
        "--output",
        s(&never),
    ]);
    refused(out, &never, "cannot be used with '--steps");
}

/// `train --recipe policy` is the run of its flags: the shipped denoiser's
/// size, `--mode-rate 1` and 44 passes unless a length is given. The flags
/// it sets are refused beside it, in one line.
#[test]
fn the_policy_recipe_is_its_flags() {
    let d = tmp("recipe");
    let fx = fixture();
    let small = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo/denoiser.json");
    let run = |name: &str, flags: &[&str]| {
        let out = d.join(name);
        let mut a = vec!["train", "--dataset", fx.as_str(), "--batch", "2"];
        a.extend(["--window", "3", "--seed", "5"]);
        a.extend(flags);
        a.extend(["--output", s(&out)]);
        (forcing(&a), out)
    };
    let ((code, _, err), by_recipe) = run(
        "recipe.safetensors",
        &["--recipe", "policy", "--steps", "3"],
    );
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), by_flags) = run(
        "flags.safetensors",
        &["--config", small, "--mode-rate", "1", "--steps", "3"],
    );
    assert_eq!(code, 0, "{err}");
    let ((code, _, err), mdf) = run("mdf.safetensors", &["--config", small, "--steps", "3"]);
    assert_eq!(code, 0, "{err}");
    let bytes = |p: &Path| std::fs::read(p).unwrap();
    assert!(bytes(&by_recipe) == bytes(&by_flags));
    // The mode windows are what the recipe changes: MDF's levels train another model.
    assert!(bytes(&by_recipe) != bytes(&mdf));
    let windows = forcing::data::Dataset::load(Path::new(&fx))
        .unwrap()
        .windows(3, 1)
        .unwrap()
        .batch;
    let steps = (44.0 * windows as f64 / 2.0).ceil() as u64;
    let ((code, _, err), _) = run(
        "long.safetensors",
        &["--recipe", "policy", "--stop-after", "1"],
    );
    assert_eq!(code, 0, "{err}");
    let line = format!("for {steps} steps, batch 2: 44.0 passes over {windows} windows");
    assert!(err.contains(&line), "{line} not in {err}");
    let never = d.join("never.safetensors");
    for (flags, needle) in [
        (
            &["--recipe", "policy", "--mode-rate", "0.5"][..],
            "cannot be used with",
        ),
        (
            &["--recipe", "policy", "--modes", "policy"][..],
            "cannot be used with",
        ),
        (
            &["--recipe", "mdf"][..],
            "invalid value 'mdf' for '--recipe",
        ),
        (&[][..], "needs --config CFG.json (or --recipe policy)"),
    ] {
        let mut a = vec!["train", "--dataset", fx.as_str(), "--output", s(&never)];
        a.extend(flags);
        refused(forcing(&a), &never, needle);
    }
}
