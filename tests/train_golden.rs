//! Parity with an independent PyTorch implementation of the SPEC §3 loss:
//! the loss and the gradient of every parameter on one fixed batch
//! (`tests/fixtures/golden/train_grads.safetensors`) for `epsilon` and `v_prediction`.

use forcing::config::Prediction;
use forcing::tensors::TensorFile;
use forcing::train::{loss_and_grad, Workspace};
use std::path::Path;

fn rel(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|&y| (y as f64).powi(2)).sum::<f64>().sqrt();
    num / den.max(1e-30)
}

#[test]
fn loss_and_gradients_match_pytorch() {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/golden");
    let base = forcing::checkpoint::load(&golden.join("denoiser.safetensors")).unwrap();
    let mut file = TensorFile::read(&golden.join("train_grads.safetensors")).unwrap();
    let (shape, x) = file.take_f32("x_noisy", &[None, None, None]).unwrap();
    let (_, x0) = file.take_f32("x0", &[None, None, None]).unwrap();
    let (_, noise) = file.take_f32("noise", &[None, None, None]).unwrap();
    let (_, lv) = file.take_i32("levels", &[None, None, None]).unwrap();
    let levels: Vec<u32> = lv.iter().map(|&v| v as u32).collect();
    let (batch, steps) = (shape[0], shape[1]);
    assert!(
        levels.contains(&0),
        "the golden batch should hold clean entries"
    );
    for prediction in [Prediction::Epsilon, Prediction::VPrediction] {
        let mut model = base.clone();
        model.config.prediction = Some(prediction);
        let c = &model.config;
        let table = forcing::cpu::ops::level_embedding_table(c.levels, c.level_embed_dim);
        let mut ws = Workspace::new(c, batch, steps);
        let mut grads = vec![0.0f32; model.params.len()];
        let mut d_out = vec![0.0f32; x.len()];
        let loss = loss_and_grad(
            &model, &table, &mut ws, &x, &levels, &x0, &noise, &mut d_out, &mut grads,
        );
        let name = prediction.name();
        let (_, want) = file.take_f32(&format!("{name}.loss"), &[Some(1)]).unwrap();
        let lr = ((loss - want[0]) / want[0]).abs();
        assert!(
            lr < 1e-5,
            "{name}: loss {loss} vs PyTorch {} (rel {lr:e})",
            want[0]
        );
        let mut worst = 0.0f64;
        for slot in &model.layout.tensors {
            let (_, g) = file
                .take_f32(
                    &format!("{name}.grad.{}", slot.name),
                    &vec![None; slot.shape.len()],
                )
                .unwrap();
            let e = rel(&grads[slot.range()], &g);
            assert!(
                e < 2e-5,
                "{name}: gradient of {} has relative error {e:e}",
                slot.name
            );
            worst = worst.max(e);
        }
        eprintln!("{name}: loss {loss}, worst gradient relative error {worst:e}");
    }
    assert!(
        file.remaining().is_empty(),
        "unchecked golden tensors: {:?}",
        file.remaining()
    );
}
