//! The composed FDP model (SPEC §8) on the GPU against `CpuFdp`: one forward
//! on random tiny models with a nonzero residual (fresh seeds, outputs
//! poisoned), whole sampling calls and anomaly sweeps, the zero-init
//! identity with the base on the GPU, and the CLI commands with an `fdp/1`
//! file on `--device gpu`. Sampling uses fixed seeds, for the reason given
//! in `gpu_engine.rs` (an `epsilon` sample divides by sqrt(ᾱ(K)) at its
//! first step).

mod common;
mod fdp_common;
mod gpu_common;

use fdp_common::random_fdp;
use forcing::anomaly::{AnomalyOptions, Scoring};
use forcing::backend::{Engine, Forward};
use forcing::config::{Config, Modality, Prediction, Role};
use forcing::device::{self, DeviceChoice};
use forcing::fdp::{apply_base_view, format, AnyModel, CpuFdp, Fdp};
use forcing::gpu::GpuDenoiser;
use forcing::level::{Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::sampler::SampleOptions;
use gpu_common::{assert_close, gpu, randn, tiny_config, POISON};
use std::path::Path;
use std::process::Command;

const TOL: f32 = 1e-4;

/// A random config (`common::random_config`) with at least two modalities,
/// so one can be hidden.
fn config(rng: &mut Rng, p: Prediction) -> Config {
    let mut c = common::random_config(rng, p);
    if c.modalities.len() < 2 {
        c.modalities.push(Modality {
            name: "extra".into(),
            dim: 1 + rng.below(4) as usize,
            role: Role::Observation,
            relative_to: None,
            relative_axes: Default::default(),
            bounds: None,
            image: None,
        });
    }
    c
}

/// An FDP model whose every residual value (trunk, LayerNorms, positions,
/// `Z_i`) is moved well off its init, so the residual path matters.
fn strong_fdp(base: Denoiser, rng: &mut Rng) -> Fdp {
    let mut f = random_fdp(base, rng, true);
    for v in &mut f.params {
        *v += (0.3 * rng.normal()) as f32;
    }
    f
}

fn levels(rng: &mut Rng, c: &Config, batch: usize, steps: usize) -> Vec<u32> {
    (0..batch * steps * c.n_modalities())
        .map(|_| rng.below(c.levels as u64 + 1) as u32)
        .collect()
}

#[test]
fn gpu_fdp_forward_matches_cpu() {
    let Some(g) = gpu("gpu_fdp_forward_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(gpu_common::fresh_seed("gpu_fdp_forward_matches_cpu"));
    for _ in 0..4 {
        let p = [
            Prediction::Epsilon,
            Prediction::VPrediction,
            Prediction::Sample,
        ][rng.below(3) as usize];
        let c = config(&mut rng, p);
        let base = common::random_model(c.clone(), rng.next_u64());
        let fdp = strong_fdp(base, &mut rng);
        let mut gpu = GpuDenoiser::new_fdp(fdp.clone(), g.clone()).unwrap();
        let layers = c.n_layers;
        // Two embeddings of two dispatches, per block both trunks' blocks
        // and Z_i, the head with the DDIM step.
        assert_eq!(gpu.dispatches_per_step(), 2 * 2 + 9 * layers + 1);
        let mut cpu = CpuFdp::new(fdp);
        let (batch, steps) = (
            1 + rng.below(3) as usize,
            1 + rng.below(c.max_len as u64) as usize,
        );
        let x = randn(&mut rng, batch * steps * c.feature_dim(), 1.0);
        let lv = levels(&mut rng, &c, batch, steps);
        let mut want = vec![0.0; x.len()];
        cpu.forward(&x, &lv, batch, steps, &mut want).unwrap();
        let mut got = vec![POISON; x.len()];
        gpu.forward(&x, &lv, batch, steps, &mut got).unwrap();
        assert_close(&format!("fdp forward B{batch} T{steps}"), &got, &want, TOL);
        // The pooled plan again gives the same output.
        let mut again = vec![POISON; x.len()];
        gpu.forward(&x, &lv, batch, steps, &mut again).unwrap();
        assert_eq!(again, got, "a repeated call differs");
    }
}

/// With every `Z_i` zero the GPU's composed forward is the GPU base on the
/// base view bit for bit: the base dispatches are the plain denoiser's and
/// each `Z_i` adds exact zeros. The residual itself is not zero.
#[test]
fn gpu_fdp_equals_its_base_at_init() {
    let Some(g) = gpu("gpu_fdp_equals_its_base_at_init") else {
        return;
    };
    let mut rng = Rng::new(gpu_common::fresh_seed("gpu_fdp_equals_its_base_at_init"));
    for _ in 0..3 {
        let c = config(&mut rng, Prediction::VPrediction);
        let base = common::random_model(c.clone(), rng.next_u64());
        let fdp = random_fdp(base.clone(), &mut rng, false);
        assert!(fdp.params.iter().any(|&v| v != 0.0));
        let hidden = fdp.hidden.clone();
        let mut composed = GpuDenoiser::new_fdp(fdp, g.clone()).unwrap();
        let mut plain = GpuDenoiser::new(base.clone(), g.clone()).unwrap();
        let (batch, steps) = (
            1 + rng.below(3) as usize,
            1 + rng.below(c.max_len as u64) as usize,
        );
        let x = randn(&mut rng, batch * steps * c.feature_dim(), 1.0);
        let lv = levels(&mut rng, &c, batch, steps);
        let mut got = vec![POISON; x.len()];
        composed.forward(&x, &lv, batch, steps, &mut got).unwrap();
        let (mut xb, mut lb) = (x.clone(), lv.clone());
        apply_base_view(&c, &hidden, &mut xb, &mut lb);
        let mut want = vec![POISON; x.len()];
        plain.forward(&xb, &lb, batch, steps, &mut want).unwrap();
        assert_eq!(got, want, "the composed output differs from the base");
        // And both agree with the CPU base.
        let mut cpu = vec![0.0; x.len()];
        forcing::cpu::CpuDenoiser::new(base)
            .forward(&xb, &lb, batch, steps, &mut cpu)
            .unwrap();
        assert_close("base at init vs CPU", &got, &cpu, TOL);
    }
}

/// CPU and GPU engines of one FDP model over `tiny_config` (with windows up
/// to the bench's T = 10), hiding `priv`.
fn pair(g: &std::sync::Arc<forcing::gpu::Gpu>, p: Prediction, seed: u64) -> (CpuFdp, GpuDenoiser) {
    let mut rng = Rng::new(seed);
    let cfg = Config {
        max_len: 10,
        ..tiny_config(Some(p))
    };
    let base = common::random_model(cfg, seed);
    let mut fdp = Fdp::init(
        base,
        &["priv".to_string()],
        forcing::fdp::ResidualConfig {
            d_model: 12,
            n_heads: 3,
            mlp_ratio: 2.0,
        },
        seed + 1,
    )
    .unwrap();
    for v in &mut fdp.params {
        *v += (0.3 * rng.normal()) as f32;
    }
    (
        CpuFdp::new(fdp.clone()),
        GpuDenoiser::new_fdp(fdp, g.clone()).unwrap(),
    )
}

#[test]
fn gpu_fdp_sample_and_anomaly_match_cpu() {
    let Some(g) = gpu("gpu_fdp_sample_and_anomaly_match_cpu") else {
        return;
    };
    for (pi, p) in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ]
    .into_iter()
    .enumerate()
    {
        let (mut cpu, mut gpu) = pair(&g, p, 100 + pi as u64);
        let cfg = cpu.model().config.clone();
        let mut spec = ModeSpec::new(Mode::Policy, 2, 3);
        spec.targets.push("obs".into());
        let blocks = spec.plan(&cfg).unwrap().repeat(2);
        let mut rng = Rng::new(110 + pi as u64);
        let x = randn(&mut rng, 2 * spec.steps() * cfg.feature_dim(), 1.0);
        for (eta, clip) in [(0.0, Some(5.0)), (1.0, None)] {
            let mut opts = SampleOptions::defaults(p, 6);
            opts.eta = eta;
            opts.clip = clip;
            opts.seed = 7;
            let want = cpu.sample(&x, &blocks, None, &opts).unwrap();
            let got = gpu.sample(&x, &blocks, None, &opts).unwrap();
            assert_close(&format!("fdp sample {p:?} eta {eta}"), &got, &want, TOL);
        }
        let (batch, steps) = (2, 3);
        let x = randn(&mut rng, batch * steps * cfg.feature_dim(), 1.0);
        for scoring in [Scoring::Sweep, Scoring::Global] {
            let opts = AnomalyOptions {
                levels: vec![2, 80, 500],
                scoring,
                samples: 2,
                seed: 9,
            };
            let want = cpu.anomaly(&x, batch, steps, None, &opts).unwrap();
            let got = gpu.anomaly(&x, batch, steps, None, &opts).unwrap();
            let what = format!("fdp anomaly {p:?} {scoring:?}");
            assert_close(&what, &got.score, &want.score, TOL);
            assert_eq!(got.argmax, want.argmax, "{what}: argmax");
        }
    }
}

#[test]
fn gpu_fdp_device_choice_and_bad_input() {
    let Some(g) = gpu("gpu_fdp_device_choice_and_bad_input") else {
        return;
    };
    let (_, mut gpu) = pair(&g, Prediction::VPrediction, 120);
    let cfg = gpu.model().config.clone();
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let e = gpu
        .forward(
            &vec![0.0; dx],
            &vec![cfg.levels as u32 + 1; m],
            1,
            1,
            &mut vec![0.0; dx],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside") && !e.contains('\n'), "{e}");
    let e = gpu
        .forward(
            &vec![0.0; dx],
            &vec![0; 2 * m],
            1,
            2,
            &mut vec![0.0; 2 * dx],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("x has"), "{e}");
    let (cpu, _) = pair(&g, Prediction::VPrediction, 120);
    let any = AnyModel::Fdp(cpu.into_model());
    let engine = device::open_any(any.clone(), DeviceChoice::Gpu).unwrap();
    assert_eq!(engine.device_name(), g.name());
    if g.is_software() && !forcing::gpu::software_allowed_by_env() {
        let engine = device::open_any(any, DeviceChoice::Auto).unwrap();
        assert!(
            engine.device_name().starts_with("cpu"),
            "{}",
            engine.device_name()
        );
    }
}

fn forcing(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args(args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{args:?}: {err}");
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `eval`, `sample`, `anomaly` and `bench` with an `fdp/1` file on
/// `--device gpu`: the outputs match `--device cpu`.
#[test]
fn gpu_fdp_through_the_cli() {
    let Some(g) = gpu("gpu_fdp_through_the_cli") else {
        return;
    };
    let d = common::Scratch::new("gpu-fdp");
    let (cpu, _) = pair(&g, Prediction::VPrediction, 130);
    let fdp = cpu.into_model();
    let cfg = fdp.base.config.clone();
    let ck = d.join("fdp.safetensors");
    format::save(&fdp, &ck).unwrap();
    let (b, t) = (2, 4);
    let mut rng = Rng::new(131);
    let x = randn(&mut rng, b * t * cfg.feature_dim(), 1.0);
    let lv: Vec<i32> = levels(&mut rng, &cfg, b, t)
        .iter()
        .map(|&l| l as i32)
        .collect();
    let input = d.join("in.safetensors");
    let x_only = d.join("x.safetensors");
    let x_tensor = || {
        (
            "x".to_string(),
            vec![b, t, cfg.feature_dim()],
            forcing::tensors::Out::F32(&x),
        )
    };
    let lv_tensor = (
        "levels".to_string(),
        vec![b, t, cfg.n_modalities()],
        forcing::tensors::Out::I32(&lv),
    );
    forcing::tensors::write(&input, &[x_tensor(), lv_tensor], None).unwrap();
    forcing::tensors::write(&x_only, &[x_tensor()], None).unwrap();
    let read = |path: &Path, name: &str| -> Vec<f32> {
        let mut f = forcing::tensors::TensorFile::read(path).unwrap();
        f.take_f32(name, &[None, None, None]).unwrap().1
    };
    let mut outs = Vec::new();
    for dev in ["cpu", "gpu"] {
        let (e, sm, an) = (
            d.join(format!("eval-{dev}.safetensors")),
            d.join(format!("sample-{dev}.safetensors")),
            d.join(format!("anomaly-{dev}.safetensors")),
        );
        let ckp = s(&ck);
        forcing(&[
            "eval",
            "--checkpoint",
            ckp,
            "--input",
            s(&input),
            "--output",
            s(&e),
            "--device",
            dev,
        ]);
        forcing(&[
            "sample",
            "--checkpoint",
            ckp,
            "--input",
            s(&input),
            "--mode",
            "policy",
            "--history",
            "1",
            "--future",
            "3",
            "--steps",
            "4",
            "--output",
            s(&sm),
            "--device",
            dev,
        ]);
        forcing(&[
            "anomaly",
            "--checkpoint",
            ckp,
            "--input",
            s(&x_only),
            "--levels",
            "20,300",
            "--output",
            s(&an),
            "--device",
            dev,
        ]);
        outs.push((read(&e, "output"), read(&sm, "x"), read(&an, "score")));
    }
    assert_close("cli eval", &outs[1].0, &outs[0].0, TOL);
    assert_close("cli sample", &outs[1].1, &outs[0].1, TOL);
    assert_close("cli anomaly", &outs[1].2, &outs[0].2, TOL);
    let table = forcing(&[
        "bench",
        "--checkpoint",
        s(&ck),
        "--device",
        "gpu",
        "--batches",
        "1",
        "--steps",
        "2",
        "--repeats",
        "1",
    ]);
    assert!(table.contains("gpu    fdp.safetensors"), "{table}");
}
