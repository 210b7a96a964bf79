//! The monitor's calibration and the neighbour-difference baseline against
//! naive f64 references on random inputs, and `forcing monitor train|score|eval` end to end on small
//! generated insertion datasets, with its bad inputs refused in one line.

mod common;

use common::{forcing, ok};

use common::fresh_seed;
use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::monitor::{
    evaluate, magnitude_curve, neighbour_difference, Calibration, Label, LabelFile,
    LabelledEpisode, MonitorScoring, PlacedLabel,
};
use forcing::rng::Rng;
use forcing::tensors::TensorFile;
use std::path::Path;

fn opts() -> AnomalyOptions {
    AnomalyOptions {
        levels: vec![10, 30],
        scoring: Scoring::Sweep,
        samples: 2,
        seed: 3,
    }
}

/// The `q` quantile by the textbook rule (linear between order statistics), in f64.
fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (pos - lo as f64) * (v[hi] - v[lo])
}

#[test]
fn calibration_matches_a_naive_reference_and_meets_its_false_alarm_rate() {
    let mut rng = Rng::new(fresh_seed("monitor calibration"));
    let (b, t, m) = (3 + rng.below(20) as usize, 10, 1 + rng.below(5) as usize);
    // Per modality its own offset and scale, with a heavy upper tail.
    let offsets: Vec<f64> = (0..m).map(|_| 10.0 * rng.uniform()).collect();
    let scales: Vec<f64> = (0..m).map(|_| 0.01 + 5.0 * rng.uniform()).collect();
    let raw: Vec<f32> = (0..b * t * m)
        .map(|i| {
            let n = rng.normal();
            let tail = if rng.uniform() < 0.05 { 20.0 } else { 0.0 };
            (offsets[i % m] + scales[i % m] * (n.abs() + tail)) as f32
        })
        .collect();
    let names: Vec<String> = (0..m).map(|i| format!("m{i}")).collect();
    let fa = [0.01, 0.05, 0.2][rng.below(3) as usize];
    let cal = Calibration::fit(&raw, None, &names, &opts(), t, fa, 2).unwrap();
    assert_eq!(cal.held_out_windows, b);
    for (mm, c) in cal.modalities.iter().enumerate() {
        let v: Vec<f64> = raw.iter().skip(mm).step_by(m).map(|&x| x as f64).collect();
        let med = quantile(v.clone(), 0.5);
        let mad = 1.4826 * quantile(v.iter().map(|x| (x - med).abs()).collect(), 0.5);
        assert!(
            ((c.center as f64) - med).abs() <= 1e-5 * med.abs().max(1.0),
            "{c:?} vs {med}"
        );
        assert!(
            ((c.scale as f64) - mad).abs() <= 1e-4 * mad,
            "{c:?} vs {mad}"
        );
        let z: Vec<f64> = v.iter().map(|x| (x - med) / mad).collect();
        let thr = quantile(z.clone(), 1.0 - fa);
        assert!(
            ((c.threshold as f64) - thr).abs() <= 1e-3 * thr.abs().max(1.0),
            "{c:?} vs {thr}"
        );
        // On the entries it was set on, the alarm rate is at most the one asked for.
        let above = z.iter().filter(|&&x| x > c.threshold as f64).count();
        assert!(
            above as f64 <= fa * z.len() as f64 + 1.0,
            "{above} of {}",
            z.len()
        );
    }
    // apply and alarms, entry by entry.
    let calibrated = cal.apply(&raw);
    let alarms = cal.alarms(&calibrated);
    for (i, (&r, (&s, &a))) in raw.iter().zip(calibrated.iter().zip(&alarms)).enumerate() {
        let c = &cal.modalities[i % m];
        assert!((s - (r - c.center) / c.scale).abs() <= 1e-5 * s.abs().max(1.0));
        assert_eq!(a == 1, s > c.threshold);
    }
    cal.validate(1000).unwrap();

    // Attributed: the isolated scores calibrated alike; the step from the
    // sweep, the modality from the isolated scores at that step.
    let iso: Vec<f32> = (0..raw.len())
        .map(|i| (offsets[i % m] + rng.normal().abs()) as f32)
        .collect();
    let att = Calibration::fit(&raw, Some(&iso), &names, &opts(), t, fa, 2).unwrap();
    assert_eq!(att.scoring, MonitorScoring::Attributed);
    assert_eq!(att.modalities, cal.modalities);
    let alone = Calibration::fit(&iso, None, &names, &opts(), t, fa, 2).unwrap();
    assert_eq!(att.attribution.as_ref(), Some(&alone.modalities));
    att.validate(1000).unwrap();
    let iso_cal = att.apply_isolated(&iso).unwrap();
    assert_eq!(iso_cal, alone.apply(&iso));
    let got = att.localise(&calibrated, Some(&iso_cal), t);
    for (w, &(gt, gm)) in got.iter().enumerate() {
        let entries = &calibrated[w * t * m..(w + 1) * t * m];
        let best = (0..t * m)
            .max_by(|&i, &j| entries[i].total_cmp(&entries[j]).then(j.cmp(&i)))
            .unwrap();
        let row = &iso_cal[(w * t + best / m) * m..][..m];
        let mm = (0..m)
            .max_by(|&i, &j| row[i].total_cmp(&row[j]).then(j.cmp(&i)))
            .unwrap();
        assert_eq!((gt, gm), (best / m, mm), "window {w}");
    }
    assert_eq!(
        cal.localise(&calibrated, None, t),
        forcing::anomaly::localise(&calibrated, t, m)
    );
}

/// The baseline against a direct f64 computation (the nearer neighbour's
/// distance, half the one neighbour's at the edges, median by the textbook
/// rule), on
/// modalities whose scales differ by six orders of magnitude, with one
/// spike per window that it must find (windows enough that the medians are
/// of clean entries).
#[test]
fn neighbour_difference_matches_a_naive_reference_and_finds_spikes() {
    let mut rng = Rng::new(fresh_seed("neighbour difference"));
    let (batch, steps) = (8 + rng.below(8) as usize, 6 + rng.below(8) as usize);
    let dims: Vec<usize> = (0..2 + rng.below(4))
        .map(|_| 1 + rng.below(8) as usize)
        .collect();
    let scales: Vec<f64> = dims
        .iter()
        .map(|_| 10f64.powf(rng.uniform() * 6.0 - 3.0))
        .collect();
    let mut spans = Vec::new();
    for &d in &dims {
        let start = spans.last().map_or(0, |s: &std::ops::Range<usize>| s.end);
        spans.push(start..start + d);
    }
    let (d, m_count) = (spans.last().unwrap().end, dims.len());
    let mut x = vec![0.0f32; batch * steps * d];
    for (i, v) in x.iter_mut().enumerate() {
        let m = spans.iter().position(|s| s.contains(&(i % d))).unwrap();
        *v = (rng.normal() * scales[m]) as f32;
    }
    let mut spikes = Vec::new();
    for b in 0..batch {
        let (t, m) = (
            rng.below(steps as u64) as usize,
            rng.below(m_count as u64) as usize,
        );
        for i in spans[m].clone() {
            x[(b * steps + t) * d + i] += (24.0 * scales[m]) as f32;
        }
        spikes.push((t, m));
    }
    let got = neighbour_difference(&x, batch, steps, &spans);
    // The reference.
    let at = |b: usize, t: usize, i: usize| x[(b * steps + t) * d + i] as f64;
    let dist = |b: usize, t: usize, n: usize, s: &std::ops::Range<usize>| {
        let sq: f64 = s.clone().map(|i| (at(b, t, i) - at(b, n, i)).powi(2)).sum();
        (sq / s.len() as f64).sqrt()
    };
    let mut raw = vec![0.0f64; batch * steps * m_count];
    for b in 0..batch {
        for t in 0..steps {
            for (m, s) in spans.iter().enumerate() {
                raw[(b * steps + t) * m_count + m] = if t == 0 {
                    dist(b, 0, 1, s) / 2.0
                } else if t + 1 == steps {
                    dist(b, t, t - 1, s) / 2.0
                } else {
                    dist(b, t, t - 1, s).min(dist(b, t, t + 1, s))
                };
            }
        }
    }
    for m in 0..m_count {
        let median = quantile(raw.iter().skip(m).step_by(m_count).copied().collect(), 0.5);
        for (i, &r) in raw.iter().enumerate().filter(|(i, _)| i % m_count == m) {
            let want = r / median;
            assert!(
                (got[i] as f64 - want).abs() <= 1e-4 * want.abs().max(1.0),
                "entry {i}: {} against {want}",
                got[i]
            );
        }
    }
    let labels: Vec<PlacedLabel> = spikes
        .iter()
        .enumerate()
        .map(|(window, &(t, m))| PlacedLabel {
            window,
            t,
            m,
            kind: "spike".into(),
            magnitude: None,
        })
        .collect();
    let r = evaluate(
        &forcing::anomaly::localise(&got, steps, m_count),
        None,
        steps,
        m_count,
        &labels,
    );
    assert_eq!(r["spike"].time_mod, batch, "every spike is localised");
}

#[test]
fn evaluate_counts_hits_and_detections() {
    // Two windows of 3 steps × 2 modalities; the argmax of window 0 is
    // (1, 0), of window 1 is (2, 1).
    let s = vec![
        0.0, 0.0, 5.0, 1.0, 0.0, 0.0, //
        0.0, 0.0, 0.0, 1.0, 2.0, 7.0,
    ];
    let alarms: Vec<u8> = s.iter().map(|&v| (v > 4.0) as u8).collect();
    let label = |window, t, m, kind: &str| PlacedLabel {
        window,
        t,
        m,
        kind: kind.into(),
        magnitude: None,
    };
    let r = evaluate(
        &forcing::anomaly::localise(&s, 3, 2),
        Some(&alarms),
        3,
        2,
        &[
            label(0, 1, 0, "push"),
            label(1, 2, 0, "push"),
            label(1, 1, 1, "cloud"),
        ],
    );
    assert_eq!(
        (
            r["push"].anomalies,
            r["push"].time,
            r["push"].time_mod,
            r["push"].detected
        ),
        (2, 2, 1, 1)
    );
    assert_eq!(
        (r["cloud"].time, r["cloud"].time_mod, r["cloud"].detected),
        (0, 0, 0)
    );
}

/// The curve's bins hold equal counts in magnitude order and count what the
/// whole-kind evaluation counts, for the monitor and the baseline apart.
#[test]
fn magnitude_curve_bins_by_size_and_counts_each_bin() {
    let mut rng = Rng::new(fresh_seed("magnitude curve"));
    let (steps, m_count, batch) = (4, 2, 24);
    let mut monitor = vec![0.0f32; batch * steps * m_count];
    let mut naive = vec![0.0f32; batch * steps * m_count];
    let mut labels = Vec::new();
    // Window b holds one anomaly of magnitude b (shuffled order); the
    // monitor finds those of magnitude ≥ 12, the baseline the even ones.
    let mut sizes: Vec<usize> = (0..batch).collect();
    for i in (1..batch).rev() {
        sizes.swap(i, rng.below(i as u64 + 1) as usize);
    }
    for (b, &size) in sizes.iter().enumerate() {
        let (t, m) = (rng.below(steps as u64) as usize, rng.below(2) as usize);
        let at = (b * steps + t) * m_count + m;
        let elsewhere = (b * steps + (t + 1) % steps) * m_count + m;
        monitor[if size >= 12 { at } else { elsewhere }] = 3.0;
        naive[if size.is_multiple_of(2) {
            at
        } else {
            elsewhere
        }] = 3.0;
        labels.push(PlacedLabel {
            window: b,
            t,
            m,
            kind: if b % 3 == 0 { "a" } else { "b" }.into(),
            magnitude: Some(size as f64),
        });
    }
    let alarms: Vec<u8> = monitor.iter().map(|&v| (v > 1.0) as u8).collect();
    let (monitor, naive) = (
        forcing::anomaly::localise(&monitor, steps, m_count),
        forcing::anomaly::localise(&naive, steps, m_count),
    );
    let curve = magnitude_curve(&monitor, &alarms, &naive, steps, m_count, &labels, 3);
    for kind in ["a", "b"] {
        let mine: Vec<_> = curve.iter().filter(|c| c.kind == kind).collect();
        let mut want: Vec<f64> = labels
            .iter()
            .filter(|l| l.kind == kind)
            .map(|l| l.magnitude.unwrap())
            .collect();
        want.sort_by(f64::total_cmp);
        assert_eq!(mine.len(), 3, "{kind}");
        let n = want.len();
        for (i, c) in mine.iter().enumerate() {
            let part = &want[i * n / 3..(i + 1) * n / 3];
            assert_eq!(
                (c.lo, c.hi),
                (part[0], *part.last().unwrap()),
                "{kind} bin {i}"
            );
            assert_eq!(c.monitor.anomalies, part.len());
            let found = part.iter().filter(|&&v| v >= 12.0).count();
            assert_eq!((c.monitor.time_mod, c.monitor.detected), (found, found));
            let even = part
                .iter()
                .filter(|&&v| (v as usize).is_multiple_of(2))
                .count();
            assert_eq!((c.naive.time_mod, c.naive.detected), (even, 0));
        }
    }
    // Labels without a magnitude are left out of the curve.
    let unsized_: Vec<PlacedLabel> = labels
        .into_iter()
        .map(|l| PlacedLabel {
            magnitude: None,
            ..l
        })
        .collect();
    assert!(magnitude_curve(&monitor, &alarms, &naive, steps, m_count, &unsized_, 3).is_empty());
}

#[test]
fn bad_calibrations_are_refused() {
    let names = vec!["a".to_string()];
    assert!(Calibration::fit(&[1.0; 10], None, &names, &opts(), 10, 0.0, 1).is_err());
    assert!(Calibration::fit(&[1.0; 9], None, &names, &opts(), 10, 0.01, 1).is_err());
    assert!(Calibration::fit(&[f32::NAN; 10], None, &names, &opts(), 10, 0.01, 1).is_err());
    // A constant modality gets a tiny positive scale, not a division by zero.
    let c = Calibration::fit(&[2.0; 10], None, &names, &opts(), 10, 0.01, 1).unwrap();
    assert!(c.modalities[0].scale > 0.0 && c.apply(&[2.0])[0] == 0.0);
    let d = std::env::temp_dir().join(format!("forcing-monitor-cal-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("monitor.json");
    c.save(&p).unwrap();
    assert_eq!(Calibration::load(&p).unwrap(), c);
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replacen("\"window\"", "\"windoww\"", 1);
    std::fs::write(&p, text).unwrap();
    let e = Calibration::load(&p).unwrap_err().to_string();
    assert!(e.contains("windoww"), "{e}");
    // A file without `scoring` is a sweep monitor; an attributed one needs
    // its attribution calibration, of the same modalities.
    let mut json: serde_json::Value = serde_json::to_value(&c).unwrap();
    assert_eq!(json["scoring"], "sweep");
    json.as_object_mut().unwrap().remove("scoring");
    std::fs::write(&p, json.to_string()).unwrap();
    assert_eq!(
        Calibration::load(&p).unwrap().scoring,
        MonitorScoring::Sweep
    );
    let mut a = c.clone();
    a.scoring = MonitorScoring::Attributed;
    let e = a.validate(1000).unwrap_err().to_string();
    assert!(e.contains("attribution"), "{e}");
    a.attribution = Some(c.modalities.clone());
    a.validate(1000).unwrap();
    assert_eq!(
        a.attribution_options().map(|o| o.scoring),
        Some(Scoring::Isolated)
    );
    a.attribution.as_mut().unwrap()[0].name = "b".into();
    let e = a.validate(1000).unwrap_err().to_string();
    assert!(e.contains("not the sweep's"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn label_files_parse_and_bad_ones_fail_in_one_line() {
    let d = std::env::temp_dir().join(format!("forcing-monitor-labels-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("anomalies.json");
    let load = |text: &str| {
        std::fs::write(&p, text).unwrap();
        LabelFile::load(&p)
    };
    // The generator's extra `seed` is ignored; `magnitude` and `success` are optional.
    let got = load(
        r#"{"episodes": [
            {"file": "episode_0002.mcap", "seed": 7, "anomalies": [
                {"step": 33, "modality": "pc_partial", "kind": "extra_points"},
                {"step": 4, "modality": "wrench", "kind": "push", "magnitude": 12.5}]},
            {"file": "episode_0003.mcap", "success": false, "anomalies": []}]}"#,
    )
    .unwrap();
    let label = |step, modality: &str, kind: &str, magnitude| Label {
        step,
        modality: modality.into(),
        kind: kind.into(),
        magnitude,
    };
    assert_eq!(
        got,
        LabelFile {
            episodes: vec![
                LabelledEpisode {
                    file: "episode_0002.mcap".into(),
                    anomalies: vec![
                        label(33, "pc_partial", "extra_points", None),
                        label(4, "wrench", "push", Some(12.5)),
                    ],
                    success: None,
                },
                LabelledEpisode {
                    file: "episode_0003.mcap".into(),
                    anomalies: vec![],
                    success: Some(false),
                },
            ],
        }
    );
    let anomaly =
        |a: &str| format!(r#"{{"episodes": [{{"file": "e.mcap", "anomalies": [{a}]}}]}}"#);
    for (text, needle) in [
        ("{\"episodes\": [".to_string(), "EOF while parsing"),
        ("{}".into(), "missing field `episodes`"),
        (
            anomaly(r#"{"step": 1, "modality": "m", "kind": "k", "magnitud": 2}"#),
            "unknown field `magnitud`",
        ),
        (
            anomaly(r#"{"step": -1, "modality": "m", "kind": "k"}"#),
            "invalid value: integer `-1`",
        ),
        (
            anomaly(r#"{"step": 1, "modality": "m", "kind": "k", "magnitude": "big"}"#),
            "invalid type: string \"big\"",
        ),
        (
            anomaly(r#"{"step": 1, "modality": "m", "kind": "k", "magnitude": 1e999}"#),
            "number out of range",
        ),
        // serde quotes an unknown key as written; its newline comes out
        // escaped.
        (
            anomaly(r#"{"step": 1, "modality": "m", "kind": "k", "a\nb": 0}"#),
            r"unknown field `a\nb`",
        ),
    ] {
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("{}: bad anomaly labels: ", p.display())),
            "{e}"
        );
        assert!(e.contains(needle), "'{e}' lacks '{needle}'");
        assert!(!e.contains(['\n', '\r']), "{e:?}");
    }
    let e = LabelFile::load(&d.join("absent.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.json") && !e.contains('\n'), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

fn fails(args: &[&str], needle: &str) {
    let (code, _, err) = forcing(args);
    assert_ne!(code, 0, "{args:?} succeeded");
    assert!(!err.contains("panicked"), "{err}");
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| !l.starts_with("forcing: reading"))
        .collect();
    assert_eq!(lines.len(), 1, "{args:?}: {err}");
    assert!(err.contains(needle), "{args:?}: '{err}' lacks '{needle}'");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn monitor_trains_scores_and_evaluates_from_the_cli() {
    let d = std::env::temp_dir().join(format!("forcing-monitor-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let (clean, test, mon) = (d.join("clean"), d.join("test"), d.join("mon"));
    ok(&[
        "task",
        "generate",
        "--episodes",
        "4",
        "--seed",
        "11",
        "--output",
        s(&clean),
    ]);
    ok(&[
        "task",
        "generate",
        "--episodes",
        "4",
        "--seed",
        "12",
        "--anomalies",
        "--output",
        s(&test),
    ]);
    let cfg = d.join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"d_model":16,"n_layers":1,"n_heads":2,"mlp_ratio":2,"level_embed_dim":8,"max_len":10}"#,
    )
    .unwrap();
    let clean_toml = clean.join("dataset.toml");
    let train = |extra: &[&str]| {
        let mut a = vec![
            "monitor",
            "train",
            "--dataset",
            s(&clean_toml),
            "--output",
            s(&mon),
            "--config",
            s(&cfg),
            "--steps",
            "20",
            "--tokenizer-steps",
            "10",
            "--samples",
            "1",
            "--batch",
            "4",
            "--holdout",
            "0.25",
        ];
        a.extend(extra);
        forcing(&a)
    };
    let (code, _, err) = train(&[]);
    assert_eq!(code, 0, "{err}");
    for f in [
        "denoiser.safetensors",
        "tokenizer.safetensors",
        "monitor.json",
    ] {
        assert!(mon.join(f).exists(), "{f} missing");
    }
    assert!(!mon.join("denoiser.state.safetensors").exists());
    let cal = Calibration::load(&mon.join("monitor.json")).unwrap();
    assert_eq!(cal.held_out_episodes, 1);
    assert_eq!(cal.modalities.len(), 6);
    assert_eq!(cal.scoring, MonitorScoring::Attributed, "the default");

    let test_toml = test.join("dataset.toml");
    let out = d.join("s.safetensors");
    let png = d.join("h.png");
    ok(&[
        "monitor",
        "score",
        "--monitor",
        s(&mon),
        "--dataset",
        s(&test_toml),
        "--output",
        s(&out),
        "--heatmap",
        s(&png),
    ]);
    let mut f = TensorFile::read(&out).unwrap();
    let (shape, score) = f.take_f32("score", &[None, Some(10), Some(6)]).unwrap();
    let b = shape[0];
    let (_, window) = f.take_i32("window", &[Some(b), Some(2)]).unwrap();
    let (_, alarm) = f.take_i32("alarm", &[Some(b), Some(10), Some(6)]).unwrap();
    let (_, argmax) = f.take_i32("argmax", &[Some(b), Some(2)]).unwrap();
    let (_, isolated) = f
        .take_f32("isolated", &[Some(b), Some(10), Some(6)])
        .unwrap();
    // The sweep's step, the isolated scores' modality at it.
    let want: Vec<i32> = cal
        .localise(&score, Some(&isolated), 10)
        .iter()
        .flat_map(|&(t, m)| [t as i32, m as i32])
        .collect();
    assert_eq!(argmax, want);
    // Windows every 10 ticks, in dataset order; alarms are the threshold test.
    for w in 1..b {
        let (e0, t0, e1, t1) = (
            window[2 * w - 2],
            window[2 * w - 1],
            window[2 * w],
            window[2 * w + 1],
        );
        assert!(e1 > e0 || (e1 == e0 && t1 == t0 + 10), "{window:?}");
    }
    for (i, (&v, &a)) in score.iter().zip(&alarm).enumerate() {
        assert_eq!(a == 1, v > cal.modalities[i % 6].threshold);
    }
    assert!(argmax
        .chunks(2)
        .all(|p| (0..10).contains(&p[0]) && (0..6).contains(&p[1])));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));

    let eval_json = |extra: &[&str]| -> serde_json::Value {
        let mut a = vec![
            "monitor",
            "eval",
            "--monitor",
            s(&mon),
            "--dataset",
            s(&test_toml),
        ];
        a.extend(extra);
        a.push("--json");
        serde_json::from_str(&ok(&a)).unwrap()
    };
    let eval_out = d.join("e.safetensors");
    let v = eval_json(&["--output", s(&eval_out)]);
    // The same windows and noise as `monitor score`: the same scores.
    let mut f = TensorFile::read(&eval_out).unwrap();
    let (_, again) = f.take_f32("score", &[Some(b), Some(10), Some(6)]).unwrap();
    assert_eq!(again, score);
    let by_modality = v["false_alarm_by_modality"].as_object().unwrap();
    assert_eq!(by_modality.len(), 6, "{v}");
    let mean = by_modality
        .values()
        .map(|r| r.as_f64().unwrap())
        .sum::<f64>()
        / 6.0;
    assert!(
        (mean - v["false_alarm"].as_f64().unwrap()).abs() < 1e-9,
        "{v}"
    );
    // The generator labels each episode's success: its clean episodes split
    // into those that succeeded and those that failed.
    let labels: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(test.join("anomalies.json")).unwrap())
            .unwrap();
    let clean_eps: Vec<&serde_json::Value> = labels["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["anomalies"].as_array().unwrap().is_empty())
        .collect();
    let failed = clean_eps.iter().filter(|e| e["success"] == false).count() as u64;
    assert_eq!(v["clean_failed"]["episodes"].as_u64(), Some(failed), "{v}");
    assert_eq!(
        v["clean_succeeded"]["episodes"].as_u64(),
        Some(clean_eps.len() as u64 - failed),
        "{v}"
    );
    let kinds = v["kinds"].as_object().unwrap();
    let counted: u64 = kinds
        .values()
        .map(|k| k["anomalies"].as_u64().unwrap())
        .sum();
    assert!(counted + v["unplaced"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["false_alarm"].as_f64().unwrap() <= 1.0);

    // Labels with magnitudes: the curve's bins in the JSON and as a PNG.
    let sized = d.join("sized.json");
    std::fs::write(
        &sized,
        r#"{"episodes":[{"file":"episode_0000.mcap","anomalies":[
            {"step":3,"modality":"wrench","kind":"push","magnitude":5},
            {"step":14,"modality":"wrench","kind":"push","magnitude":20.5}]}]}"#,
    )
    .unwrap();
    let curve = d.join("curve.png");
    let v = eval_json(&["--labels", s(&sized), "--bins", "2", "--curve", s(&curve)]);
    fails(
        &[
            "monitor",
            "eval",
            "--monitor",
            s(&mon),
            "--dataset",
            s(&test_toml),
            "--curve",
            s(&curve),
        ],
        "carries a magnitude",
    );
    let bins = v["magnitude"].as_array().unwrap();
    assert_eq!(bins.len(), 2, "{v}");
    assert_eq!(
        (bins[0]["lo"].as_f64(), bins[1]["hi"].as_f64()),
        (Some(5.0), Some(20.5))
    );
    assert!(std::fs::read(&curve).unwrap().starts_with(b"\x89PNG"));

    // Bad input: one line each, nothing half-written.
    fails(
        &[
            "monitor",
            "train",
            "--dataset",
            s(&clean_toml),
            "--output",
            s(&d.join("m2")),
            "--holdout",
            "1.5",
        ],
        "--holdout",
    );
    for (flags, needle) in [
        (["--false-alarm", "0"], "--false-alarm"),
        (
            ["--scoring", "isolated"],
            "unknown monitor scoring 'isolated'",
        ),
    ] {
        let (code, _, err) = train(&flags);
        assert_ne!(code, 0);
        assert!(err.contains(needle), "{err}");
    }
    let labels = d.join("labels.json");
    std::fs::write(
        &labels,
        r#"{"episodes":[{"file":"episode_0000.mcap","anomalies":[{"step":3,"modality":"gripper","kind":"push"}]}]}"#,
    )
    .unwrap();
    fails(
        &[
            "monitor",
            "eval",
            "--monitor",
            s(&mon),
            "--dataset",
            s(&test_toml),
            "--labels",
            s(&labels),
        ],
        "unknown modality 'gripper'",
    );
    std::fs::write(
        &labels,
        r#"{"episodes":[{"file":"nope.mcap","anomalies":[]}]}"#,
    )
    .unwrap();
    fails(
        &[
            "monitor",
            "eval",
            "--monitor",
            s(&mon),
            "--dataset",
            s(&test_toml),
            "--labels",
            s(&labels),
        ],
        "'nope.mcap' is not in the dataset",
    );
    fails(
        &[
            "monitor",
            "score",
            "--monitor",
            s(&d.join("absent")),
            "--dataset",
            s(&test_toml),
            "--output",
            s(&out),
        ],
        "monitor.json",
    );
    let _ = std::fs::remove_dir_all(&d);
}
