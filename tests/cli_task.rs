//! The task commands end to end on a tiny generated dataset: generate,
//! train a base blind to the point cloud plus an FDP residual, then run both
//! closed loop and the anomaly benchmark from the CLI (the FDP model on the
//! GPU too, when there is one, and the fused simulator; `FORCING_REQUIRE_GPU`
//! as in the GPU tests).

mod gpu_common;

use std::path::Path;
use std::process::Command;

fn ok(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn generate_train_evaluate_and_bench_from_the_cli() {
    let d = std::env::temp_dir().join(format!("forcing-clitask-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    ok(&[
        "task",
        "generate",
        "--episodes",
        "3",
        "--seed",
        "5",
        "--output",
        s(&d),
        "--anomalies",
    ]);
    let ds = d.join("dataset.toml");
    // The senses view of the same episodes (for fusion, SPEC §9).
    let senses: serde_json::Value = serde_json::from_str(&ok(&[
        "data",
        "inspect",
        "--dataset",
        s(&d.join("dataset_senses.toml")),
    ]))
    .unwrap();
    let names: Vec<&str> = senses["modalities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "pc_partial",
            "pc_full",
            "wrench",
            "proprio",
            "gripper",
            "commanded",
            "action",
            "reward"
        ]
    );
    let cfg = d.join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":10}"#,
    )
    .unwrap();
    let base = d.join("base.safetensors");
    let fdp = d.join("fdp.safetensors");
    let common = [
        "--dataset",
        s(&ds),
        "--steps",
        "3",
        "--batch",
        "4",
        "--window",
        "10",
    ];
    let mut a = vec![
        "train",
        "--config",
        s(&cfg),
        "--output",
        s(&base),
        "--hide",
        "pc_partial",
    ];
    a.extend(common);
    ok(&a);
    let mut a = vec![
        "train-residual",
        "--base",
        s(&base),
        "--hide",
        "pc_partial",
        "--residual-d-model",
        "8",
        "--residual-heads",
        "2",
        "--output",
        s(&fdp),
    ];
    a.extend(common);
    ok(&a);
    for ck in [&base, &fdp] {
        let out = ok(&[
            "task",
            "eval",
            "--checkpoint",
            s(ck),
            "--episodes",
            "1",
            "--steps",
            "2",
            "--device",
            "cpu",
            "--json",
        ]);
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["episodes"], 1);
        let r = v["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&r));
        assert!(v["plan_latency_ms"]["p50"].as_f64().unwrap() > 0.0);
    }
    // PoCo in closed loop: the base composed with the FDP model.
    let out = ok(&[
        "task",
        "eval",
        "--checkpoint",
        s(&base),
        "--compose",
        s(&fdp),
        "--lambda",
        "0.5",
        "--episodes",
        "1",
        "--steps",
        "2",
        "--device",
        "cpu",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 1);
    // DAgger: the base drives, the expert labels; the union trains.
    let dag = d.join("dagger");
    ok(&[
        "task",
        "dagger",
        "--checkpoint",
        s(&base),
        "--episodes",
        "2",
        "--max-steps",
        "12",
        "--steps",
        "2",
        "--device",
        "cpu",
        "--demos",
        "../episode_*.mcap",
        "--output",
        s(&dag),
    ]);
    let union: serde_json::Value = serde_json::from_str(&ok(&[
        "data",
        "inspect",
        "--dataset",
        s(&dag.join("dataset.toml")),
    ]))
    .unwrap();
    assert_eq!(union["episodes"], 5, "3 demonstrations + 2 relabelled");
    ok(&[
        "train",
        "--config",
        s(&cfg),
        "--dataset",
        s(&dag.join("dataset.toml")),
        "--output",
        s(&dag.join("m.safetensors")),
        "--steps",
        "2",
        "--batch",
        "4",
        "--mode-rate",
        "0.5",
    ]);
    let out = ok(&[
        "task",
        "anomaly-bench",
        "--checkpoint",
        s(&base),
        "--windows",
        "2",
        "--levels",
        "50",
        "--device",
        "cpu",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!((v["chance"].as_f64().unwrap() - 1.0 / 60.0).abs() < 1e-12);
    assert!(v["sweep"].as_object().is_some_and(|m| !m.is_empty()));
    if gpu_common::gpu("generate_train_evaluate_and_bench_from_the_cli (gpu)").is_some() {
        for cmd in ["eval", "anomaly-bench"] {
            let mut a = vec![
                "task",
                cmd,
                "--checkpoint",
                s(&fdp),
                "--device",
                "gpu",
                "--json",
            ];
            a.extend(match cmd {
                "eval" => ["--episodes", "1", "--steps", "2"],
                _ => ["--windows", "2", "--levels", "50"],
            });
            let v: serde_json::Value = serde_json::from_str(&ok(&a)).unwrap();
            assert!(v.as_object().is_some_and(|m| !m.is_empty()), "{cmd}: {v}");
        }
    }

    // A fused model on the senses view, rolled out as a simulator.
    let tok = d.join("tok.safetensors");
    let tcfg = d.join("tok.json");
    std::fs::write(
        &tcfg,
        r#"{"encoder_mlp":[16,16],"encoder_head":[8],"z":6,"decoder":[16,16]}"#,
    )
    .unwrap();
    let senses = d.join("dataset_senses.toml");
    ok(&[
        "tokenizer",
        "train",
        "--dataset",
        s(&senses),
        "--config",
        s(&tcfg),
        "--output",
        s(&tok),
        "--steps",
        "2",
        "--batch",
        "2",
    ]);
    let fcfg = d.join("fused.json");
    std::fs::write(&fcfg, r#"{"d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":10,
        "fusion":{"senses":["wrench","proprio","gripper","commanded"],"anchor":"pc_partial","hidden":8,"latent":4,"dim":4}}"#).unwrap();
    let fused = d.join("fused.safetensors");
    ok(&[
        "train",
        "--dataset",
        s(&senses),
        "--config",
        s(&fcfg),
        "--tokenizer",
        s(&tok),
        "--output",
        s(&fused),
        "--steps",
        "2",
        "--batch",
        "2",
        "--window",
        "8",
    ]);
    let mcap = d.join("sim.mcap");
    let simulate = |device: &str| -> serde_json::Value {
        let out = ok(&[
            "simulate",
            "--checkpoint",
            s(&fused),
            "--tokenizer",
            s(&tok),
            "--dataset",
            s(&senses),
            "--windows",
            "2",
            "--future",
            "3",
            "--steps",
            "3",
            "--output-mcap",
            s(&mcap),
            "--device",
            device,
            "--json",
        ]);
        serde_json::from_str(&out).unwrap()
    };
    let v = simulate("cpu");
    // The fused model on the GPU predicts the same latents.
    if gpu_common::gpu("generate_train_evaluate_and_bench_from_the_cli (fused, gpu)").is_some() {
        let w = simulate("gpu");
        for (a, b) in v["future"]
            .as_array()
            .unwrap()
            .iter()
            .zip(w["future"].as_array().unwrap())
        {
            let (a, b) = (
                a["latent_mse"].as_f64().unwrap(),
                b["latent_mse"].as_f64().unwrap(),
            );
            assert!(
                (a - b).abs() <= 1e-4 * a.abs().max(1e-3),
                "latent MSE cpu {a} gpu {b}"
            );
        }
    }
    let steps = v["future"].as_array().unwrap();
    assert_eq!(steps.len(), 3);
    assert!(steps
        .iter()
        .all(|r| r["chamfer"].as_f64().unwrap() >= 0.0
            && r["latent_mse"].as_f64().unwrap().is_finite()));
    assert!(std::fs::read(&mcap).unwrap().starts_with(b"\x89MCAP0\r\n"));
    std::fs::remove_dir_all(&d).unwrap();
}

/// The image tokenizer from the command line: trained on a camera modality
/// (with its reconstruction grid), `encode` and `decode` on frame tensors, a
/// policy trained on its latents, and `task eval` encoding the rendered
/// frames through it; without it, the policy cannot place its camera.
#[test]
fn an_image_tokenizer_trains_and_drives_a_camera_policy() {
    let d = std::env::temp_dir().join(format!("forcing-clitask-imgtok-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    ok(&[
        "task",
        "generate",
        "--episodes",
        "2",
        "--seed",
        "11",
        "--rgb",
        "16x12",
        "--output",
        s(&d),
    ]);
    let ds = d.join("dataset_rgb.toml");
    let tcfg = d.join("img.json");
    std::fs::write(&tcfg, r#"{"embed":4,"hidden":16,"z":6}"#).unwrap();
    let img = d.join("img.safetensors");
    let grid = d.join("grid.png");
    let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args([
            "tokenizer",
            "train",
            "--dataset",
            s(&ds),
            "--modality",
            "rgb",
        ])
        .args(["--config", s(&tcfg), "--steps", "30", "--batch", "8"])
        .args(["--output", s(&img), "--grid", s(&grid)])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("frames of 3 × 12 × 16: reconstruction MSE"),
        "{err}"
    );
    assert!(std::fs::read(&grid).unwrap().starts_with(b"\x89PNG"));
    // encode → decode keeps the shapes; the latents are the library's.
    let frames: Vec<f32> = (0..2 * 3 * 12 * 16).map(|i| (i % 7) as f32 / 7.0).collect();
    let fin = d.join("frames.safetensors");
    forcing::tensors::write(
        &fin,
        &[(
            "frames".into(),
            vec![2, 3, 12, 16],
            forcing::tensors::Out::F32(&frames),
        )],
        None,
    )
    .unwrap();
    let (zf, back) = (d.join("z.safetensors"), d.join("back.safetensors"));
    ok(&[
        "tokenizer",
        "encode",
        "--tokenizer",
        s(&img),
        "--input",
        s(&fin),
        "--output",
        s(&zf),
    ]);
    ok(&[
        "tokenizer",
        "decode",
        "--tokenizer",
        s(&img),
        "--input",
        s(&zf),
        "--output",
        s(&back),
    ]);
    let tok = forcing::tokenizer::ImageTokenizer::load(&img).unwrap();
    let mut zt = forcing::tensors::TensorFile::read(&zf).unwrap();
    let (shape, z) = zt.take_f32("z", &[None, None]).unwrap();
    assert_eq!(shape, vec![2, 6]);
    assert_eq!(z, tok.encode(&frames, 2).unwrap());
    let mut bt = forcing::tensors::TensorFile::read(&back).unwrap();
    let (shape, _) = bt.take_f32("frames", &[None, None, None, None]).unwrap();
    assert_eq!(shape, vec![2, 3, 12, 16]);

    let cfg = d.join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":8}"#,
    )
    .unwrap();
    let ck = d.join("policy.safetensors");
    ok(&[
        "train",
        "--config",
        s(&cfg),
        "--dataset",
        s(&ds),
        "--tokenizer",
        s(&img),
        "--output",
        s(&ck),
        "--steps",
        "2",
        "--batch",
        "2",
        "--window",
        "6",
    ]);
    let text = ok(&["inspect", s(&ck)]);
    assert!(
        text.contains("rgb") && !text.contains("image 3 × 12 × 16"),
        "{text}"
    );
    let eval = |extra: &[&str]| {
        let mut a = vec![
            "task",
            "eval",
            "--checkpoint",
            s(&ck),
            "--episodes",
            "1",
            "--steps",
            "2",
            "--max-steps",
            "8",
            "--device",
            "cpu",
            "--json",
            "--rgb-color",
            "1",
        ];
        a.extend(extra);
        Command::new(env!("CARGO_BIN_EXE_forcing"))
            .args(a)
            .output()
            .unwrap()
    };
    let out = eval(&["--tokenizer", s(&img)]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["episodes"], 1);
    let out = eval(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("pass the image tokenizer"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // The model as a frame simulator: predicted future frames decoded and
    // scored, written as Images and drawn.
    let (strip, mcap) = (d.join("strip.png"), d.join("sim.mcap"));
    let v: serde_json::Value = serde_json::from_str(&ok(&[
        "simulate",
        "--checkpoint",
        s(&ck),
        "--tokenizer",
        s(&img),
        "--dataset",
        s(&ds),
        "--modality",
        "rgb",
        "--history",
        "2",
        "--future",
        "3",
        "--windows",
        "2",
        "--steps",
        "2",
        "--device",
        "cpu",
        "--json",
        "--frames-png",
        s(&strip),
        "--output-mcap",
        s(&mcap),
    ]))
    .unwrap();
    let future = v["future"].as_array().unwrap();
    assert_eq!(future.len(), 3, "{v}");
    for f in future {
        let (mse, psnr, ssim) = (
            f["mse"].as_f64().unwrap(),
            f["psnr_db"].as_f64().unwrap(),
            f["ssim"].as_f64().unwrap(),
        );
        assert!(
            mse > 0.0 && psnr.is_finite() && ssim > -1.0 && ssim <= 1.0,
            "{f}"
        );
    }
    assert!(std::fs::read(&strip).unwrap().starts_with(b"\x89PNG"));
    assert!(std::fs::read(&mcap).unwrap().starts_with(b"\x89MCAP0\r\n"));
    // `sample` from the dataset writes the camera's predicted latents as
    // frames the image tokenizer decodes: rgb8 Images of the dataset's size.
    let (sx, smcap) = (d.join("sample.safetensors"), d.join("sample.mcap"));
    ok(&[
        "sample",
        "--checkpoint",
        s(&ck),
        "--tokenizer",
        s(&img),
        "--dataset",
        s(&ds),
        "--mode",
        "world-action",
        "--history",
        "2",
        "--future",
        "3",
        "--steps",
        "2",
        "--device",
        "cpu",
        "--output",
        s(&sx),
        "--output-mcap",
        s(&smcap),
    ]);
    let bytes = std::fs::read(&smcap).unwrap();
    let mut frames = 0;
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        if msg.channel.topic != "/forcing/prediction/rgb" {
            continue;
        }
        let sch = msg.channel.schema.as_ref().unwrap();
        let ty = forcing::data::msgs::MsgType::from_name(&sch.name).unwrap();
        match forcing::data::msgs::Msg::decode(ty, &msg.data).unwrap() {
            forcing::data::msgs::Msg::Image(im) => {
                assert_eq!(
                    (im.width, im.height, im.encoding.as_str()),
                    (16, 12, "rgb8")
                );
                assert_eq!(im.data.len(), 3 * 12 * 16);
            }
            other => panic!("rgb written as {other:?}"),
        }
        frames += 1;
    }
    assert!(frames > 0, "no predicted frames in the MCAP");
    let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args([
            "simulate",
            "--checkpoint",
            s(&ck),
            "--tokenizer",
            s(&img),
            "--dataset",
            s(&ds),
        ])
        .args(["--modality", "pc_partial", "--device", "cpu"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pass its tokenizer (pointnet-ae/1)"), "{err}");
    // The grid is for frames; two image tokenizers are one too many.
    let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args([
            "tokenizer",
            "train",
            "--dataset",
            s(&ds),
            "--output",
            s(&d.join("x")),
        ])
        .args(["--grid", s(&grid), "--steps", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--grid draws camera frames"), "{err}");
    let out = eval(&["--tokenizer", s(&img), "--tokenizer", s(&img)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("a second image tokenizer"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// Cameras from the command line: episodes recorded with `--rgb`, a policy
/// trained on `dataset_rgb.toml` (its config records the frame layout), and
/// `task eval` rendering at that size under each image-only shift.
#[test]
fn a_camera_policy_trains_and_evaluates_under_image_shifts() {
    let d = std::env::temp_dir().join(format!("forcing-clitask-rgb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    ok(&[
        "task",
        "generate",
        "--episodes",
        "2",
        "--seed",
        "9",
        "--rgb",
        "16x12",
        "--output",
        s(&d),
    ]);
    let cfg = d.join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":8}"#,
    )
    .unwrap();
    let ck = d.join("rgb.safetensors");
    ok(&[
        "train",
        "--config",
        s(&cfg),
        "--dataset",
        s(&d.join("dataset_rgb.toml")),
        "--output",
        s(&ck),
        "--steps",
        "2",
        "--batch",
        "2",
        "--window",
        "6",
    ]);
    let text = ok(&["inspect", s(&ck)]);
    assert!(
        text.contains("features 786..1362, image 3 × 12 × 16"),
        "{text}"
    );
    for shift in [
        &["--rgb-color", "1"][..],
        &["--rgb-distractors", "4"],
        &["--rgb-occlusion", "0.5"],
    ] {
        let mut a = vec![
            "task",
            "eval",
            "--checkpoint",
            s(&ck),
            "--episodes",
            "1",
            "--steps",
            "2",
            "--max-steps",
            "8",
            "--device",
            "cpu",
            "--json",
        ];
        a.extend(shift);
        let v: serde_json::Value = serde_json::from_str(&ok(&a)).unwrap();
        assert_eq!(v["episodes"], 1, "{shift:?}");
    }
    // A frame size without its height, or out of the camera's range: one
    // line naming the flag's value, nothing written.
    for (size, want) in [
        ("64", "'64' is not WIDTHxHEIGHT"),
        ("4x4", "4x4 is out of range"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
            .args(["task", "generate", "--episodes", "1", "--rgb", size])
            .args(["--output", s(&d.join("bad"))])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want), "{size}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(!d.join("bad/episode_0000.mcap").exists(), "{size}");
    }
    std::fs::remove_dir_all(&d).unwrap();
}
