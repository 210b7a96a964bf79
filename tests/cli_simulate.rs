//! `forcing simulate --drop-sense` end to end on a tiny generated dataset: a
//! dropped sense is a discard at every step (its recorded values no longer
//! matter), for fused and plain models, and a bad name is refused with one
//! line before the dataset is read.

mod common;

use common::{forcing, ok};

use std::path::{Path, PathBuf};

fn fails(args: &[&str], needle: &str) {
    let (code, _, err) = forcing(args);
    assert_ne!(code, 0, "{args:?} succeeded");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "{args:?}: not one line: {err}"
    );
    assert!(err.contains(needle), "{args:?}: '{err}' lacks '{needle}'");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

struct Setup {
    dir: PathBuf,
    tok: PathBuf,
    senses: PathBuf,
    /// The same episodes with the `wrench` and `commanded` topics swapped.
    swapped: PathBuf,
    fused: PathBuf,
    plain: PathBuf,
}

fn setup() -> Setup {
    let dir = std::env::temp_dir().join(format!("forcing-clisim-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    ok(&[
        "task",
        "generate",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--output",
        s(&dir),
    ]);
    let senses = dir.join("dataset_senses.toml");
    let text = std::fs::read_to_string(&senses).unwrap();
    let (a, b) = (
        "topic = \"/controller/commanded_wrench\"",
        "topic = \"/ft_sensor/wrench\"",
    );
    assert!(text.contains(a) && text.contains(b));
    let swapped = dir.join("swapped.toml");
    std::fs::write(&swapped, text.replace(a, "@").replace(b, a).replace('@', b)).unwrap();
    let tok = dir.join("tok.safetensors");
    let tcfg = dir.join("tok.json");
    std::fs::write(
        &tcfg,
        r#"{"encoder_mlp":[16,16],"encoder_head":[8],"z":6,"decoder":[16,16]}"#,
    )
    .unwrap();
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
    let backbone =
        r#""d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":10"#;
    let mut out = Vec::new();
    for (name, extra) in [
        (
            "fused",
            r#","fusion":{"senses":["wrench","proprio","gripper","commanded"],"anchor":"pc_partial","hidden":8,"latent":4,"dim":4}"#,
        ),
        ("plain", ""),
    ] {
        let cfg = dir.join(format!("{name}.json"));
        std::fs::write(&cfg, format!("{{{backbone}{extra}}}")).unwrap();
        let ck = dir.join(format!("{name}.safetensors"));
        ok(&[
            "train",
            "--dataset",
            s(&senses),
            "--config",
            s(&cfg),
            "--tokenizer",
            s(&tok),
            "--output",
            s(&ck),
            "--steps",
            "2",
            "--batch",
            "2",
            "--window",
            "8",
        ]);
        out.push(ck);
    }
    let plain = out.pop().unwrap();
    let fused = out.pop().unwrap();
    Setup {
        dir,
        tok,
        senses,
        swapped,
        fused,
        plain,
    }
}

fn simulate(st: &Setup, ck: &Path, dataset: &Path, drop: Option<&str>) -> serde_json::Value {
    let mut a = vec![
        "simulate",
        "--checkpoint",
        s(ck),
        "--tokenizer",
        s(&st.tok),
        "--dataset",
        s(dataset),
        "--windows",
        "2",
        "--future",
        "3",
        "--steps",
        "3",
        "--device",
        "cpu",
        "--json",
    ];
    if let Some(d) = drop {
        a.extend(["--drop-sense", d]);
    }
    serde_json::from_str(&ok(&a)).unwrap()
}

#[test]
fn drop_sense_discards_it_at_every_step_and_refuses_bad_names() {
    let st = setup();
    for ck in [&st.fused, &st.plain] {
        // With all senses the recorded wrenches reach the prediction:
        // swapping the two topics changes it.
        let all = simulate(&st, ck, &st.senses, None);
        assert_eq!(all["dropped"], serde_json::json!([]));
        assert_ne!(
            all["future"],
            simulate(&st, ck, &st.swapped, None)["future"],
            "{}: the wrenches do not reach the prediction",
            ck.display()
        );
        // One of them dropped, the other still tells the two apart.
        let one = simulate(&st, ck, &st.senses, Some("commanded"));
        assert_eq!(one["dropped"], serde_json::json!(["commanded"]));
        assert_ne!(one["future"], all["future"]);
        assert_ne!(
            one["future"],
            simulate(&st, ck, &st.swapped, Some("commanded"))["future"]
        );
        // Both dropped, they do not: the entries are discards (noise at
        // level K) at every step, history included.
        let dropped = simulate(&st, ck, &st.senses, Some("commanded,wrench"));
        assert_eq!(
            dropped["dropped"],
            serde_json::json!(["commanded", "wrench"])
        );
        assert_eq!(
            dropped["future"],
            simulate(&st, ck, &st.swapped, Some("wrench,commanded"))["future"],
            "{}",
            ck.display()
        );
        let steps = dropped["future"].as_array().unwrap();
        assert_eq!(steps.len(), 3);
        assert!(steps.iter().all(|r| r["chamfer"].as_f64().unwrap() >= 0.0
            && r["latent_mse"].as_f64().unwrap().is_finite()));
        // Several at once, comma-separated, and every sense.
        let v = simulate(
            &st,
            ck,
            &st.senses,
            Some("wrench,proprio,gripper,commanded"),
        );
        assert_eq!(
            v["dropped"],
            serde_json::json!(["wrench", "proprio", "gripper", "commanded"])
        );
    }
    let base = |ck: &Path, drop: &str| -> Vec<String> {
        [
            "simulate",
            "--checkpoint",
            s(ck),
            "--tokenizer",
            s(&st.tok),
            "--dataset",
            s(&st.senses),
            "--drop-sense",
            drop,
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    let run_fails = |ck: &Path, drop: &str, needle: &str| {
        let a = base(ck, drop);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        fails(&a, needle);
    };
    for ck in [&st.fused, &st.plain] {
        run_fails(
            ck,
            "bogus",
            "--drop-sense: unknown modality 'bogus' (the model has pc_partial, pc_full, wrench",
        );
        run_fails(ck, "", "--drop-sense: unknown modality ''");
        run_fails(
            ck,
            "action",
            "--drop-sense: 'action' is not a sense of this model",
        );
        run_fails(
            ck,
            "pc_full",
            "--drop-sense: 'pc_full' is not a sense of this model",
        );
        run_fails(
            ck,
            "wrench,gripper,wrench",
            "--drop-sense: 'wrench' is given twice",
        );
    }
    run_fails(
        &st.fused,
        "pc_partial",
        "--drop-sense: 'pc_partial' is not a sense of this model (its senses: wrench, proprio, gripper, commanded)",
    );
    // A plain model's senses are its observations; a point cloud one is
    // refused once the dataset shows it is a point cloud.
    let a = base(&st.plain, "pc_partial");
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let (code, _, err) = forcing(&a);
    assert_ne!(code, 0);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(
        err.trim_end().lines().last().unwrap(),
        "error: --drop-sense: 'pc_partial' is a point cloud, not a sense"
    );
    std::fs::remove_dir_all(&st.dir).unwrap();
}
