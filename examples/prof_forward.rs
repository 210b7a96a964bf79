use forcing::backend::Forward;
use forcing::cpu::CpuDenoiser;
use forcing::model::Denoiser;
use forcing::presets;
use forcing::rng::Rng;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let batch: usize = args[1].parse().unwrap();
    let cfg = if args[2] == "base" {
        presets::base()
    } else {
        presets::small()
    };
    let iters: usize = args[3].parse().unwrap();
    let mut cpu = CpuDenoiser::new(Denoiser::init(cfg.clone(), 1).unwrap());
    let t = 10;
    let mut rng = Rng::new(7);
    let x = rng.normals(batch * t * cfg.feature_dim());
    let levels: Vec<u32> = (0..batch * t * cfg.n_modalities())
        .map(|_| rng.below(1001) as u32)
        .collect();
    let mut out = vec![0.0; x.len()];
    let s = std::time::Instant::now();
    for _ in 0..iters {
        cpu.forward(&x, &levels, batch, t, &mut out).unwrap();
    }
    println!("{:.3} ms", s.elapsed().as_secs_f64() * 1e3 / iters as f64);
}
