//! DPPO (`forcing::dppo`): recorded chains against the sampler, the
//! surrogate's gradient against finite differences, advantages, and
//! lockstep rollouts against the streaming runtime.

mod common;

use common::*;
use forcing::config::{Config, Prediction};
use forcing::cpu::ops::level_embedding_table;
use forcing::cpu::CpuDenoiser;
use forcing::dppo::chain::{sample_chains, Steps};
use forcing::dppo::rollout::{rollouts, Episode, PLAN_STRIDE};
use forcing::dppo::update::{
    advantages, episode_return, plan_returns, split_surrogate, surrogate, Credit, Unit, UpdateStats,
};
use forcing::level::{Block, Blocks};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::runtime::{PolicyRuntime, RuntimeOptions};
use forcing::sampler::{sample, SampleOptions};
use forcing::train::{Net, Workspace};

fn opts(steps: usize, seed: u64) -> SampleOptions {
    SampleOptions {
        steps,
        eta: 1.0,
        min_sigma: 0.05,
        clip: None,
        seed,
    }
}

/// Policy-like windows: observations conditioned at t = 0, actions
/// targets, the rest discarded; a few random conditions dropped.
fn windows(rng: &mut Rng, c: &Config, n: usize, t_len: usize) -> Vec<(Vec<f32>, Blocks, u64)> {
    let m_count = c.n_modalities();
    (0..n)
        .map(|_| {
            let x = rng.normals(t_len * c.feature_dim());
            let mut b = Blocks::filled(1, t_len, m_count, Block::Discard);
            for t in 0..t_len {
                b.block[t * m_count + 1] = Block::Target;
            }
            for m in [0, 2] {
                if rng.uniform() < 0.8 {
                    b.block[m] = Block::Condition;
                }
            }
            (x, b, rng.next_u64())
        })
        .collect()
}

/// Each batched chain is the plan `sampler::sample` makes of its window
/// alone with the same options and seed.
#[test]
fn batched_chains_are_the_samplers_plans() {
    let mut rng = Rng::new(fresh_seed("dppo chains"));
    for prediction in [Prediction::VPrediction, Prediction::Sample] {
        let c = policy_config(prediction);
        let model = random_model(c.clone(), rng.next_u64());
        let steps_n = 2 + rng.below(5) as usize;
        let steps = Steps::new(&model.schedule, prediction, &opts(steps_n, 0)).unwrap();
        let t_len = 2 + rng.below(4) as usize;
        let w = windows(&mut rng, &c, 5, t_len);
        let mut cpu = CpuDenoiser::new(model.clone());
        let chains = sample_chains(&mut cpu, &w, &steps).unwrap();
        for ((x, blocks, seed), ch) in w.iter().zip(&chains) {
            let alone = sample(&mut cpu, x, blocks, None, &opts(steps_n, *seed)).unwrap();
            let err = rel_err(&ch.plan(), &alone);
            assert!(err < 1e-5, "{prediction:?}: batched plan off by {err}");
            assert_eq!(ch.logp.len(), steps_n);
            assert_eq!(ch.path.len(), (steps_n + 1) * ch.targets.len());
            // Conditions are fed as given.
            for (e, &b) in blocks.block.iter().enumerate() {
                if b == Block::Condition {
                    let span = c.span(e % 3);
                    let at = (e / 3) * c.feature_dim();
                    assert_eq!(
                        ch.x[at + span.start..at + span.end],
                        x[at + span.start..at + span.end]
                    );
                }
            }
        }
    }
}

/// Rollout-shaped episodes over random chains, one advantage each.
fn episodes(
    rng: &mut Rng,
    model: &Denoiser,
    steps: &Steps,
    t_len: usize,
) -> (Vec<Episode>, Vec<Vec<f32>>) {
    let mut cpu = CpuDenoiser::new(model.clone());
    let eps: Vec<Episode> = (0..3)
        .map(|_| {
            let w = windows(rng, &model.config, 2, t_len);
            Episode {
                scene: 0,
                success: false,
                steps: 4,
                chains: sample_chains(&mut cpu, &w, steps).unwrap(),
                planned_at: vec![0, 2],
                potential: vec![0.0; 5],
            }
        })
        .collect();
    let adv = eps
        .iter()
        .map(|e| e.chains.iter().map(|_| rng.normal() as f32).collect())
        .collect();
    (eps, adv)
}

fn units(eps: &[Episode], steps: usize) -> Vec<Unit> {
    let mut u = Vec::new();
    for (e, ep) in eps.iter().enumerate() {
        for p in 0..ep.chains.len() {
            u.extend((0..steps).map(|s| (e, p, s)));
        }
    }
    u
}

/// Random chains over a random model, ready for the surrogate.
struct Fixture {
    model: Denoiser,
    steps: Steps,
    eps: Vec<Episode>,
    adv: Vec<Vec<f32>>,
    mb: Vec<Unit>,
    table: Vec<f32>,
    ws: Workspace,
}

impl Fixture {
    fn new(rng: &mut Rng, ddim_steps: usize, t_len: usize) -> Fixture {
        let c = policy_config(Prediction::VPrediction);
        let model = random_model(c.clone(), rng.next_u64());
        let steps = Steps::new(
            &model.schedule,
            Prediction::VPrediction,
            &opts(ddim_steps, 0),
        )
        .unwrap();
        let (eps, adv) = episodes(rng, &model, &steps, t_len);
        let mb = units(&eps, steps.len());
        let ws = Workspace::new(&c, mb.len(), t_len);
        Fixture {
            table: level_embedding_table(c.levels, c.level_embed_dim),
            model,
            steps,
            eps,
            adv,
            mb,
            ws,
        }
    }

    /// The surrogate under `weights` (of the fixture's model) with PPO's ε = `clip`.
    fn surrogate(
        &mut self,
        weights: &Denoiser,
        clip: f32,
        grads: Option<&mut [f32]>,
    ) -> UpdateStats {
        let net = Net::of(weights, &self.table);
        surrogate(
            &net,
            &mut self.ws,
            &self.eps,
            &self.adv,
            &self.steps,
            clip,
            &self.mb,
            grads,
        )
    }
}

/// Under the weights that sampled them, every ratio is 1: the recomputed
/// likelihood (training forward) is the recorded one (inference forward).
#[test]
fn ratios_are_one_under_the_sampling_weights() {
    let mut rng = Rng::new(fresh_seed("dppo ratios"));
    let mut f = Fixture::new(&mut rng, 4, 4);
    let model = f.model.clone();
    let s = f.surrogate(&model, 0.1, None);
    assert!(
        s.approx_kl < 1e-8,
        "KL {} at the sampling weights",
        s.approx_kl
    );
    assert_eq!(s.clip_frac, 0.0);
    // With r = 1 the surrogate is −mean(A) over the units.
    let want = -f.mb.iter().map(|&(e, p, _)| f.adv[e][p]).sum::<f32>() / f.mb.len() as f32;
    assert!(
        (s.loss - want).abs() < 1e-4 * (1.0 + want.abs()),
        "{} vs {want}",
        s.loss
    );
}

/// The update splits each minibatch across threads (`train::split`): the
/// split surrogate, its statistics and its gradient are the whole
/// minibatch's, with the clip binding on some units and not others.
#[test]
fn a_split_minibatch_is_the_whole_minibatch() {
    let mut rng = Rng::new(fresh_seed("dppo split"));
    let mut f = Fixture::new(&mut rng, 3, 3);
    let mut tuned = f.model.clone();
    for p in &mut tuned.params {
        *p += 2e-3 * rng.normal() as f32;
    }
    let n = tuned.params.len();
    let mut whole_grads = vec![0.0f32; n];
    let whole = f.surrogate(&tuned, 0.05, Some(&mut whole_grads));
    assert!(
        whole.clip_frac > 0.0 && whole.clip_frac < 1.0,
        "the clip should bind on some units: {}",
        whole.clip_frac
    );
    let net = Net::of(&tuned, &f.table);
    let c = tuned.config.clone();
    let mut parts = forcing::train::split::parts(&c, n, f.mb.len(), 3, 3);
    for p in &mut parts {
        p.grads.fill(f32::NAN);
    }
    let mut grads = vec![0.0f32; n];
    let s = split_surrogate(
        &net, &mut parts, &f.eps, &f.adv, &f.steps, 0.05, &f.mb, &mut grads,
    );
    for (name, a, b) in [
        ("loss", s.loss, whole.loss),
        ("KL", s.approx_kl, whole.approx_kl),
        ("clip fraction", s.clip_frac, whole.clip_frac),
    ] {
        assert!(
            (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
            "{name}: {a} vs {b}"
        );
    }
    let scale = whole_grads.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    assert!(scale > 0.0);
    for (i, (a, b)) in grads.iter().zip(&whole_grads).enumerate() {
        assert!((a - b).abs() <= 1e-5 * scale, "gradient {i}: {a} vs {b}");
    }
}

/// The surrogate's gradient along random directions in weight space
/// matches central differences, at weights moved off the sampling ones so
/// ratios are not 1 (the clip is wide enough not to bind).
#[test]
fn surrogate_gradient_matches_finite_differences() {
    let mut rng = Rng::new(fresh_seed("dppo gradient"));
    let mut f = Fixture::new(&mut rng, 3, 3);
    let mut tuned = f.model.clone();
    for p in &mut tuned.params {
        *p += 7e-4 * rng.normal() as f32;
    }
    let mut grads = vec![0.0f32; tuned.params.len()];
    let at = f.surrogate(&tuned, 0.9, Some(&mut grads));
    assert!(
        at.approx_kl > 1e-6,
        "the moved weights left every ratio at 1"
    );
    assert_eq!(at.clip_frac, 0.0);
    let mut moved = tuned.clone();
    // The loss along `dir` at step `h`; None where the clip binds, since the
    // clipped objective has a kink there and differences across it mean
    // nothing.
    let mut loss_along = |dir: &[f32], h: f32| -> Option<f64> {
        for ((m, p), d) in moved.params.iter_mut().zip(&tuned.params).zip(dir) {
            *m = p + h * d;
        }
        let s = f.surrogate(&moved, 0.9, None);
        (s.clip_frac == 0.0).then_some(s.loss as f64)
    };
    // A random direction's derivative is about the gradient's norm; one
    // nearly orthogonal to the gradient leaves a derivative within the f32
    // noise of the differenced loss, hence the floor at 1% of that norm.
    let floor = 1e-2 * norm(&grads);
    let mut checked = 0;
    for _ in 0..30 {
        if checked == 3 {
            break;
        }
        let dir: Vec<f32> = (0..grads.len()).map(|_| rng.normal() as f32).collect();
        // With σ down to 0.05 the log-likelihood curves fast, so a plain
        // central difference carries an h² bias of several percent while a
        // smaller h drowns in f32 rounding; Richardson's extrapolation from
        // h and h/2 cancels the h² term.
        let h = 2e-4f32;
        let mut central = |h: f32| -> Option<f64> {
            Some((loss_along(&dir, h)? - loss_along(&dir, -h)?) / (2.0 * h as f64))
        };
        let (Some(half), Some(whole)) = (central(h / 2.0), central(h)) else {
            continue;
        };
        let fd = (4.0 * half - whole) / 3.0;
        let an: f64 = grads
            .iter()
            .zip(&dir)
            .map(|(g, d)| *g as f64 * *d as f64)
            .sum();
        assert!(
            (fd - an).abs() < 2e-2 * an.abs().max(fd.abs()) + floor,
            "directional derivative {an} vs finite differences {fd} (floor {floor})"
        );
        checked += 1;
    }
    assert_eq!(checked, 3, "the clip bound along most random directions");
}

fn ep(success: bool, steps: usize, planned_at: Vec<usize>, potential: Vec<f32>) -> Episode {
    Episode {
        scene: 0,
        success,
        steps,
        chains: vec![],
        planned_at,
        potential,
    }
}

#[test]
fn outcome_advantages_compare_rollouts_of_one_scene() {
    let plans = |n: usize| (0..n).map(|p| 2 * p).collect::<Vec<_>>();
    let flat = |steps: usize| vec![0.0f32; steps + 1];
    // Two scenes of three: one all alike, one with a fast, a slow and a failed rollout.
    let eps = vec![
        ep(true, 50, plans(25), flat(50)),
        ep(true, 50, plans(25), flat(50)),
        ep(true, 50, plans(25), flat(50)),
        ep(true, 40, plans(20), flat(40)),
        ep(true, 120, plans(60), flat(120)),
        ep(false, 200, plans(100), flat(200)),
    ];
    let adv = advantages(&eps, 3, Credit::Outcome, 200);
    assert!(adv[..3].iter().flatten().all(|&a| a == 0.0));
    // Plans that all three rollouts made carry one advantage per episode:
    // the return less the three's mean.
    for a in &adv[3..] {
        assert!(a[..20].iter().all(|&v| v == a[0]));
    }
    assert!(
        adv[3][0] > adv[4][0] && adv[4][0] > adv[5][0],
        "{:?}",
        [adv[3][0], adv[4][0], adv[5][0]]
    );
    // Later plans are compared among the rollouts that lasted that long.
    let r: Vec<f32> = eps[3..]
        .iter()
        .map(|e| episode_return(e.success, e.steps, 200))
        .collect();
    let d0 = r[0] - (r[0] + r[1] + r[2]) / 3.0;
    let d5 = r[2] - (r[1] + r[2]) / 2.0; // plan 25: only the two longer ones have it
    let ratio = adv[3][0] / adv[5][25];
    assert!(
        (ratio - d0 / d5).abs() < 1e-4 * ratio.abs(),
        "{ratio} vs {}",
        d0 / d5
    );
    let all: Vec<f32> = adv.iter().flatten().copied().collect();
    let rms = (all.iter().map(|a| a * a).sum::<f32>() / all.len() as f32).sqrt();
    assert!((rms - 1.0).abs() < 1e-4, "rms {rms}");
    assert_eq!(episode_return(false, 200, 200), -0.5);
}

/// The shaped return of a plan, by hand: the discounted rewards from its
/// first control step, each the potential's change less the time cost, and
/// the insertion's 1 at the end.
#[test]
fn shaped_returns_discount_what_follows_each_plan() {
    let e = ep(true, 3, vec![0, 2], vec![0.0, 0.1, 0.3, 1.5]);
    let (g, c) = (0.9f32, 0.5 / 200.0);
    let r2 = 1.5 - 0.3 - c + 1.0;
    let r1 = 0.3 - 0.1 - c;
    let r0 = 0.1 - c;
    let want = [r0 + g * (r1 + g * r2), r2];
    let got = plan_returns(&e, Credit::Shaped { gamma: g }, 200);
    for (a, b) in got.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    // A failure gets no insertion reward.
    let f = ep(false, 3, vec![0, 2], vec![0.0, 0.1, 0.3, 0.2]);
    let got = plan_returns(&f, Credit::Shaped { gamma: 1.0 }, 200);
    assert!((got[1] - (0.2 - 0.3 - c)).abs() < 1e-6, "{got:?}");
    assert_eq!(
        plan_returns(&f, Credit::Outcome, 200),
        vec![-0.5 * 3.0 / 200.0; 2]
    );
}

#[test]
fn a_chain_refuses_deterministic_or_clipped_steps() {
    let model = random_model(policy_config(Prediction::VPrediction), 3);
    let s = &model.schedule;
    let p = Prediction::VPrediction;
    let deterministic = SampleOptions {
        min_sigma: 0.0,
        ..opts(5, 0)
    };
    let e = Steps::new(s, p, &deterministic).unwrap_err().to_string();
    assert!(e.contains("σ = 0"), "{e}");
    let clipped = SampleOptions {
        clip: Some(5.0),
        ..opts(5, 0)
    };
    let e = Steps::new(s, p, &clipped).unwrap_err().to_string();
    assert!(e.contains("clip"), "{e}");
    let bad = SampleOptions {
        min_sigma: -1.0,
        ..opts(5, 0)
    };
    assert!(Steps::new(s, p, &bad).is_err());
}

/// Lockstep rollouts on the task with the shipped policy: every episode's
/// first plan is the one the streaming runtime makes with the same seed,
/// and the plans cover the steps taken.
#[test]
fn lockstep_rollouts_plan_as_the_streaming_runtime() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let model = forcing::checkpoint::load(&root.join("denoiser.safetensors")).unwrap();
    let tok = forcing::tokenizer::Tokenizer::load(&root.join("tokenizer.safetensors")).unwrap();
    let mut rng = Rng::new(fresh_seed("dppo rollouts"));
    let rt = RuntimeOptions {
        eta: 1.0,
        min_sigma: 0.05,
        steps: 4,
        seed: rng.next_u64(),
        ..RuntimeOptions::default()
    };
    let sim = forcing::task::sim::SimOptions {
        max_steps: 5,
        ..Default::default()
    };
    let p = model.config.prediction();
    let steps = Steps::new(&model.schedule, p, &opts(4, 0)).unwrap();
    let scenes = [rng.next_u64(), rng.next_u64()];
    let mut cpu = CpuDenoiser::new(model.clone());
    let eps = rollouts(
        &mut cpu,
        &model,
        &tok.clone().into(),
        &scenes,
        2,
        &rt,
        &sim,
        &steps,
    )
    .unwrap();
    assert_eq!(eps.len(), 4);
    for (e, ep) in eps.iter().enumerate() {
        assert_eq!(ep.scene, scenes[e / 2]);
        assert_eq!(ep.steps, 5);
        assert_eq!(ep.chains.len(), 3, "5 steps, 2 actions per plan");
        assert_eq!(ep.planned_at, vec![0, 2, 4]);
        assert_eq!(ep.potential.len(), 6);
    }
    // The two rollouts of a scene draw different plans.
    assert_ne!(eps[0].chains[0].path, eps[1].chains[0].path);
    // Episode 1's first plan, by the runtime alone (its seed: the run's plus one stride).
    let mut sim1 = forcing::task::sim::Simulator::new(sim.clone()).unwrap();
    let obs = sim1.reset(scenes[0]);
    let alone = RuntimeOptions {
        seed: rt.seed.wrapping_add(PLAN_STRIDE),
        ..rt.clone()
    };
    let mut runtime = PolicyRuntime::new(
        model.clone(),
        Some(tok),
        forcing::device::DeviceChoice::Cpu,
        alone,
    )
    .unwrap();
    let a = forcing::evaluate::policy_action(&mut runtime, &model.config, &obs).unwrap();
    let planned = eps[1].chains[0].plan();
    let span = model
        .config
        .span(model.config.modality_index("action").unwrap());
    let mut want = planned[span.clone()].to_vec();
    for ((v, m), s) in want
        .iter_mut()
        .zip(&model.stats.mean[span.clone()])
        .zip(&model.stats.std[span])
    {
        *v = *v * s + m;
    }
    assert!(rel_err(&a, &want) < 1e-4, "{a:?} vs {want:?}");
}

/// A tuned model's recorded sampler: the runtime plans with it by default,
/// it survives the checkpoint, and a malformed one is refused by name.
#[test]
fn a_recorded_sampler_sets_the_runtime_defaults() {
    let mut c = policy_config(Prediction::VPrediction);
    assert_eq!(RuntimeOptions::for_model(&c).unwrap().eta, 0.0);
    c.set_sampling(forcing::config::Sampling {
        eta: 1.0,
        min_sigma: 0.05,
    });
    let rt = RuntimeOptions::for_model(&c).unwrap();
    assert_eq!((rt.eta, rt.min_sigma), (1.0, 0.05));
    let model = random_model(c.clone(), 5);
    let back =
        forcing::checkpoint::from_bytes(&forcing::checkpoint::to_bytes(&model).unwrap(), "m")
            .unwrap();
    assert_eq!(back.config.sampling().unwrap(), c.sampling().unwrap());
    c.extra.insert(
        "sampling".into(),
        serde_json::json!({"eta": -1.0, "min_sigma": 0.0}),
    );
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("'sampling'"), "{e}");
    c.extra.insert("sampling".into(), serde_json::json!("fast"));
    assert!(c.validate().is_err());
}

fn norm(v: &[f32]) -> f64 {
    v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt()
}
