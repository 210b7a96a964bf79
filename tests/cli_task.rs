//! The task commands end to end on a tiny generated dataset: generate,
//! train a base blind to the point cloud plus an FDP residual, then run both
//! closed loop and the anomaly benchmark from the CLI.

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
    std::fs::remove_dir_all(&d).unwrap();
}
