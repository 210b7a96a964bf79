//! Compares the three prediction types on the synthetic linear system of the
//! learning test: `cargo run --release --example train_synthetic [steps]`.
//! The table in `docs/training.md` comes from this.

#[path = "../tests/synthetic/mod.rs"]
mod synthetic;

use forcing::config::Prediction;

fn main() {
    let steps: u64 = match std::env::args().nth(1).map(|s| s.parse()) {
        None => 3000,
        Some(Ok(n)) if n >= 20 => n,
        Some(_) => {
            eprintln!("error: steps must be a whole number ≥ 20");
            std::process::exit(2);
        }
    };
    println!("| prediction | final loss | inverse-dynamics MSE / mean's | seconds |");
    println!("| --- | --- | --- | --- |");
    for p in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ] {
        let t0 = std::time::Instant::now();
        let out = synthetic::run(p, steps, 1);
        println!(
            "| `{}` | {:.4} | {:.3} | {:.1} |",
            p.name(),
            out.final_loss,
            out.ratio,
            t0.elapsed().as_secs_f64()
        );
    }
}
