//! One batch of forcing's trainer, and a few optimiser steps, written to a
//! safetensors file so that another implementation (the PyTorch twin in
//! `python/torch`) can check its objective and optimiser against the engine:
//!
//! ```text
//! cargo run --release --example train_step -- --checkpoint CK --windows W.safetensors \
//!     --output OUT.safetensors [--batch 4] [--seed 0] [--structured-rate 0.5] [--mode-rate 0] \
//!     [--hide a,b] [--steps 3] [--lr 1e-3] [--warmup 2] [--total 10]
//! ```
//!
//! `W.safetensors` holds `windows [N, T, D]` (normalised, f32). The batch is
//! what `Trainer::step` draws first from `Rng::new(seed)` (`Batch::draw`,
//! with the senses' drops of a fused model and the base view of `--hide`);
//! its loss and gradient come from the trainers' own `loss_and_grad`
//! functions. Written: `x0`, `noise`, `x` `[B,T,D]`, `levels [B,T,M]` (i32),
//! `loss [1]`, `grad.{tensor}` per trained tensor, then after `--steps`
//! steps of a fresh `Trainer` (`FdpTrainer` for `fdp/1`) on the same
//! windows: `params.{tensor}`, `ema.{tensor}`, and per step `losses`,
//! `grad_norms`, `lrs`.

use clap::Parser;
use forcing::fdp::{self, AnyModel};
use forcing::model::TensorSlot;
use forcing::tensors::{self, Out, TensorFile};
use forcing::train::batch::Batch;
use forcing::train::{StepStats, TrainConfig, Trainer};
use forcing::{bail, Result};
use std::path::PathBuf;

#[derive(Parser)]
struct Args {
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    windows: PathBuf,
    #[arg(long)]
    output: PathBuf,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 0.5)]
    structured_rate: f64,
    #[arg(long, default_value_t = 0.0)]
    mode_rate: f64,
    #[arg(long, value_delimiter = ',')]
    hide: Vec<String>,
    #[arg(long, default_value_t = 3)]
    steps: u64,
    #[arg(long, default_value_t = 1e-3)]
    lr: f32,
    #[arg(long, default_value_t = 2)]
    warmup: u64,
    #[arg(long, default_value_t = 10)]
    total: u64,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

/// `prefix.{name}` for every slot, cut out of the flat buffer `flat`.
fn named<'a>(
    slots: &[TensorSlot],
    flat: &'a [f32],
    prefix: &str,
) -> Vec<(String, Vec<usize>, Out<'a>)> {
    slots
        .iter()
        .map(|s| {
            (
                format!("{prefix}.{}", s.name),
                s.shape.clone(),
                Out::F32(&flat[s.range()]),
            )
        })
        .collect()
}

fn run(a: Args) -> Result<()> {
    let mut file = TensorFile::read(&a.windows)?;
    let (shape, windows) = file.take_f32("windows", &[None, None, None])?;
    let shape = [shape[0], shape[1], shape[2]];
    let model = fdp::load_any(&a.checkpoint)?;
    let tc = TrainConfig {
        batch: a.batch,
        total_steps: a.total,
        lr: a.lr,
        warmup_steps: a.warmup,
        structured_rate: a.structured_rate,
        mode_rate: a.mode_rate,
        seed: a.seed,
        hide: a.hide.clone(),
        ..TrainConfig::default()
    };
    tc.validate()?;
    let den = model.denoiser().clone();
    let c = &den.config;
    let [_, t, d] = shape;
    if d != c.feature_dim() || t > c.max_len {
        bail!(
            "windows of shape {shape:?} do not fit the model (D = {}, max_len {})",
            c.feature_dim(),
            c.max_len
        );
    }
    let table = forcing::cpu::ops::level_embedding_table(c.levels, c.level_embed_dim);
    let rows = a.batch * t;
    let mut b = Batch::new(rows, d, c.n_modalities());
    let mut rng = forcing::rng::Rng::new(a.seed);
    let mut d_out = vec![0.0f32; rows * d];
    let (loss, grads, slots) = match &model {
        AnyModel::Denoiser(m) => {
            let senses = m.layout.fusion.as_ref().map(|f| &f.fusion);
            b.draw(&mut rng, &windows, shape, &tc, c, &m.schedule, senses)?;
            let hidden = if a.hide.is_empty() {
                Vec::new()
            } else {
                fdp::hidden_mask(c, &a.hide)?
            };
            if !hidden.is_empty() {
                fdp::apply_base_view(c, &hidden, &mut b.x, &mut b.levels);
            }
            let mut ws = forcing::train::Workspace::new(c, a.batch, t);
            let mut grads = vec![0.0f32; m.params.len()];
            let loss = forcing::train::loss_and_grad_masked(
                m, &table, &mut ws, &b.x, &b.levels, &b.x0, &b.noise, &hidden, &mut d_out,
                &mut grads, None,
            );
            (loss, grads, m.layout.tensors.clone())
        }
        AnyModel::Fdp(f) => {
            b.draw(&mut rng, &windows, shape, &tc, c, &den.schedule, None)?;
            let mut ws = fdp::train::Workspace::new(f, a.batch, t);
            let mut grads = vec![0.0f32; f.params.len()];
            let loss = fdp::train::loss_and_grad(
                f, &table, &mut ws, &b.x, &b.levels, &b.x0, &b.noise, &mut d_out, &mut grads,
            );
            (loss, grads, f.layout.tensors.clone())
        }
    };
    let mut stats: Vec<StepStats> = Vec::new();
    let (params, ema) = match model {
        AnyModel::Denoiser(m) => {
            let mut tr = Trainer::new(m, windows, shape, tc)?;
            tr.train(a.steps, |s| stats.push(*s))?;
            (tr.model().params.clone(), tr.ema_model().params)
        }
        AnyModel::Fdp(f) => {
            let mut tr = fdp::FdpTrainer::from_model(f, windows, shape, tc)?;
            tr.train(a.steps, |s| stats.push(*s))?;
            (tr.model().params.clone(), tr.ema_model().params)
        }
    };
    let levels: Vec<i32> = b.levels.iter().map(|&l| l as i32).collect();
    let per_step = |f: fn(&StepStats) -> f32| stats.iter().map(f).collect::<Vec<f32>>();
    let (losses, norms, lrs) = (
        per_step(|s| s.loss),
        per_step(|s| s.grad_norm),
        per_step(|s| s.lr),
    );
    let bt = vec![a.batch, t, d];
    let n = vec![stats.len()];
    let loss = [loss];
    let mut list = vec![
        ("x0".to_string(), bt.clone(), Out::F32(&b.x0)),
        ("noise".to_string(), bt.clone(), Out::F32(&b.noise)),
        ("x".to_string(), bt, Out::F32(&b.x)),
        (
            "levels".to_string(),
            vec![a.batch, t, c.n_modalities()],
            Out::I32(&levels),
        ),
        ("loss".to_string(), vec![1], Out::F32(&loss)),
        ("losses".to_string(), n.clone(), Out::F32(&losses)),
        ("grad_norms".to_string(), n.clone(), Out::F32(&norms)),
        ("lrs".to_string(), n, Out::F32(&lrs)),
    ];
    list.extend(named(&slots, &grads, "grad"));
    list.extend(named(&slots, &params, "params"));
    list.extend(named(&slots, &ema, "ema"));
    tensors::write(&a.output, &list, None)
}
