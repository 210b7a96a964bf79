//! Residual training (SPEC §8): gradients against central differences of
//! the naive f64 model, the composed training forward equal to the base's
//! before the first update, the base bit-identical after training, resume,
//! a falling loss; and the `hide` option of the base trainer.

mod common;
mod fdp_common;

use fdp_common::{random_fdp, RefFdp};
use forcing::config::{Config, Modality, Prediction, Role};
use forcing::cpu::ops::level_embedding_table;
use forcing::fdp::train::{loss_and_grad, ComposedNet, Workspace};
use forcing::fdp::{format, FdpTrainer, ResidualConfig};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::train::objective::noise_batch;
use forcing::train::{Net, TrainConfig, Trainer};

fn config(p: Prediction) -> Config {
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
        modalities: vec![
            m("prop", 2, Role::Observation),
            m("pc", 3, Role::Observation),
            m("act", 2, Role::Action),
        ],
        d_model: 8,
        n_layers: 2,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 4,
        max_len: 6,
        levels: 100,
        prediction: Some(p),
        fusion: None,
        extra: Default::default(),
    }
}

fn residual() -> ResidualConfig {
    ResidualConfig {
        d_model: 6,
        n_heads: 3,
        mlp_ratio: 2.0,
    }
}

fn hidden() -> Vec<String> {
    vec!["pc".to_string()]
}

#[test]
fn residual_gradients_match_central_differences() {
    for (k, p) in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ]
    .into_iter()
    .enumerate()
    {
        let mut rng = Rng::new(20 + k as u64);
        let base = common::random_model(config(p), 7 + k as u64);
        let mut fdp = random_fdp(base, &mut rng, true);
        // O(1) perturbations of every residual weight, so no path is
        // degenerate (the Z_i are random from `random_fdp`).
        for v in fdp.params.iter_mut() {
            *v += (0.2 * rng.normal()) as f32;
        }
        let c = fdp.base.config.clone();
        let (batch, steps) = (2, 3);
        let n = batch * steps * c.feature_dim();
        let x0 = rng.normals(n);
        let noise = rng.normals(n);
        let levels: Vec<u32> = (0..batch * steps * 3)
            .map(|i| {
                if i % 4 == 1 {
                    0
                } else {
                    1 + rng.below(99) as u32
                }
            })
            .collect();
        let mut x = vec![0.0f32; n];
        noise_batch(&c, &fdp.base.schedule, &x0, &noise, &levels, &mut x);
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        let mut ws = Workspace::new(&fdp, batch, steps);
        let mut grads = vec![0.0f32; fdp.params.len()];
        let mut d_out = vec![0.0f32; n];
        let loss = loss_and_grad(
            &fdp, &table, &mut ws, &x, &levels, &x0, &noise, &mut d_out, &mut grads,
        );

        let mut reference = RefFdp::from_bytes(&format::to_bytes(&fdp).unwrap());
        let w64 = |v: &[f32]| v.iter().map(|&a| a as f64).collect::<Vec<f64>>();
        let (x64, x064, n64) = (w64(&x), w64(&x0), w64(&noise));
        let abar = fdp.base.schedule.abar.clone();
        let want = reference.loss(&x64, &levels, &x064, &n64, steps, &abar);
        assert!(
            ((loss as f64) - want).abs() < 1e-5 * want,
            "{p:?}: loss {loss} vs {want}"
        );
        let h = 1e-5;
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for slot in &fdp.layout.tensors {
            for j in 0..slot.len() {
                let orig = reference.t[&slot.name][j];
                reference.t.get_mut(&slot.name).unwrap()[j] = orig + h;
                let up = reference.loss(&x64, &levels, &x064, &n64, steps, &abar);
                reference.t.get_mut(&slot.name).unwrap()[j] = orig - h;
                let down = reference.loss(&x64, &levels, &x064, &n64, steps, &abar);
                reference.t.get_mut(&slot.name).unwrap()[j] = orig;
                let fd = (up - down) / (2.0 * h);
                let g = grads[slot.offset + j] as f64;
                num += (g - fd).powi(2);
                den += fd.powi(2);
            }
        }
        let rel = (num / den).sqrt();
        assert!(
            rel < 1e-3,
            "{p:?}: residual gradient relative error {rel:e}"
        );
        // The base got no gradient buffer at all; its weights are untouched.
        assert_eq!(grads.len(), fdp.layout.len);
    }
}

fn windows(rng: &mut Rng, n: usize, t: usize) -> Vec<f32> {
    // act = a fixed function of pc (hidden from the base) plus a little
    // noise: only the residual can explain it.
    let mut w = Vec::with_capacity(n * t * 7);
    for _ in 0..n * t {
        let prop = [rng.normal() as f32, rng.normal() as f32];
        let pc = [
            rng.normal() as f32,
            rng.normal() as f32,
            rng.normal() as f32,
        ];
        let act = [
            pc[0] - 0.5 * pc[1] + 0.1 * rng.normal() as f32,
            pc[2] + 0.3 * prop[0],
        ];
        w.extend(prop);
        w.extend(pc);
        w.extend(act);
    }
    w
}

fn train_config(seed: u64) -> TrainConfig {
    TrainConfig {
        batch: 8,
        total_steps: 200,
        lr: 3e-3,
        warmup_steps: 10,
        seed,
        ..TrainConfig::default()
    }
}

#[test]
fn composed_equals_base_before_the_first_update_and_base_stays_frozen() {
    let mut rng = Rng::new(5);
    let (n, t) = (32, 4);
    let data = windows(&mut rng, n, t);
    let base = common::random_model(config(Prediction::VPrediction), 3);
    let before = base.clone();
    let mut tr = FdpTrainer::new(
        base,
        &hidden(),
        residual(),
        data.clone(),
        [n, t, 7],
        train_config(1),
    )
    .unwrap();
    assert_eq!(tr.config().hide, hidden());

    // The training forward at init vs the base's training forward on the
    // base view: same ops, same order, Z_i adds exact zeros → bit-exact.
    let fdp = tr.model().clone();
    let c = fdp.base.config.clone();
    let table = level_embedding_table(c.levels, c.level_embed_dim);
    let (batch, steps) = (3, t);
    let x = rng.normals(batch * steps * 7);
    let levels: Vec<u32> = (0..batch * steps * 3)
        .map(|_| rng.below(101) as u32)
        .collect();
    let mut ws = Workspace::new(&fdp, batch, steps);
    ComposedNet {
        model: &fdp,
        table: &table,
    }
    .forward(&mut ws, &x, &levels);
    let (mut xb, mut lb) = (x.clone(), levels.clone());
    forcing::fdp::apply_base_view(&c, &fdp.hidden, &mut xb, &mut lb);
    let mut bws = forcing::train::Workspace::new(&c, batch, steps);
    Net::of(&fdp.base, &table).forward(&mut bws, &xb, &lb);
    assert_eq!(ws.out, bws.out);

    let mut losses = Vec::new();
    tr.train(60, |s| losses.push(s.loss)).unwrap();
    assert_eq!(
        tr.model().base.params,
        before.params,
        "base weights changed"
    );
    assert_eq!(tr.model().base.stats, before.stats);
    assert_eq!(tr.ema_model().base.params, before.params);
    assert!(tr
        .model()
        .params
        .iter()
        .zip(&fdp.params)
        .any(|(a, b)| a != b));
}

#[test]
fn residual_training_lowers_the_loss_and_resumes_bit_for_bit() {
    let mut rng = Rng::new(8);
    let (n, t) = (64, 4);
    let data = windows(&mut rng, n, t);
    // A base trained blind to pc first, so the residual has exactly the
    // pc-dependent part of act left to learn.
    let base = {
        let model = Denoiser::init(config(Prediction::VPrediction), 4).unwrap();
        let tc = TrainConfig {
            hide: hidden(),
            ..train_config(3)
        };
        let mut tr = Trainer::new(model, data.clone(), [n, t, 7], tc).unwrap();
        tr.train(200, |_| {}).unwrap();
        tr.model().clone()
    };
    let tc = TrainConfig {
        batch: 16,
        lr: 1e-2,
        ..train_config(2)
    };
    let mut tr = FdpTrainer::new(
        base.clone(),
        &hidden(),
        residual(),
        data.clone(),
        [n, t, 7],
        tc.clone(),
    )
    .unwrap();
    // One fixed policy-like batch (prop and pc clean, act noisy), scored
    // before training (the composed model is the base then) and after: the
    // loss is on act alone, which the base cannot explain without pc.
    let fixed = |tr: &FdpTrainer| {
        let m = tr.model();
        let c = &m.base.config;
        let mut r = Rng::new(77);
        let (batch, nf) = (32, 32 * t * 7);
        let x0 = data[..nf].to_vec();
        let noise = r.normals(nf);
        let levels: Vec<u32> = (0..batch * t * 3)
            .map(|i| {
                if i % 3 == 2 {
                    1 + r.below(100) as u32
                } else {
                    0
                }
            })
            .collect();
        let mut x = vec![0.0f32; nf];
        noise_batch(c, &m.base.schedule, &x0, &noise, &levels, &mut x);
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        let mut ws = Workspace::new(m, batch, t);
        let (mut d_out, mut g) = (vec![0.0f32; nf], vec![0.0f32; m.params.len()]);
        loss_and_grad(
            m, &table, &mut ws, &x, &levels, &x0, &noise, &mut d_out, &mut g,
        )
    };
    let before = fixed(&tr);
    tr.train(300, |_| {}).unwrap();
    let after = fixed(&tr);
    assert!(after < 0.7 * before, "fixed-batch loss {before} → {after}");
    let mut a = FdpTrainer::new(
        base.clone(),
        &hidden(),
        residual(),
        data.clone(),
        [n, t, 7],
        tc.clone(),
    )
    .unwrap();
    a.train(5, |_| {}).unwrap();
    let d = common::Scratch::new("fdp-state");
    let path = d.join("state.safetensors");
    a.save(&path).unwrap();
    let mut la = Vec::new();
    a.train(4, |s| la.push(s.loss)).unwrap();
    let mut b = FdpTrainer::resume(&path, data.clone(), [n, t, 7]).unwrap();
    let mut lb = Vec::new();
    b.train(4, |s| lb.push(s.loss)).unwrap();
    assert_eq!(la, lb);
    assert_eq!(a.model().params, b.model().params);
    assert_eq!(a.ema_model().params, b.ema_model().params);
    assert_eq!(b.model().base.params, base.params);

    let err = FdpTrainer::new(
        base.clone(),
        &hidden(),
        residual(),
        data.clone(),
        [n, t, 7],
        TrainConfig {
            hide: vec!["prop".into()],
            ..tc.clone()
        },
    )
    .err()
    .expect("refused")
    .to_string();
    assert!(err.contains("hide") && !err.contains('\n'), "{err}");
    let err = FdpTrainer::new(base, &["nope".to_string()], residual(), data, [n, t, 7], tc)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("unknown modality 'nope'"), "{err}");
}

/// A base trained with `hide` never sees the hidden modality: windows that
/// differ only there give bit-identical weights. Without `hide` they differ.
#[test]
fn hide_trains_a_base_blind_to_the_hidden_modalities() {
    let mut rng = Rng::new(9);
    let (n, t) = (16, 4);
    let data = windows(&mut rng, n, t);
    let mut other = data.clone();
    for row in other.chunks_mut(7) {
        for v in &mut row[2..5] {
            *v = rng.normal() as f32 * 3.0;
        }
    }
    let run = |w: Vec<f32>, hide: Vec<String>| {
        let model = Denoiser::init(config(Prediction::Epsilon), 1).unwrap();
        let tc = TrainConfig {
            hide,
            ..train_config(4)
        };
        let mut tr = Trainer::new(model, w, [n, t, 7], tc).unwrap();
        tr.train(5, |_| {}).unwrap();
        tr.model().params.clone()
    };
    assert_eq!(run(data.clone(), hidden()), run(other.clone(), hidden()));
    assert_ne!(run(data.clone(), vec![]), run(other, vec![]));
    let model = Denoiser::init(config(Prediction::Epsilon), 1).unwrap();
    let tc = TrainConfig {
        hide: vec!["prop".into(), "pc".into(), "act".into()],
        ..train_config(4)
    };
    let err = Trainer::new(model, data, [n, t, 7], tc)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.starts_with("hide: every modality"), "{err}");
}
