//! The optimiser against hand-computed values, the level sampler, and the
//! `Trainer`'s determinism, resume equivalence and input checks.

mod common;

use common::fresh_seed;
use forcing::config::{Config, Modality, Role};
use forcing::level::{Block, Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::train::objective::{sample_levels, sample_window_levels, MISSING_RATE};
use forcing::train::optim::{
    adamw_step, clip_grad_norm, decay_mask, lr_at, AdamWConfig, LrSchedule, Rounding,
};
use forcing::train::{TrainConfig, Trainer};

#[test]
fn adamw_matches_hand_computation() {
    // Either rounding of the scalars is the same update to f32 precision.
    for rounding in [Rounding::F32, Rounding::F64] {
        adamw_against_reference(rounding);
    }
}

fn adamw_against_reference(rounding: Rounding) {
    let cfg = AdamWConfig {
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        weight_decay: 0.1,
    };
    let decay = [true, false, true];
    let mut p = [1.0f32, -2.0, 0.5];
    let (mut m, mut v) = ([0.0f32; 3], [0.0f32; 3]);
    let grads = [[0.5f32, -1.0, 2.0], [-0.25, 0.75, 1.0]];
    let lr = 0.01f64;
    // The reference in f64, written out from the AdamW paper / PyTorch docs.
    let mut pr = [1.0f64, -2.0, 0.5];
    let (mut mr, mut vr) = ([0.0f64; 3], [0.0f64; 3]);
    for (t, g) in grads.iter().enumerate() {
        let t1 = (t + 1) as i32;
        adamw_step(
            &cfg, rounding, t1 as u64, lr as f32, &decay, &mut p, g, &mut m, &mut v,
        );
        for i in 0..3 {
            let gi = g[i] as f64;
            if decay[i] {
                pr[i] -= lr * 0.1 * pr[i];
            }
            mr[i] = 0.9 * mr[i] + 0.1 * gi;
            vr[i] = 0.99 * vr[i] + 0.01 * gi * gi;
            let mh = mr[i] / (1.0 - 0.9f64.powi(t1));
            let vh = vr[i] / (1.0 - 0.99f64.powi(t1));
            pr[i] -= lr * mh / (vh.sqrt() + 1e-8);
        }
    }
    for i in 0..3 {
        assert!(
            (p[i] as f64 - pr[i]).abs() < 1e-6,
            "{rounding:?} param {i}: {} vs {}",
            p[i],
            pr[i]
        );
    }
}

#[test]
fn schedule_and_clipping() {
    // Warm-up is linear to the peak, cosine decays to the floor at the end.
    assert!((lr_at(0, 1.0, 10, 110, 0.1) - 0.1).abs() < 1e-7);
    assert!((lr_at(9, 1.0, 10, 110, 0.1) - 1.0).abs() < 1e-7);
    assert!((lr_at(10, 1.0, 10, 110, 0.1) - 1.0).abs() < 1e-7);
    assert!((lr_at(60, 1.0, 10, 110, 0.1) - 0.55).abs() < 1e-6);
    assert!((lr_at(110, 1.0, 10, 110, 0.1) - 0.1).abs() < 1e-7);
    assert!((lr_at(500, 1.0, 10, 110, 0.1) - 0.1).abs() < 1e-7);
    for rounding in [Rounding::F32, Rounding::F64] {
        let mut g = [3.0f32, 4.0];
        assert_eq!(clip_grad_norm(&mut g, 10.0, rounding), 5.0);
        assert_eq!(g, [3.0, 4.0], "a norm under the limit is left alone");
        assert_eq!(clip_grad_norm(&mut g, 1.0, rounding), 5.0);
        assert!((g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6);
    }
    // Luo & Hu's schedule: the start rate through the first half, then a
    // straight line to the end rate at the last step.
    let hold = LrSchedule::HoldLinear {
        start: 1.0,
        end: 0.1,
        total: 10,
    };
    assert_eq!(hold.at(0), 1.0);
    assert_eq!(hold.at(4), 1.0);
    assert!((hold.at(5) - 0.82).abs() < 1e-7);
    assert!((hold.at(9) - 0.1).abs() < 1e-7);
    let cosine = LrSchedule::WarmupCosine {
        lr: 1.0,
        warmup: 10,
        total: 110,
        min_ratio: 0.1,
    };
    assert_eq!(cosine.at(60), lr_at(60, 1.0, 10, 110, 0.1));
}

fn config() -> Config {
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    Config {
        modalities: vec![m("obs", 3, Role::Observation), m("act", 2, Role::Action)],
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 8,
        max_len: 6,
        levels: 100,
        prediction: None,
        fusion: None,
        extra: Default::default(),
    }
}

#[test]
fn decay_mask_covers_only_linear_weights() {
    let model = Denoiser::init(config(), 0).unwrap();
    let mask = decay_mask(&model.layout);
    for slot in &model.layout.tensors {
        let decayed = mask[slot.range()].iter().all(|&b| b);
        let none = mask[slot.range()].iter().all(|&b| !b);
        let want = slot.shape.len() == 2 && slot.name.ends_with(".weight");
        assert!(
            if want { decayed } else { none },
            "{}: decay {want} expected",
            slot.name
        );
    }
}

#[test]
fn structured_levels_follow_the_documented_pattern() {
    let (k, m, t, b) = (100, 3, 4, 200);
    let mut rng = Rng::new(5);
    let mut lv = vec![0u32; b * t * m];
    sample_levels(&mut rng, k, m, t, 1.0, &mut lv);
    for w in lv.chunks(t * m) {
        let first = &w[..m];
        assert!(
            w.chunks(m).all(|r| r == first),
            "structured windows repeat one row over time"
        );
        let noisy: Vec<u32> = first.iter().copied().filter(|&l| l > 0).collect();
        assert!(
            noisy.windows(2).all(|p| p[0] == p[1]),
            "noisy modalities share one level"
        );
        assert!(noisy.iter().all(|&l| l <= k as u32));
    }
    let clean = lv.iter().filter(|&&l| l == 0).count() as f64 / lv.len() as f64;
    assert!(
        (clean - 0.5).abs() < 0.1,
        "about half the modalities clean, got {clean}"
    );
    sample_levels(&mut rng, k, m, t, 0.0, &mut lv);
    assert!(lv.iter().all(|&l| l <= k as u32));
    let distinct: std::collections::BTreeSet<u32> = lv.iter().copied().collect();
    assert!(distinct.len() > 90, "uniform levels cover 0..=K");
}

#[test]
fn mode_levels_are_the_samplers_noise_matrices() {
    let c = config();
    let (k, m, t, b) = (c.levels as u32, 2, 5, 4000);
    // mode_rate 0 draws exactly what sample_levels draws.
    let (mut a, mut z) = (vec![0u32; 64 * t * m], vec![0u32; 64 * t * m]);
    sample_window_levels(&mut Rng::new(3), &c, t, 0.5, 0.0, &[], &mut a).unwrap();
    sample_levels(&mut Rng::new(3), c.levels, m, t, 0.5, &mut z);
    assert_eq!(a, z);

    let mut lv = vec![u32::MAX; b * t * m];
    sample_window_levels(&mut Rng::new(11), &c, t, 0.5, 1.0, &[], &mut lv).unwrap();
    let mut seen = [0usize; 5];
    let (mut missing, mut policy_checked) = (0usize, 0usize);
    for w in lv.chunks(t * m) {
        let noisy: std::collections::BTreeSet<u32> =
            w.iter().copied().filter(|&l| l != 0 && l != k).collect();
        assert!(noisy.len() <= 1, "targets share one level: {w:?}");
        let s = noisy.into_iter().next();
        let obs_missing = (0..t).all(|r| w[r * m] == k);
        missing += obs_missing as usize;
        // The window must be some mode's plan, with the observation column
        // possibly all discarded and, in policy mode, the last past action a target.
        let matches = |mode: Mode, h: usize| {
            let plan = ModeSpec::new(mode, h, t - h).plan(&c).unwrap();
            (0..t * m).all(|i| {
                let (r, col) = (i / m, i % m);
                let mut blk = plan.block[i];
                if mode == Mode::Policy && col == 1 && r == h - 1 {
                    blk = Block::Target;
                }
                let want = match blk {
                    Block::Condition => 0,
                    Block::Discard => k,
                    Block::Target => s.unwrap_or(k),
                };
                w[i] == want || (col == 0 && obs_missing)
            })
        };
        let hit: Vec<usize> = (0..5)
            .filter(|&i| (1..t).any(|h| matches(Mode::ALL[i], h)))
            .collect();
        assert!(!hit.is_empty(), "not a mode's noise matrix: {w:?}");
        for &i in &hit {
            seen[i] += 1;
        }
        // Policy by hand (SPEC §4 table): past observations clean, future ones
        // discarded; past actions clean except the current one, future actions targets.
        if !obs_missing
            && s.is_some_and(|s| s != k)
            && w[0] == 0
            && w[(t - 1) * m] == k
            && w[(t - 1) * m + 1] != 0
        {
            let h = (0..t).take_while(|&r| w[r * m] == 0).count();
            for r in 0..t {
                assert_eq!(w[r * m], if r < h { 0 } else { k });
                let want_act = if r + 1 < h { 0 } else { s.unwrap() };
                assert_eq!(
                    w[r * m + 1],
                    want_act,
                    "policy action at step {r}, h {h}: {w:?}"
                );
            }
            policy_checked += 1;
        }
    }
    for (i, &n) in seen.iter().enumerate() {
        assert!(n > b / 10, "mode {:?} drawn {n} times of {b}", Mode::ALL[i]);
    }
    assert!(policy_checked > b / 20);
    let rate = missing as f64 / b as f64;
    // Missing on purpose, or discarded by a mode's own plan: at least MISSING_RATE.
    assert!(
        rate >= MISSING_RATE - 0.02,
        "observations missing in {rate} of windows"
    );
}

/// Mode windows restricted to the policy are every one the policy's plan:
/// no future observation ever clean or a target, no window without a target
/// action, every history length drawn.
#[test]
fn mode_windows_can_be_restricted_to_the_policy() {
    let c = config();
    let (k, m, t, b) = (c.levels as u32, 2, 5, 2000);
    let mut lv = vec![u32::MAX; b * t * m];
    let seed = fresh_seed("policy windows");
    sample_window_levels(
        &mut Rng::new(seed),
        &c,
        t,
        0.5,
        1.0,
        &[Mode::Policy],
        &mut lv,
    )
    .unwrap();
    let mut histories = std::collections::BTreeSet::new();
    for w in lv.chunks(t * m) {
        let shared = w[t * m - 1];
        assert!(
            (1..=k).contains(&shared),
            "the last action is a target: {w:?}"
        );
        let obs_missing = (0..t).all(|r| w[r * m] == k);
        let h = if obs_missing {
            (0..t).take_while(|&r| w[r * m + 1] == 0).count() + 1
        } else {
            (0..t).take_while(|&r| w[r * m] == 0).count()
        };
        histories.insert(h);
        for r in 0..t {
            if !obs_missing {
                assert_eq!(w[r * m], if r < h { 0 } else { k }, "{w:?}");
            }
            let want = if r + 1 < h { 0 } else { shared };
            assert_eq!(w[r * m + 1], want, "action at step {r}, history {h}: {w:?}");
        }
    }
    assert_eq!(histories.len(), t - 1, "{histories:?}");
    // The names round-trip through a saved training config.
    let tc = TrainConfig {
        modes: vec![Mode::Policy, Mode::WorldAction],
        ..TrainConfig::default()
    };
    let text = serde_json::to_string(&tc).unwrap();
    assert!(
        text.contains(r#""modes":["policy","world-action"]"#),
        "{text}"
    );
    assert_eq!(serde_json::from_str::<TrainConfig>(&text).unwrap(), tc);
    let plain = serde_json::to_string(&TrainConfig::default()).unwrap();
    assert!(!plain.contains("modes"), "{plain}");
}

fn setup(seed: u64) -> (Denoiser, Vec<f32>, [usize; 3], TrainConfig) {
    let model = Denoiser::init(config(), 3).unwrap();
    let shape = [20, 5, 5];
    let windows = Rng::new(9).normals(shape.iter().product());
    let tc = TrainConfig {
        batch: 4,
        total_steps: 20,
        warmup_steps: 3,
        seed,
        ..TrainConfig::default()
    };
    (model, windows, shape, tc)
}

fn run(seed: u64, steps: u64) -> (Vec<f32>, Vec<f32>) {
    let (model, windows, shape, tc) = setup(seed);
    let mut t = Trainer::new(model, windows, shape, tc).unwrap();
    let mut losses = Vec::new();
    t.train(steps, |s| losses.push(s.loss)).unwrap();
    assert_eq!(t.step_count(), steps);
    (t.model().params.clone(), losses)
}

#[test]
fn training_is_deterministic() {
    let (a, la) = run(1, 6);
    let (b, lb) = run(1, 6);
    assert_eq!(a, b);
    assert_eq!(la, lb);
    let (c, _) = run(2, 6);
    assert_ne!(a, c, "another seed draws other batches");
    let (init, _, _, _) = setup(1);
    assert_ne!(a, init.params, "training changed the weights");
}

#[test]
fn resume_continues_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("forcing-train-resume-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("state.safetensors");
    let (model, windows, shape, tc) = setup(4);
    let mut straight = Trainer::new(model.clone(), windows.clone(), shape, tc.clone()).unwrap();
    let mut all = Vec::new();
    straight.train(8, |s| all.push(*s)).unwrap();

    let mut first = Trainer::new(model, windows.clone(), shape, tc).unwrap();
    let mut halves = Vec::new();
    first.train(4, |s| halves.push(*s)).unwrap();
    first.save(&path).unwrap();
    drop(first);
    let mut second = Trainer::resume(&path, windows.clone(), shape).unwrap();
    assert_eq!(second.step_count(), 4);
    second.train(4, |s| halves.push(*s)).unwrap();
    assert_eq!(
        all, halves,
        "losses, norms and learning rates of every step"
    );
    assert_eq!(straight.model().params, second.model().params);
    assert_eq!(straight.ema_model().params, second.ema_model().params);
    assert_ne!(
        straight.ema_model().params,
        straight.model().params,
        "the EMA lags the weights"
    );

    // Resuming on data of another shape is refused with one line.
    let err = Trainer::resume(&path, windows[..windows.len() - 25].to_vec(), [19, 5, 5])
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("shape") && !err.contains('\n'), "{err}");
    // A denoiser checkpoint is not a training state.
    let ck = dir.join("model.safetensors");
    forcing::checkpoint::save(&straight.ema_model(), &ck).unwrap();
    let err = Trainer::resume(&ck, windows, shape)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("not a training state"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_is_refused_with_one_line() {
    let (model, windows, shape, tc) = setup(1);
    let cases: Vec<(Vec<f32>, [usize; 3], TrainConfig, &str)> = vec![
        (windows.clone(), [20, 5, 4], tc.clone(), "features"),
        (windows.clone(), [20, 7, 5], tc.clone(), "max_len"),
        (windows[1..].to_vec(), shape, tc.clone(), "N·T·D"),
        (
            {
                let mut w = windows.clone();
                w[7] = f32::NAN;
                w
            },
            shape,
            tc.clone(),
            "not finite",
        ),
        (
            windows.clone(),
            shape,
            TrainConfig {
                lr: -1.0,
                ..tc.clone()
            },
            "lr",
        ),
        (
            windows.clone(),
            shape,
            TrainConfig {
                batch: 0,
                ..tc.clone()
            },
            "batch",
        ),
    ];
    for (w, s, c, needle) in cases {
        let err = Trainer::new(model.clone(), w, s, c)
            .err()
            .expect("refused")
            .to_string();
        assert!(
            err.contains(needle) && !err.contains('\n'),
            "expected '{needle}' in: {err}"
        );
    }
}
