//! Generated episodes load through `Dataset::load` with the simulator's
//! feature layout, and anomaly labels round-trip.

use forcing::data::Dataset;
use forcing::task::generate::{episode_seeds, rollout, rollout_in, DemoOptions, ANOMALY_SIDECAR};
use forcing::task::physics::{HOLE_RADIUS, INSERT_DEPTH, PEG_RADIUS};
use forcing::task::{generate, read_anomaly_labels, Expert, SimOptions, Simulator};
use std::path::PathBuf;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("forcing_task_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn dataset_matches_simulator_observations() {
    let dir = scratch("load");
    let ok = generate(2, 42, &dir, &DemoOptions::default()).unwrap();
    assert_eq!(ok, 2);
    let ds = Dataset::load(&dir.join("dataset.toml")).unwrap();
    let names: Vec<(String, usize)> = ds
        .modalities()
        .into_iter()
        .map(|m| (m.name, m.dim))
        .collect();
    let want = [
        ("pc_partial", 384),
        ("pc_full", 384),
        ("wrench", 6),
        ("proprio", 7),
        ("action", 4),
        ("reward", 1),
    ];
    assert_eq!(names, want.map(|(n, d)| (n.to_string(), d)));
    let relative: Vec<Option<String>> =
        ds.modalities().into_iter().map(|m| m.relative_to).collect();
    let tip = Some("proprio".to_string());
    assert_eq!(relative, [tip.clone(), tip, None, None, None, None]);
    assert_eq!(ds.episodes().len(), 2);
    let d = ds.dim();
    for (ep, seed) in ds.episodes().iter().zip(episode_seeds(42, 2)) {
        // Replay the expert in the simulator: every tick's features equal
        // the loaded row, in the documented layout.
        let mut sim = Simulator::new(SimOptions::default()).unwrap();
        let mut obs = sim.reset(seed);
        let mut expert = Expert::new(&obs);
        assert!(ep.ticks.len() > 10);
        for (k, row) in ep.data.chunks_exact(d).enumerate() {
            let action = if k + 1 == ep.ticks.len() {
                [0.0; 4]
            } else {
                expert.act(&obs)
            };
            // Both clouds are written relative to the tip (`relative_to`).
            let tip = &obs.proprio[..3];
            let from_tip = |pts: &[f32]| -> Vec<f32> {
                pts.iter()
                    .enumerate()
                    .map(|(i, p)| p - tip[i % 3])
                    .collect()
            };
            let mut want = vec![];
            want.extend(from_tip(obs.pc_partial.as_ref().unwrap()));
            want.extend(from_tip(&obs.pc_full));
            want.extend_from_slice(&obs.wrench.unwrap());
            want.extend_from_slice(&obs.proprio);
            want.extend_from_slice(&action);
            want.push(obs.progress);
            assert_eq!(row, want.as_slice(), "tick {k}");
            if k + 1 < ep.ticks.len() {
                obs = sim.step(action).unwrap().obs;
            }
        }
        assert_eq!(obs.progress, 1.0);
        // The evaluator builds the same features from a rollout in memory
        // (the anomaly benchmark's path), clouds relative to the tip too.
        let mut cfg = forcing::presets::small();
        cfg.modalities = ds.modalities();
        let mut last = None;
        let ticks = rollout(seed, false).unwrap().ticks;
        assert_eq!(ticks.len(), ep.ticks.len());
        for (k, (tick, row)) in ticks.iter().zip(ep.data.chunks_exact(d)).enumerate() {
            let x = forcing::evaluate::tick_features(&cfg, tick, &mut last, &Default::default())
                .unwrap();
            assert_eq!(x, row, "tick {k}");
        }
    }
    // The senses recorded for later use load too: the gripper's opening and
    // effort, and the controller's commanded wrench.
    let senses = dir.join("senses.toml");
    std::fs::write(
        &senses,
        r#"rate_hz = 10.0
episodes = ["episode_*.mcap"]
[[modality]]
name = "gripper"
role = "observation"
topic = "/gripper/joint_states"
fields = ["position", "effort"]
[[modality]]
name = "commanded"
role = "observation"
topic = "/controller/commanded_wrench"
[[modality]]
name = "hole"
role = "privileged"
topic = "/privileged/hole"
"#,
    )
    .unwrap();
    let ds = Dataset::load(&senses).unwrap();
    let ep = &ds.episodes()[0];
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let mut obs = sim.reset(episode_seeds(42, 1)[0]);
    let mut expert = Expert::new(&obs);
    let rows: Vec<&[f32]> = ep.data.chunks_exact(11).collect();
    for row in &rows[..ep.ticks.len() - 1] {
        assert_eq!(&row[..2], &obs.gripper);
        assert_eq!(&row[2..8], &obs.commanded_wrench);
        assert_eq!(&row[8..], &obs.hole);
        obs = sim.step(expert.act(&obs)).unwrap().obs;
    }
    // The evaluator reads the same senses from a rollout in memory.
    let mut cfg = forcing::presets::small();
    cfg.modalities = ds.modalities();
    let ticks = rollout(episode_seeds(42, 1)[0], false).unwrap().ticks;
    assert_eq!(ticks.len(), rows.len());
    for (k, (tick, row)) in ticks.iter().zip(&rows).enumerate() {
        let x =
            forcing::evaluate::tick_features(&cfg, tick, &mut None, &Default::default()).unwrap();
        assert_eq!(x, *row, "tick {k}");
    }
    // The hole reading is the mouth's centre relative to the tip: once the
    // peg is inserted, the tip sits on the bore's axis, INSERT_DEPTH or more
    // below the block's top face.
    let last = rows[rows.len() - 1];
    assert_eq!(obs.progress, 1.0);
    let axis = (last[8] * last[8] + last[9] * last[9]).sqrt() as f64;
    assert!(axis < HOLE_RADIUS - PEG_RADIUS + 1e-4, "axis {axis}");
    assert!(last[10] as f64 >= INSERT_DEPTH - 1e-4, "depth {}", last[10]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn anomaly_labels_round_trip() {
    let dir = scratch("anom");
    let n = 8;
    let anomalous = DemoOptions {
        anomalies: true,
        ..DemoOptions::default()
    };
    generate(n, 5, &dir, &anomalous).unwrap();
    let side: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join(ANOMALY_SIDECAR)).unwrap()).unwrap();
    let eps = side["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), n);
    let mut kinds = vec![];
    for (i, (e, seed)) in eps.iter().zip(episode_seeds(5, n)).enumerate() {
        let file = dir.join(format!("episode_{i:04}.mcap"));
        let labels = read_anomaly_labels(&file).unwrap();
        let json: Vec<forcing::task::AnomalyLabel> =
            serde_json::from_value(e["anomalies"].clone()).unwrap();
        assert_eq!(labels, json);
        let clean = rollout(seed, false).unwrap();
        let dirty = rollout(seed, true).unwrap();
        assert_eq!(dirty.anomalies, labels);
        for l in &labels {
            kinds.push(l.modality.clone());
            // Before the labelled tick the episode is the clean one; at it
            // the labelled modality differs.
            let (c, d) = (&clean.ticks[l.step].obs, &dirty.ticks[l.step].obs);
            assert_eq!(clean.ticks[l.step - 1].obs, dirty.ticks[l.step - 1].obs);
            match l.modality.as_str() {
                "pc_partial" => assert_ne!(c.pc_partial, d.pc_partial),
                "wrench" => {
                    let dw = c
                        .wrench
                        .unwrap()
                        .iter()
                        .zip(&d.wrench.unwrap())
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f32::max);
                    assert!(dw > 1.0, "wrench moved only {dw}");
                }
                m => panic!("unexpected modality {m}"),
            }
        }
    }
    assert!(
        kinds.contains(&"pc_partial".to_string()) && kinds.contains(&"wrench".to_string()),
        "{kinds:?}"
    );
    // A clean dataset has no labels: a one-line error.
    let clean_dir = scratch("clean");
    generate(1, 5, &clean_dir, &DemoOptions::default()).unwrap();
    let e = read_anomaly_labels(&clean_dir.join("episode_0000.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no 'forcing.anomalies'"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&clean_dir).unwrap();
}

#[test]
fn bad_arguments_are_one_line_errors() {
    let dir = scratch("bad");
    let e = generate(0, 1, &dir, &DemoOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("--episodes must be positive"), "{e}");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("a_file");
    std::fs::write(&file, b"x").unwrap();
    let e = generate(1, 1, &file, &DemoOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("a_file") && !e.contains('\n'), "{e}");
    let e = read_anomaly_labels(&file).unwrap_err().to_string();
    assert!(e.contains("a_file") && e.contains("MCAP"), "{e}");
    let fresh = dir.join("fresh");
    let bad = DemoOptions {
        pc_noise: -0.001,
        ..DemoOptions::default()
    };
    let e = generate(1, 1, &fresh, &bad).unwrap_err().to_string();
    assert!(e.contains("pc_noise must be a non-negative"), "{e}");
    assert!(!fresh.exists(), "a refused run created its folder");
    // The image-only corruptions are checked before anything runs.
    for (bad, want) in [
        (
            SimOptions {
                rgb_color: 0.5,
                ..SimOptions::default()
            },
            "need a camera",
        ),
        (
            SimOptions {
                camera: Some(forcing::task::camera::Camera::new(8, 8).unwrap()),
                rgb_distractors: 33,
                ..SimOptions::default()
            },
            "at most 32",
        ),
        (
            SimOptions {
                camera: Some(forcing::task::camera::Camera::new(8, 8).unwrap()),
                rgb_occlusion: 1.5,
                ..SimOptions::default()
            },
            "probability",
        ),
        (
            SimOptions {
                camera: Some(forcing::task::camera::Camera::new(8, 8).unwrap()),
                rgb_color: f64::NAN,
                ..SimOptions::default()
            },
            "[0, 1]",
        ),
    ] {
        let e = Simulator::new(bad).err().expect("refused").to_string();
        assert!(e.contains(want) && !e.contains('\n'), "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Demonstrations under calibration error: the first partial cloud is the
/// clean one moved by one translation (a few mm, the same for every point),
/// and the expert, perceiving through it, still inserts.
#[test]
fn pc_noise_translates_the_cloud_the_expert_sees() {
    let mut noisy = Simulator::new(SimOptions {
        pc_noise: 0.005,
        ..SimOptions::default()
    })
    .unwrap();
    for seed in episode_seeds(11, 3) {
        let clean = rollout(seed, false).unwrap();
        let moved = rollout_in(&mut noisy, seed, false).unwrap();
        assert!(
            moved.success,
            "seed {seed}: the expert failed under calibration error"
        );
        let c = clean.ticks[0].obs.pc_partial.as_ref().unwrap();
        let m = moved.ticks[0].obs.pc_partial.as_ref().unwrap();
        assert_eq!(c.len(), m.len());
        let shift: Vec<f32> = (0..3).map(|k| m[k] - c[k]).collect();
        assert!(
            shift.iter().map(|v| v * v).sum::<f32>().sqrt() > 1e-4,
            "seed {seed}: no translation {shift:?}"
        );
        for (i, (a, b)) in c.iter().zip(m).enumerate() {
            assert!(
                (b - a - shift[i % 3]).abs() < 1e-6,
                "seed {seed}, value {i}"
            );
        }
    }
}

/// `--rgb`: every tick's frame is recorded, loads through `dataset_rgb.toml`
/// as the simulator renders it (the runtime's `frame_features` gives the
/// same row), and the image-only corruptions change the frames and nothing
/// else the simulator reports.
#[test]
fn camera_frames_record_load_and_corrupt_only_the_image() {
    use forcing::task::camera::Camera;
    let dir = scratch("rgb");
    let (w, h) = (24, 16);
    let opts = DemoOptions {
        camera: Some(Camera::new(w, h).unwrap()),
        ..DemoOptions::default()
    };
    generate(1, 7, &dir, &opts).unwrap();
    let ds = Dataset::load(&dir.join("dataset_rgb.toml")).unwrap();
    let m = ds.modalities().pop().unwrap();
    assert_eq!((m.name.as_str(), m.dim), ("rgb", 3 * w * h));
    let shape = m.image.unwrap();
    assert_eq!(
        (shape.width, shape.height, shape.channels, shape.depth),
        (w, h, 3, false)
    );
    let span = ds.spans().pop().unwrap();
    let ticks = rollout_in(
        &mut Simulator::new(SimOptions {
            camera: opts.camera,
            ..SimOptions::default()
        })
        .unwrap(),
        episode_seeds(7, 1)[0],
        false,
    )
    .unwrap()
    .ticks;
    let ep = &ds.episodes()[0];
    assert_eq!(ep.ticks.len(), ticks.len());
    for (k, (row, tick)) in ep.data.chunks_exact(ds.dim()).zip(&ticks).enumerate() {
        let f = tick.obs.rgb.as_ref().unwrap();
        let want = forcing::evaluate::frame_features(f, m.image.unwrap()).unwrap();
        assert_eq!(&row[span.clone()], want.as_slice(), "tick {k}");
        // Channel-major bytes over 255: pixel (0, 0)'s red, then its green.
        assert_eq!(row[span.start], f.rgb[0] as f32 / 255.0);
        assert_eq!(row[span.start + w * h], f.rgb[1] as f32 / 255.0);
    }
    // The corruptions: the same scene, frames that differ (and go black in
    // stretches), every other reading bit for bit the same.
    let seed = episode_seeds(7, 1)[0];
    let run = |rgb_color, rgb_distractors, rgb_occlusion| {
        let mut sim = Simulator::new(SimOptions {
            camera: opts.camera,
            rgb_color,
            rgb_distractors,
            rgb_occlusion,
            ..SimOptions::default()
        })
        .unwrap();
        rollout_in(&mut sim, seed, false).unwrap().ticks
    };
    let clean = run(0.0, 0, 0.0);
    for (name, ticks) in [
        ("colour", run(1.0, 0, 0.0)),
        ("distractors", run(0.0, 6, 0.0)),
        ("occlusion", run(0.0, 0, 0.3)),
    ] {
        assert_eq!(ticks.len(), clean.len(), "{name}");
        let mut changed = 0;
        let mut black = 0;
        for (a, b) in ticks.iter().zip(&clean) {
            let (fa, fb) = (a.obs.rgb.as_ref().unwrap(), b.obs.rgb.as_ref().unwrap());
            changed += (fa != fb) as usize;
            black += fa.rgb.iter().all(|&v| v == 0) as usize;
            let strip = |t: &forcing::task::generate::Tick| {
                let mut o = t.obs.clone();
                o.rgb = None;
                (o, t.action)
            };
            assert_eq!(strip(a), strip(b), "{name}: only the image changes");
        }
        assert!(changed > 0, "{name} changes frames");
        assert_eq!(
            black > 0,
            name == "occlusion",
            "{name}: {black} black frames"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
