//! The `forcing` binary end to end: the SPEC §7 file contracts, and bad input
//! of every kind giving one line and a non-zero exit, never a panic.

mod common;

use common::*;
use forcing::tensors::{self, Out, TensorFile};
use std::path::Path;
use std::process::Command;

fn tmp(tag: &str) -> common::Scratch {
    common::Scratch::new(&format!("cli-{tag}"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Expects failure with a single stderr line containing `needle`.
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

#[test]
fn golden_eval_sample_and_anomaly_through_the_cli() {
    let d = tmp("golden");
    let ck = golden("denoiser.safetensors");
    let out = d.join("eval.safetensors");
    let (code, _, err) = forcing(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--input",
        s(&golden("eval_input.safetensors")),
        "--output",
        s(&out),
        "--device",
        "cpu",
    ]);
    assert_eq!(code, 0, "{err}");
    let mut got = TensorFile::read(&out).unwrap();
    let mut want = read("eval_output.safetensors");
    for name in ["output", "eps"] {
        let e = rel_err(&f32s(&mut got, name).1, &f32s(&mut want, name).1);
        assert!(e < 1e-5, "{name}: {e}");
    }

    let out = d.join("sample.safetensors");
    let (code, _, err) = forcing(&[
        "sample",
        "--checkpoint",
        s(&ck),
        "--input",
        s(&golden("sample_input.safetensors")),
        "--output",
        s(&out),
        "--steps",
        "20",
        "--clip",
        "3",
    ]);
    assert_eq!(code, 0, "{err}");
    let e = rel_err(
        &f32s(&mut TensorFile::read(&out).unwrap(), "x").1,
        &f32s(&mut read("sample_output_20steps.safetensors"), "clip_3").1,
    );
    assert!(e < 1e-4, "sample: {e}");

    let anomaly = |out: &Path, mode: &str| {
        ok(&[
            "anomaly",
            "--checkpoint",
            s(&ck),
            "--input",
            s(&golden("anomaly_input.safetensors")),
            "--output",
            s(out),
            "--levels",
            "50,150,300",
            "--mode",
            mode,
            "--device",
            "cpu",
        ])
    };
    let out = d.join("anomaly.safetensors");
    anomaly(&out, "global");
    let mut got = TensorFile::read(&out).unwrap();
    let e = rel_err(
        &f32s(&mut got, "score").1,
        &f32s(
            &mut read("anomaly_output_levels_50_150_300.safetensors"),
            "global",
        )
        .1,
    );
    assert!(e < 1e-5, "anomaly: {e}");
    let (shape, am) = got.take_i32("argmax", &[None, None]).unwrap();
    assert_eq!(shape, vec![2, 2]);
    assert!(am.iter().all(|&v| v >= 0));

    // The isolated sweep (no golden: an addition to the SPEC) is the
    // library's, whose reference test is tests/anomaly.rs.
    let iso = d.join("isolated.safetensors");
    anomaly(&iso, "isolated");
    let mut input = read("anomaly_input.safetensors");
    let (shape, x) = f32s(&mut input, "x");
    let (_, noise) = f32s(&mut input, "noise");
    let mut cpu = forcing::cpu::CpuDenoiser::new(forcing::checkpoint::load(&ck).unwrap());
    let opts = forcing::anomaly::AnomalyOptions {
        levels: vec![50, 150, 300],
        scoring: forcing::anomaly::Scoring::Isolated,
        samples: 1,
        seed: 0,
    };
    let want =
        forcing::anomaly::anomaly(&mut cpu, &x, shape[0], shape[1], Some(&noise), &opts).unwrap();
    let got = f32s(&mut TensorFile::read(&iso).unwrap(), "score").1;
    assert_eq!(got, want.score);
}

fn len(p: &std::path::Path) -> u64 {
    std::fs::metadata(p).unwrap().len()
}

#[test]
fn init_inspect_schedule_and_mode_sampling() {
    let d = tmp("init");
    let cfg = d.join("cfg.json");
    std::fs::write(&cfg, r#"{"modalities":[{"name":"wrench","dim":6,"role":"observation"},{"name":"action","dim":3,"role":"action"}],
        "d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":6,"levels":100,"prediction":"v_prediction"}"#).unwrap();
    let ck = d.join("m.safetensors");
    let (code, _, err) = forcing(&[
        "init",
        "--config",
        s(&cfg),
        "--output",
        s(&ck),
        "--seed",
        "4",
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, out, _) = forcing(&["inspect", s(&ck)]);
    assert_eq!(code, 0);
    assert!(
        out.contains("blocks.0.attn.qkv.weight")
            && out.contains("v_prediction")
            && out.contains("wrench"),
        "{out}"
    );

    // convert: f16 weights in about half the bytes, a bad dtype refused
    // in one line with nothing written.
    let half = d.join("half.safetensors");
    let (code, _, err) = forcing(&[
        "convert",
        "--input",
        s(&ck),
        "--output",
        s(&half),
        "--dtype",
        "f16",
    ]);
    assert_eq!(code, 0, "{err}");
    let (full_len, half_len) = (len(&ck), len(&half));
    assert!(half_len < full_len * 6 / 10, "{half_len} of {full_len}");
    assert_eq!(forcing(&["inspect", s(&half)]).0, 0);
    // Every format forcing ships: the FDP model and the tokenizer.
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let (code, out, err) = forcing(&["inspect", s(&assets.join("fdp.safetensors"))]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("fdp/1") && out.contains("base hides pc_partial"),
        "{out}"
    );
    let (code, out, err) = forcing(&["inspect", s(&assets.join("tokenizer.safetensors"))]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("pointnet-ae/1") && out.contains("z 32"),
        "{out}"
    );
    let bad = d.join("bad.safetensors");
    let (code, _, err) = forcing(&[
        "convert",
        "--input",
        s(&ck),
        "--output",
        s(&bad),
        "--dtype",
        "f8",
    ]);
    assert_ne!(code, 0);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("f8") && !bad.exists(), "{err}");

    let (code, out, _) = forcing(&["schedule", "--levels", "100", "--steps", "4"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["abar"].as_array().unwrap().len(), 101);
    assert_eq!(v["levels"], serde_json::json!([100, 75, 50, 25, 0]));

    // inverse-dynamics over T = 5: wrench given, actions sampled.
    let x: Vec<f32> = (0..2 * 5 * 9).map(|i| (i as f32 * 0.37).sin()).collect();
    let inp = d.join("in.safetensors");
    tensors::write(&inp, &[("x".into(), vec![2, 5, 9], Out::F32(&x))], None).unwrap();
    let out = d.join("out.safetensors");
    let (code, _, err) = forcing(&[
        "sample",
        "--checkpoint",
        s(&ck),
        "--input",
        s(&inp),
        "--output",
        s(&out),
        "--steps",
        "10",
        "--mode",
        "inverse-dynamics",
        "--history",
        "5",
        "--future",
        "0",
        "--seed",
        "3",
    ]);
    assert_eq!(code, 0, "{err}");
    let (_, y) = f32s(&mut TensorFile::read(&out).unwrap(), "x");
    for bt in 0..10 {
        assert_eq!(
            &y[bt * 9..bt * 9 + 6],
            &x[bt * 9..bt * 9 + 6],
            "conditions unchanged"
        );
        assert_ne!(
            &y[bt * 9 + 6..bt * 9 + 9],
            &x[bt * 9 + 6..bt * 9 + 9],
            "actions sampled"
        );
    }
    fails(
        &[
            "sample",
            "--checkpoint",
            s(&ck),
            "--input",
            s(&inp),
            "--output",
            s(&out),
            "--steps",
            "10",
            "--mode",
            "policy",
            "--history",
            "2",
            "--future",
            "2",
        ],
        "must equal the input's T = 5",
    );
    fails(
        &[
            "sample",
            "--checkpoint",
            s(&ck),
            "--input",
            s(&inp),
            "--output",
            s(&out),
            "--steps",
            "10",
            "--mode",
            "policy",
            "--missing",
            "torque",
        ],
        "unknown modality 'torque'",
    );
    fails(
        &[
            "sample",
            "--checkpoint",
            s(&ck),
            "--input",
            s(&inp),
            "--output",
            s(&out),
            "--steps",
            "10",
            "--mode",
            "flying",
        ],
        "unknown mode 'flying'",
    );
}

#[test]
fn bad_input_gives_one_line_and_a_nonzero_exit() {
    let d = tmp("bad");
    let ck = golden("denoiser.safetensors");
    let ck = s(&ck);
    let out = d.join("o.safetensors");
    let o = s(&out);
    let write = |name: &str, t: &[(String, Vec<usize>, Out<'_>)]| {
        let p = d.join(name);
        tensors::write(&p, t, None).unwrap();
        p
    };
    let x = vec![0.0f32; 2 * 6 * 19];
    let lv = vec![0i32; 2 * 6 * 4];
    let lv_f = vec![0.0f32; 2 * 6 * 4];
    let big = vec![1001i32; 2 * 6 * 4];
    let codes = vec![7i32; 2 * 6 * 4];
    let wrong_d = vec![0.0f32; 2 * 6 * 18];
    let long = vec![0.0f32; 13 * 19];
    let mut nan = x.clone();
    nan[5] = f32::INFINITY;

    let good = write(
        "good.st",
        &[
            ("x".into(), vec![2, 6, 19], Out::F32(&x)),
            ("levels".into(), vec![2, 6, 4], Out::I32(&lv)),
        ],
    );
    let p = write(
        "dtype.st",
        &[
            ("x".into(), vec![2, 6, 19], Out::F32(&x)),
            ("levels".into(), vec![2, 6, 4], Out::F32(&lv_f)),
        ],
    );
    fails(
        &["eval", "--checkpoint", ck, "--input", s(&p), "--output", o],
        "'levels' has dtype F32, expected I32",
    );
    let p = write(
        "range.st",
        &[
            ("x".into(), vec![2, 6, 19], Out::F32(&x)),
            ("levels".into(), vec![2, 6, 4], Out::I32(&big)),
        ],
    );
    fails(
        &["eval", "--checkpoint", ck, "--input", s(&p), "--output", o],
        "outside 0..=1000",
    );
    let p = write(
        "dim.st",
        &[
            ("x".into(), vec![2, 6, 18], Out::F32(&wrong_d)),
            ("levels".into(), vec![2, 6, 4], Out::I32(&lv)),
        ],
    );
    fails(
        &["eval", "--checkpoint", ck, "--input", s(&p), "--output", o],
        "'x' has shape [2, 6, 18], expected [_, _, 19]",
    );
    let p = write("long.st", &[("x".into(), vec![1, 13, 19], Out::F32(&long))]);
    fails(
        &[
            "anomaly",
            "--checkpoint",
            ck,
            "--input",
            s(&p),
            "--output",
            o,
        ],
        "max_len = 12",
    );
    let p = write(
        "nan.st",
        &[
            ("x".into(), vec![2, 6, 19], Out::F32(&nan)),
            ("levels".into(), vec![2, 6, 4], Out::I32(&lv)),
        ],
    );
    fails(
        &["eval", "--checkpoint", ck, "--input", s(&p), "--output", o],
        "non-finite",
    );
    let p = write(
        "codes.st",
        &[
            ("x".into(), vec![2, 6, 19], Out::F32(&x)),
            ("block".into(), vec![2, 6, 4], Out::I32(&codes)),
        ],
    );
    fails(
        &[
            "sample",
            "--checkpoint",
            ck,
            "--input",
            s(&p),
            "--output",
            o,
            "--steps",
            "5",
        ],
        "code 7",
    );
    let p = write("noblock.st", &[("x".into(), vec![2, 6, 19], Out::F32(&x))]);
    fails(
        &[
            "sample",
            "--checkpoint",
            ck,
            "--input",
            s(&p),
            "--output",
            o,
            "--steps",
            "5",
        ],
        "missing tensor 'block'",
    );
    let p = write(
        "extra.st",
        &[
            ("x".into(), vec![2, 6, 19], Out::F32(&x)),
            ("levels".into(), vec![2, 6, 4], Out::I32(&lv)),
            ("lvls".into(), vec![2, 6, 4], Out::I32(&lv)),
        ],
    );
    fails(
        &["eval", "--checkpoint", ck, "--input", s(&p), "--output", o],
        "unexpected tensor 'lvls'",
    );

    fails(
        &[
            "eval",
            "--checkpoint",
            ck,
            "--input",
            s(&d.join("absent.st")),
            "--output",
            o,
        ],
        "absent.st",
    );
    fails(
        &[
            "eval",
            "--checkpoint",
            s(&d.join("absent-ck.st")),
            "--input",
            s(&good),
            "--output",
            o,
        ],
        "absent-ck.st",
    );
    // A config key forcing does not know is refused by name, nothing written.
    let typo = d.join("typo.json");
    std::fs::write(&typo, r#"{"modalities":[{"name":"wrench","dim":6,"role":"observation"}],
        "d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":6,"predicton":"sample"}"#).unwrap();
    fails(
        &[
            "init",
            "--config",
            s(&typo),
            "--output",
            s(&d.join("typo.st")),
        ],
        "unknown key 'predicton'",
    );
    assert!(!d.join("typo.st").exists());
    std::fs::write(d.join("junk.st"), b"not a safetensors file at all").unwrap();
    fails(
        &["inspect", s(&d.join("junk.st"))],
        "not a valid safetensors file",
    );
    fails(
        &[
            "eval",
            "--checkpoint",
            ck,
            "--input",
            s(&good),
            "--output",
            o,
            "--device",
            "tpu",
        ],
        "unknown device 'tpu'",
    );
    fails(
        &[
            "sample",
            "--checkpoint",
            ck,
            "--input",
            s(&good),
            "--output",
            o,
            "--steps",
            "5",
            "--clip",
            "-2",
        ],
        "--clip",
    );
    fails(
        &[
            "sample",
            "--checkpoint",
            ck,
            "--input",
            s(&good),
            "--output",
            o,
            "--steps",
            "0",
        ],
        "steps",
    );
    fails(
        &[
            "anomaly",
            "--checkpoint",
            ck,
            "--input",
            s(&good),
            "--output",
            o,
            "--levels",
            "50,x",
        ],
        "--levels",
    );
    fails(
        &[
            "anomaly",
            "--checkpoint",
            ck,
            "--input",
            s(&good),
            "--output",
            o,
            "--levels",
            "1",
        ],
        "outside 2..=1000",
    );
    fails(
        &[
            "anomaly",
            "--checkpoint",
            ck,
            "--input",
            s(&good),
            "--output",
            o,
            "--mode",
            "local",
        ],
        "unknown anomaly mode",
    );
    fails(
        &["schedule", "--levels", "1000", "--steps", "2000"],
        "steps must be between",
    );
    fails(&["eval", "--checkpoint", ck, "--bogus"], "--bogus");
    fails(&["frobnicate"], "frobnicate");
    fails(
        &["init", "--config", s(&d.join("nope.json")), "--output", o],
        "nope.json",
    );
    std::fs::write(d.join("bad.json"), r#"{"modalities":[],"d_model":8,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":4,"max_len":4}"#).unwrap();
    fails(
        &["init", "--config", s(&d.join("bad.json")), "--output", o],
        "no modalities",
    );
    assert!(!out.exists(), "a failed command wrote its output");
}

#[test]
fn demo_runs_on_the_shipped_assets_and_writes_its_report() {
    let d = tmp("demo");
    let report = d.join("report");
    let (code, out, err) = forcing(&[
        "demo",
        "--episodes",
        "1",
        "--windows",
        "4",
        "--report",
        s(&report),
        "--device",
        "cpu",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("Closed loop")
            && out.contains("Anomaly localisation")
            && out.contains("World-action"),
        "{out}"
    );
    // The heatmap decodes, wide enough for its labels and colour bar (the
    // size and pixels of each part: tests/plot.rs).
    let png = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(report.join("anomaly_heatmap.png")).unwrap(),
    ))
    .read_info()
    .unwrap();
    assert!(png.info().width >= 600 && png.info().height >= 250);
    assert!(std::fs::read(report.join("demo.mcap"))
        .unwrap()
        .starts_with(b"\x89MCAP0\r\n"));
    assert!(std::fs::read_to_string(report.join("summary.md"))
        .unwrap()
        .contains("success rate"));
    // The shipped folder has a monitor (d_model 256) beside the policy; a
    // folder without one scores with the policy's model.
    assert!(
        out.contains("monitor (anomaly scores, world-action) d_model 256"),
        "{out}"
    );
    let bare = d.join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    for f in ["denoiser.safetensors", "tokenizer.safetensors"] {
        std::fs::copy(assets.join(f), bare.join(f)).unwrap();
    }
    let (code, out, err) = forcing(&[
        "demo",
        "--assets",
        s(&bare),
        "--episodes",
        "1",
        "--windows",
        "2",
        "--report",
        s(&d.join("bare-report")),
        "--device",
        "cpu",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("no monitor.safetensors"), "{out}");
    fails(&["demo", "--assets", s(&d.join("nowhere"))], "nowhere");
}

/// The arguments of `task eval` on the shipped models for one episode
/// (seed 1, CPU), then `extra`.
fn shipped_eval_args(extra: &[&str]) -> Vec<String> {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let mut args: Vec<String> = ["task", "eval", "--checkpoint"].map(String::from).to_vec();
    args.push(s(&assets.join("denoiser.safetensors")).to_string());
    args.push("--tokenizer".into());
    args.push(s(&assets.join("tokenizer.safetensors")).to_string());
    args.extend(["--episodes", "1", "--seed", "1", "--device", "cpu"].map(String::from));
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

fn strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

/// The runtime flags of `task eval`: each bad value is refused in one line,
/// before any episode runs.
#[test]
fn task_eval_refuses_bad_runtime_flags() {
    for (flag, value, needle) in [
        (
            "--obs-clip",
            "abc",
            "neither a positive number of stds nor 'off'",
        ),
        (
            "--obs-clip",
            "0",
            "neither a positive number of stds nor 'off'",
        ),
        ("--noisy", "wrench", "'wrench' is not NAME=LEVEL"),
        ("--noisy", "wrench=x", "'x' is not a level"),
        ("--noisy", "force=3", "unknown modality 'force'"),
        ("--noisy", "wrench=5000", "outside 0..=1000"),
        ("--max-steps", "0", "max_steps must be positive"),
        ("--eta", "inf", "eta must be a finite number"),
        ("--min-sigma", "nan", "min_sigma must be a finite number"),
    ] {
        fails(&strs(&shipped_eval_args(&[flag, value])), needle);
    }
}

/// `task dppo` on the shipped policy: one short iteration writes a tuned
/// checkpoint that loads and differs from the input; bad settings are
/// refused in one line.
#[test]
fn task_dppo_tunes_the_shipped_policy() {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let d = tmp("dppo");
    let out = d.join("tuned.safetensors");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = ["task", "dppo", "--checkpoint"].map(String::from).to_vec();
        a.push(s(&assets.join("denoiser.safetensors")).to_string());
        a.push("--tokenizer".into());
        a.push(s(&assets.join("tokenizer.safetensors")).to_string());
        a.push("--output".into());
        a.push(s(&out).to_string());
        a.extend(extra.iter().map(|v| v.to_string()));
        a
    };
    // Long enough that two rollouts of a scene almost surely end apart (an
    // insertion takes some 40 to 60 steps): equal returns would leave
    // nothing to learn from.
    let short = [
        "--iterations",
        "1",
        "--scenes",
        "2",
        "--group",
        "2",
        "--max-steps",
        "120",
        "--steps",
        "5",
    ];
    let (code, _, err) = forcing(&strs(&args(&short)));
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("iteration 1: "), "{err}");
    let base = forcing::checkpoint::load(&assets.join("denoiser.safetensors")).unwrap();
    let tuned = forcing::checkpoint::load(&out).unwrap();
    assert_eq!(tuned.config.modalities, base.config.modalities);
    let tuned_with = tuned.config.sampling().unwrap().unwrap();
    assert_eq!((tuned_with.eta, tuned_with.min_sigma), (1.0, 0.05));
    assert!(tuned.params != base.params, "one update changed nothing");
    for (extra, needle) in [
        (&["--group", "1"][..], "--group must be at least 2"),
        (&["--eta", "0", "--min-sigma", "0"][..], "σ = 0"),
        (&["--clip", "1.5"][..], "the PPO clip must be in (0, 1)"),
        (
            &["--iterations", "0"][..],
            "--iterations must be at least 1",
        ),
    ] {
        fails(&strs(&args(extra)), needle);
    }
}

/// `task eval --max-steps`: an episode the shipped policy inserts within the
/// default 200 steps fails when cut to 10, fewer than the approach alone
/// takes (the peg starts 12–18 cm above the table).
#[test]
fn task_eval_max_steps_cuts_episodes() {
    let rate = |extra: &[&str]| {
        let args = shipped_eval_args(&[&["--json"], extra].concat());
        let (code, out, err) = forcing(&strs(&args));
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        v["success_rate"].as_f64().unwrap()
    };
    assert_eq!(rate(&[]), 1.0);
    assert_eq!(rate(&["--max-steps", "10"]), 0.0);
}

/// Output into a pipe whose reader has gone (`forcing schedule | head -1`)
/// ends the process quietly, never with a panic.
#[test]
fn a_closed_stdout_pipe_is_no_panic() {
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args(["schedule", "--levels", "1000", "--steps", "200"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}

/// A message quotes what it was given (an unknown key as written, a path):
/// a newline there comes out escaped, keeping the error on one line.
#[test]
fn control_characters_in_quoted_input_stay_on_one_line() {
    let d = tmp("control");
    let cfg = d.join("config.json");
    std::fs::write(
        &cfg,
        r#"{"d_model": 32, "n_layers": 1, "n_heads": 2, "mlp_ratio": 2, "level_embed_dim": 8,
            "max_len": 8, "levels": 100, "bad\nkey": 1,
            "modalities": [{"name": "a", "dim": 2, "role": "observation"},
                           {"name": "b", "dim": 1, "role": "action"}]}"#,
    )
    .unwrap();
    let out = d.join("o.safetensors");
    fails(
        &["init", "--config", s(&cfg), "--output", s(&out)],
        r"unknown key 'bad\nkey'",
    );
    let toml = d.join("dataset.toml");
    std::fs::write(
        &toml,
        "rate_hz = 10.0\nepisodes = [\"e.mcap\"]\n\"tab\\there\" = 1\n",
    )
    .unwrap();
    fails(&["data", "inspect", "--dataset", s(&toml)], r"tab\there");
    let missing = d.join("no\nsuch.json");
    fails(
        &["init", "--config", s(&missing), "--output", s(&out)],
        r"no\nsuch.json",
    );
    assert!(!out.exists());
}
