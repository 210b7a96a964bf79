//! A synthetic multimodal system with a known answer, shared by the learning
//! test and `examples/train_synthetic.rs`: observations `o_t ∈ R³` follow a
//! smooth random walk and actions are the fixed linear map `a_t = A·o_t`,
//! so inverse dynamics (actions from observations) has an exact solution.

use forcing::config::{Config, Modality, Prediction, Role};
use forcing::cpu::CpuDenoiser;
use forcing::level::{Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::sampler::{sample, SampleOptions};
use forcing::train::{TrainConfig, Trainer};

pub const T: usize = 4;
const A: [[f32; 3]; 2] = [[0.8, -0.5, 0.3], [-0.2, 0.6, 0.9]];

pub fn config(prediction: Prediction) -> Config {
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
        modalities: vec![m("obs", 3, Role::Observation), m("action", 2, Role::Action)],
        d_model: 32,
        n_layers: 2,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 16,
        max_len: T,
        levels: 1000,
        prediction: Some(prediction),
        fusion: None,
        extra: Default::default(),
    }
}

/// `n` windows `[n, T, 5]`: obs then action per step, roughly unit scale.
pub fn windows(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::with_capacity(n * T * 5);
    for _ in 0..n {
        let mut o: Vec<f32> = (0..3).map(|_| rng.normal() as f32).collect();
        for _ in 0..T {
            for v in o.iter_mut() {
                *v = 0.9 * *v + 0.43 * rng.normal() as f32;
            }
            out.extend_from_slice(&o);
            for row in A {
                out.push(row.iter().zip(&o).map(|(a, b)| a * b).sum());
            }
        }
    }
    out
}

pub struct Outcome {
    /// Mean training loss over the last tenth of the steps.
    pub final_loss: f32,
    /// DDIM inverse-dynamics MSE of the actions over that of predicting
    /// the training mean.
    pub ratio: f64,
}

pub fn run(prediction: Prediction, steps: u64, seed: u64) -> Outcome {
    let n = 512;
    let train = windows(n, seed);
    let model = Denoiser::init(config(prediction), seed).unwrap();
    let tc = TrainConfig {
        batch: 32,
        total_steps: steps,
        lr: 2e-3,
        warmup_steps: steps / 20,
        seed,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(model, train.clone(), [n, T, 5], tc).unwrap();
    let mut losses = Vec::new();
    trainer.train(steps, |s| losses.push(s.loss)).unwrap();
    let tail = &losses[losses.len() - losses.len() / 10..];
    let final_loss = tail.iter().sum::<f32>() / tail.len() as f32;

    let mut mean = [0.0f64; 2];
    for row in train.chunks(5) {
        mean[0] += row[3] as f64 / (n * T) as f64;
        mean[1] += row[4] as f64 / (n * T) as f64;
    }
    let b = 64;
    let test = windows(b, seed + 1000);
    let cfg = config(prediction);
    let blocks = ModeSpec::new(Mode::InverseDynamics, 0, T)
        .plan(&cfg)
        .unwrap()
        .repeat(b);
    let mut engine = CpuDenoiser::new(trainer.ema_model());
    let opts = SampleOptions {
        seed: 7,
        ..SampleOptions::defaults(prediction, 20)
    };
    let got = sample(&mut engine, &test, &blocks, None, &opts).unwrap();
    let (mut err, mut base) = (0.0f64, 0.0f64);
    for (g, w) in got.chunks(5).zip(test.chunks(5)) {
        for j in 0..2 {
            err += (g[3 + j] as f64 - w[3 + j] as f64).powi(2);
            base += (mean[j] - w[3 + j] as f64).powi(2);
        }
        assert_eq!(&g[..3], &w[..3], "conditions come back unchanged");
    }
    Outcome {
        final_loss,
        ratio: err / base,
    }
}
