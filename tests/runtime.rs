//! The streaming policy runtime against hand-built windows and plans.

mod common;

use common::*;
use forcing::config::{Config, Modality, Prediction, Role};
use forcing::cpu::CpuDenoiser;
use forcing::device::DeviceChoice;
use forcing::level::{Block, Blocks};
use forcing::rng::Rng;
use forcing::runtime::{percentiles, PolicyRuntime, Reading, RuntimeOptions};
use forcing::sampler::{sample, SampleOptions};
use forcing::tokenizer::Encoders;

fn cfg() -> Config {
    policy_config(Prediction::VPrediction)
}

fn model(seed: u64) -> forcing::model::Denoiser {
    let mut m = random_model(cfg(), seed);
    // Non-trivial statistics so normalisation is exercised.
    m.stats.mean = (0..7).map(|i| i as f32 * 0.5 - 1.0).collect();
    m.stats.std = (0..7).map(|i| 0.5 + i as f32 * 0.25).collect();
    m
}

#[test]
fn actions_equal_a_hand_built_policy_sample_with_a_missing_sensor() {
    let mut rng = Rng::new(fresh_seed("runtime"));
    let seed = rng.next_u64();
    let opts = RuntimeOptions {
        history: 3,
        future: 2,
        execute: 2,
        steps: 6,
        eta: 0.0,
        min_sigma: 0.0,
        seed,
        noisy: Vec::new(),
        clip: None,
    };
    let mut rt = PolicyRuntime::new(model(seed), None, DeviceChoice::Cpu, opts.clone()).unwrap();
    let m = model(seed);
    let obs: Vec<(Vec<f32>, Vec<f32>)> = (0..4).map(|_| (rng.normals(3), rng.normals(2))).collect();
    let mut actions = Vec::new();
    for (t, (w, p)) in obs.iter().enumerate() {
        // The proprio sensor drops out at step 2.
        let prop = if t == 2 {
            Reading::Missing
        } else {
            Reading::Features(p.clone())
        };
        rt.observe(&[Reading::Features(w.clone()), Reading::Missing, prop])
            .unwrap();
        actions.push(rt.act().unwrap());
    }
    assert_eq!(
        rt.latency().plans,
        2,
        "execute 2 of each plan: plans at steps 0 and 2"
    );

    // The second plan, by hand: history rows 0..3 (steps 0, 1, 2), 2 future rows.
    let norm = |v: &[f32], off: usize| -> Vec<f32> {
        v.iter()
            .enumerate()
            .map(|(j, x)| (x - m.stats.mean[off + j]) / m.stats.std[off + j])
            .collect()
    };
    let (t_len, dx) = (5, 7);
    let mut x = vec![0.0f32; t_len * dx];
    let mut codes = vec![2i32; t_len * 3];
    for t in 0..3 {
        x[t * dx..t * dx + 3].copy_from_slice(&norm(&obs[t].0, 0));
        codes[t * 3] = 0;
        if t != 2 {
            x[t * dx + 5..t * dx + 7].copy_from_slice(&norm(&obs[t].1, 5));
            codes[t * 3 + 2] = 0;
        }
    }
    // Actions of steps 0 and 1 are known (normalised back from what was returned).
    for t in 0..2 {
        x[t * dx + 3..t * dx + 5].copy_from_slice(&norm(&actions[t], 3));
        codes[t * 3 + 1] = 0;
    }
    for t in 2..5 {
        codes[t * 3 + 1] = 1;
    }
    let blocks = Blocks::from_codes([1, t_len, 3], &codes, None, 100).unwrap();
    let mut cpu = CpuDenoiser::new(m.clone());
    let so = SampleOptions {
        seed: seed.wrapping_add(1),
        ..SampleOptions::defaults(Prediction::VPrediction, 6)
    };
    let out = sample(&mut cpu, &x, &blocks, None, &so).unwrap();
    for (k, t) in [(2usize, 2usize), (3, 3)] {
        let want: Vec<f32> = (0..2)
            .map(|j| out[t * dx + 3 + j] * m.stats.std[3 + j] + m.stats.mean[3 + j])
            .collect();
        // The known actions go in re-normalised from the raw values the
        // runtime returned, an f32 round trip the runtime itself skips, and
        // the model amplifies it: at 1e-5 one seed in many failed (1.4e-5).
        let e = rel_err(&actions[k], &want);
        assert!(
            e < 1e-4,
            "step {k}: {:?} vs {want:?} (rel err {e})",
            actions[k]
        );
    }
    assert_eq!(
        blocks.count(Block::Discard),
        5,
        "future observations and the dropped proprio"
    );
}

#[test]
fn runtime_is_seeded_and_refuses_misuse() {
    let run = |seed| {
        let opts = RuntimeOptions {
            history: 2,
            future: 3,
            execute: 1,
            steps: 4,
            eta: 0.0,
            min_sigma: 0.0,
            seed,
            noisy: Vec::new(),
            clip: None,
        };
        let mut rt = PolicyRuntime::new(model(1), None, DeviceChoice::Cpu, opts).unwrap();
        (0..3)
            .flat_map(|t| {
                rt.observe(&[
                    Reading::Features(vec![t as f32; 3]),
                    Reading::Missing,
                    Reading::Features(vec![0.5; 2]),
                ])
                .unwrap();
                rt.act().unwrap()
            })
            .collect::<Vec<f32>>()
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
    let mut rt = PolicyRuntime::new(
        model(1),
        None,
        DeviceChoice::Cpu,
        RuntimeOptions {
            history: 2,
            future: 3,
            execute: 2,
            steps: 4,
            eta: 0.0,
            min_sigma: 0.0,
            seed: 0,
            noisy: Vec::new(),
            clip: None,
        },
    )
    .unwrap();
    assert!(rt
        .act()
        .unwrap_err()
        .to_string()
        .contains("before any observation"));
    assert!(rt
        .observe(&[Reading::Missing])
        .unwrap_err()
        .to_string()
        .contains("3 modalities"));
    assert!(rt
        .observe(&[
            Reading::Features(vec![1.0; 2]),
            Reading::Missing,
            Reading::Missing
        ])
        .unwrap_err()
        .to_string()
        .contains("'wrench'"));
    assert!(rt
        .observe(&[
            Reading::Points(vec![1.0; 6]),
            Reading::Missing,
            Reading::Missing
        ])
        .unwrap_err()
        .to_string()
        .contains("tokenizer"));
    rt.observe(&[Reading::Missing, Reading::Missing, Reading::Missing])
        .unwrap();
    rt.act().unwrap();
    assert!(rt.act().unwrap_err().to_string().contains("twice"));
    let bad = |o: RuntimeOptions| {
        PolicyRuntime::new(model(1), None, DeviceChoice::Cpu, o)
            .err()
            .unwrap()
            .to_string()
    };
    let fits = RuntimeOptions {
        history: 2,
        future: 3,
        ..Default::default()
    };
    let refused = [
        (
            RuntimeOptions {
                history: 6,
                ..fits.clone()
            },
            "max_len",
        ),
        (
            RuntimeOptions {
                execute: 5,
                ..fits.clone()
            },
            "execute",
        ),
        (
            RuntimeOptions {
                noisy: vec![("force".into(), 10)],
                ..fits.clone()
            },
            "unknown modality 'force'",
        ),
        (
            RuntimeOptions {
                noisy: vec![("wrench".into(), 101)],
                ..fits.clone()
            },
            "outside 0..=100",
        ),
        (
            RuntimeOptions {
                clip: Some(0.0),
                ..fits.clone()
            },
            "clip must be positive",
        ),
    ];
    for (o, want) in refused {
        let e = bad(o);
        assert!(e.contains(want), "{e}");
    }
}

/// A runtime on `model(seed)` that replans every step (history 2, future 2).
fn replanning_runtime(seed: u64, noisy: Vec<(String, usize)>, clip: Option<f32>) -> PolicyRuntime {
    let opts = RuntimeOptions {
        history: 2,
        future: 2,
        execute: 1,
        steps: 4,
        eta: 0.0,
        min_sigma: 0.0,
        seed,
        noisy,
        clip,
    };
    PolicyRuntime::new(model(seed), None, DeviceChoice::Cpu, opts).unwrap()
}

/// A condition at level K is noised as training noises it, so its value is
/// all but lost: two very different wrenches give nearly the same actions,
/// while at level 0 (the default) they do not.
#[test]
fn a_noisy_condition_at_level_k_all_but_hides_its_value() {
    let seed = fresh_seed("runtime-noisy");
    let actions = |noisy: Vec<(String, usize)>, wrench: f32| {
        let mut rt = replanning_runtime(seed, noisy, None);
        let mut out = Vec::new();
        for t in 0..3 {
            rt.observe(&[
                Reading::Features(vec![wrench; 3]),
                Reading::Missing,
                Reading::Features(vec![t as f32 * 0.1; 2]),
            ])
            .unwrap();
            out.extend(rt.act().unwrap());
        }
        out
    };
    let gap = |noisy: Vec<(String, usize)>| {
        let (a, b) = (actions(noisy.clone(), -3.0), actions(noisy, 3.0));
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let plain = gap(Vec::new());
    let hidden = gap(vec![("wrench".into(), 100)]);
    assert!(
        plain > 1e-3,
        "the wrench should matter at level 0 ({plain})"
    );
    assert!(
        hidden < 0.05 * plain,
        "at level K the wrench should barely matter: {hidden} vs {plain}"
    );
}

/// With a clip, readings far outside the training range act alike (as the
/// reading at the bound); without one they do not.
#[test]
fn observations_are_clipped_to_the_bound_in_training_stds() {
    let seed = fresh_seed("runtime-clip");
    let m = model(seed);
    // Wrench features 40 and 60 training stds out.
    let at = |k: f32| -> Vec<f32> {
        (0..3)
            .map(|j| m.stats.mean[j] + k * m.stats.std[j])
            .collect()
    };
    let actions = |clip: Option<f32>, wrench: Vec<f32>| {
        let mut rt = replanning_runtime(seed, Vec::new(), clip);
        rt.observe(&[
            Reading::Features(wrench),
            Reading::Missing,
            Reading::Features(vec![0.3, -0.2]),
        ])
        .unwrap();
        rt.act().unwrap()
    };
    assert_eq!(actions(Some(1.0), at(40.0)), actions(Some(1.0), at(60.0)));
    assert_ne!(actions(None, at(40.0)), actions(None, at(60.0)));
    assert_ne!(actions(Some(1.0), at(40.0)), actions(Some(1.0), at(0.5)));
}

#[test]
fn latency_percentiles_use_nearest_rank() {
    let v: Vec<f64> = (1..=100).map(|i| i as f64).collect();
    let l = percentiles(&v);
    assert_eq!((l.plans, l.p50, l.p99), (100, 50.0, 99.0));
    assert_eq!(percentiles(&[]).plans, 0);
}

/// The task's readings: a privileged modality is never sensed, the same
/// cloud taken as an observation is (a perception upper bound), and the
/// senses of fusion are read from the simulator.
#[test]
fn task_readings_follow_the_modalitys_role() {
    use forcing::evaluate::reading;
    use forcing::task::sim::{SimOptions, Simulator};
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let obs = sim.reset(41);
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    let full = obs.pc_full.clone();
    assert_eq!(
        reading(
            &m("pc_full", full.len(), Role::Privileged),
            &Encoders::none(),
            &obs
        )
        .unwrap(),
        Reading::Missing
    );
    assert_eq!(
        reading(
            &m("pc_full", full.len(), Role::Observation),
            &Encoders::none(),
            &obs
        )
        .unwrap(),
        Reading::Points(full)
    );
    assert_eq!(
        reading(
            &m("commanded", 6, Role::Observation),
            &Encoders::none(),
            &obs
        )
        .unwrap(),
        Reading::Features(obs.commanded_wrench.to_vec())
    );
    assert_eq!(
        reading(&m("gripper", 2, Role::Observation), &Encoders::none(), &obs).unwrap(),
        Reading::Features(obs.gripper.to_vec())
    );
    let err = reading(&m("sonar", 1, Role::Observation), &Encoders::none(), &obs).unwrap_err();
    assert!(
        err.to_string().contains("no sensor for modality 'sonar'"),
        "{err}"
    );
}

/// A cloud `relative_to` a pose is fed raw: the runtime subtracts the pose's
/// position from every point, and a step without the pose discards the
/// cloud. Checked against the same weights fed the shifted points by hand.
/// Two runtimes on the same weights over a 2-point `cloud`, an `action` and
/// a `pose`: the first with the cloud's modality changed by `place`, the
/// reference with the plain cloud.
fn cloud_runtimes(seed: u64, place: impl Fn(&mut Modality)) -> (PolicyRuntime, PolicyRuntime) {
    let cfg = |placed: bool| {
        let m = |name: &str, dim, role| Modality {
            name: name.into(),
            dim,
            role,
            relative_to: None,
            relative_axes: Default::default(),
            bounds: None,
            image: None,
        };
        let mut cloud = m("cloud", 6, Role::Observation);
        if placed {
            place(&mut cloud);
        }
        Config {
            modalities: vec![
                cloud,
                m("action", 2, Role::Action),
                m("pose", 3, Role::Observation),
            ],
            ..cfg()
        }
    };
    let weights = random_model(cfg(true), seed);
    let mut by_hand = weights.clone();
    by_hand.config = cfg(false);
    let opts = RuntimeOptions {
        history: 2,
        future: 1,
        execute: 1,
        steps: 4,
        eta: 0.0,
        min_sigma: 0.0,
        seed,
        ..RuntimeOptions::default()
    };
    (
        PolicyRuntime::new(weights, None, DeviceChoice::Cpu, opts.clone()).unwrap(),
        PolicyRuntime::new(by_hand, None, DeviceChoice::Cpu, opts).unwrap(),
    )
}

#[test]
fn a_relative_cloud_is_shifted_by_the_pose_before_the_model_sees_it() {
    let mut rng = Rng::new(fresh_seed("runtime-relative"));
    let seed = rng.next_u64();
    let (mut rt, mut reference) =
        cloud_runtimes(seed, |c| c.relative_to = Some("pose".to_string()));
    for t in 0..4 {
        let (points, pose) = (rng.normals(6), rng.normals(3));
        let shifted: Vec<f32> = points
            .iter()
            .enumerate()
            .map(|(i, p)| p - pose[i % 3])
            .collect();
        let (fed, want) = if t == 2 {
            // The pose drops out: the cloud cannot be placed.
            (
                [Reading::Points(points), Reading::Missing, Reading::Missing],
                [Reading::Missing, Reading::Missing, Reading::Missing],
            )
        } else {
            (
                [
                    Reading::Points(points),
                    Reading::Missing,
                    Reading::Features(pose.clone()),
                ],
                [
                    Reading::Points(shifted),
                    Reading::Missing,
                    Reading::Features(pose),
                ],
            )
        };
        rt.observe(&fed).unwrap();
        reference.observe(&want).unwrap();
        assert_eq!(rt.act().unwrap(), reference.act().unwrap(), "step {t}");
    }
    let e = rt
        .observe(&[
            Reading::Points(rng.normals(6)),
            Reading::Missing,
            Reading::Points(rng.normals(3)),
        ])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("relative_to 'pose'") && e.contains("not a position"),
        "{e}"
    );
}

/// `rt` fed the raw cloud `points` and `reference` fed the cloud as `rt`
/// should place it (`placed`), both beside `pose`, plan alike at step `t`.
fn same_plan(
    rt: &mut PolicyRuntime,
    reference: &mut PolicyRuntime,
    points: Vec<f32>,
    placed: Vec<f32>,
    pose: Vec<f32>,
    t: usize,
) {
    rt.observe(&[
        Reading::Points(points),
        Reading::Missing,
        Reading::Features(pose.clone()),
    ])
    .unwrap();
    reference
        .observe(&[
            Reading::Points(placed),
            Reading::Missing,
            Reading::Features(pose),
        ])
        .unwrap();
    assert_eq!(rt.act().unwrap(), reference.act().unwrap(), "step {t}");
}

/// `relative_axes = "xy"`: the runtime subtracts the pose's x and y only,
/// and every point keeps its height.
#[test]
fn an_xy_relative_cloud_keeps_its_heights() {
    let mut rng = Rng::new(fresh_seed("runtime-relative-xy"));
    let seed = rng.next_u64();
    let (mut rt, mut reference) = cloud_runtimes(seed, |c| {
        c.relative_to = Some("pose".to_string());
        c.relative_axes = forcing::config::RelativeAxes::Xy;
    });
    for t in 0..3 {
        let (points, pose) = (rng.normals(6), rng.normals(3));
        let shifted: Vec<f32> = points
            .iter()
            .enumerate()
            .map(|(i, p)| if i % 3 == 2 { *p } else { p - pose[i % 3] })
            .collect();
        same_plan(&mut rt, &mut reference, points, shifted, pose, t);
    }
}

/// A cloud with `bounds` is cropped in its recorded frame, resampled to the
/// count it came with, then placed relative to its pose: the model sees what
/// a runtime without the box sees when fed the cropped and shifted points.
#[test]
fn a_cropped_cloud_keeps_the_points_inside_before_it_is_placed() {
    let mut rng = Rng::new(fresh_seed("runtime-bounds"));
    let seed = rng.next_u64();
    let bounds = [[0.0f32, -10.0, -10.0], [10.0, 10.0, 10.0]];
    let (mut rt, mut reference) = cloud_runtimes(seed, |c| {
        c.relative_to = Some("pose".to_string());
        c.bounds = Some(bounds);
    });
    for t in 0..4 {
        // Two points, the first inside the box (x ≥ 0), the second inside
        // on even steps only.
        let mut points = rng.normals(6);
        points[0] = points[0].abs();
        points[3] = if t % 2 == 0 {
            points[3].abs()
        } else {
            -1.0 - points[3].abs()
        };
        let pose = rng.normals(3);
        let kept: Vec<f32> = if t % 2 == 0 {
            points.clone()
        } else {
            [&points[..3], &points[..3]].concat()
        };
        let placed: Vec<f32> = kept
            .iter()
            .enumerate()
            .map(|(i, p)| p - pose[i % 3])
            .collect();
        same_plan(&mut rt, &mut reference, points, placed, pose, t);
    }
    let outside = vec![-1.0, 0.0, 0.0, -2.0, 0.0, 0.0];
    let e = rt
        .observe(&[
            Reading::Points(outside),
            Reading::Missing,
            Reading::Features(vec![0.0; 3]),
        ])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no point inside the bounds") && e.contains("'cloud'"),
        "{e}"
    );
}

/// Readings by name plan exactly as the same readings by position: names in
/// any order, an absent name a missing sensor; unknown and repeated names
/// are refused with the name.
#[test]
fn readings_by_name_equal_readings_by_position() {
    let mut rng = Rng::new(fresh_seed("runtime by name"));
    let seed = rng.next_u64();
    let opts = RuntimeOptions {
        history: 2,
        future: 3,
        execute: 2,
        steps: 4,
        eta: 1.0,
        min_sigma: 0.0,
        seed,
        noisy: Vec::new(),
        clip: None,
    };
    let mut by_pos = PolicyRuntime::new(model(2), None, DeviceChoice::Cpu, opts.clone()).unwrap();
    let mut by_name = PolicyRuntime::new(model(2), None, DeviceChoice::Cpu, opts).unwrap();
    for step in 0..6 {
        let w: Vec<f32> = (0..3).map(|_| rng.normal() as f32).collect();
        let p: Vec<f32> = (0..2).map(|_| rng.normal() as f32).collect();
        // Every third step the wrench is missing: absent from the names.
        let wrench = if step % 3 == 2 {
            Reading::Missing
        } else {
            Reading::Features(w)
        };
        by_pos
            .observe(&[
                wrench.clone(),
                Reading::Missing,
                Reading::Features(p.clone()),
            ])
            .unwrap();
        let mut named = vec![("proprio", Reading::Features(p))];
        if wrench != Reading::Missing {
            named.push(("wrench", wrench));
        }
        if step % 2 == 1 {
            named.reverse();
        }
        by_name.observe_named(&named).unwrap();
        assert_eq!(by_pos.act().unwrap(), by_name.act().unwrap(), "step {step}");
    }
    let e = by_name
        .observe_named(&[("gripper", Reading::Features(vec![0.0]))])
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown modality 'gripper'"), "{e}");
    let e = by_name
        .observe_named(&[
            ("proprio", Reading::Features(vec![0.0; 2])),
            ("proprio", Reading::Missing),
        ])
        .unwrap_err()
        .to_string();
    assert!(e.contains("'proprio' is given twice"), "{e}");
}

/// Plans execute 0.2 s at the rate the model records (rounded, at least
/// one step, at most the plan's future + 1), 2 steps without a rate, and a
/// bad recorded rate is refused in one line.
#[test]
fn plans_execute_in_time_at_the_models_rate() {
    let mut c = cfg();
    assert_eq!(RuntimeOptions::execute_for(&c, 7).unwrap(), 2);
    assert_eq!(RuntimeOptions::for_model(&c).unwrap().execute, 2);
    for (rate, future, want) in [
        (10.0, 7, 2),
        (12.4, 7, 2),
        (12.6, 7, 3),
        (50.0, 7, 8),
        (50.0, 3, 4),
        (2.0, 7, 1),
        (100.0, 30, 20),
    ] {
        c.set_rate_hz(rate);
        assert_eq!(
            RuntimeOptions::execute_for(&c, future).unwrap(),
            want,
            "{rate} Hz"
        );
        let d = RuntimeOptions::for_model(&c).unwrap();
        assert_eq!(
            d.execute,
            RuntimeOptions::execute_for(&c, d.future).unwrap()
        );
    }
    for bad in ["-1", "0", "\"fast\"", "1e12"] {
        let mut v: serde_json::Value = serde_json::from_str(&cfg().to_json()).unwrap();
        v["rate_hz"] = serde_json::from_str(bad).unwrap();
        let e = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("'rate_hz' is") && !e.contains('\n'), "{e}");
    }
}
