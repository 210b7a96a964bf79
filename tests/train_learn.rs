//! A small model trained by `Trainer` learns a system whose answer is known:
//! its DDIM inverse-dynamics error falls well below predicting the mean.

mod synthetic;

use forcing::config::Prediction;

#[test]
fn learns_inverse_dynamics_of_a_linear_system() {
    let t0 = std::time::Instant::now();
    let out = synthetic::run(Prediction::VPrediction, 1500, 1);
    eprintln!("v_prediction: final loss {:.4}, inverse-dynamics MSE / mean-prediction MSE = {:.3} ({:.1?})", out.final_loss, out.ratio, t0.elapsed());
    assert!(
        out.ratio < 0.1,
        "inverse-dynamics error ratio {:.3} is not well below the mean's 1.0",
        out.ratio
    );
}
