use forcing::backend::Engine;
use forcing::cpu::CpuDenoiser;
use forcing::level::{Mode, ModeSpec};
use forcing::model::Denoiser;
use forcing::presets;
use forcing::sampler::SampleOptions;
fn main() {
    let cfg = presets::small();
    let mut cpu = CpuDenoiser::new(Denoiser::init(cfg.clone(), 1).unwrap());
    let plan = ModeSpec::new(Mode::Policy, 2, 8).plan(&cfg).unwrap();
    let x = vec![0.1f32; 10 * cfg.feature_dim()];
    let opts = SampleOptions::defaults(cfg.prediction(), 200);
    for _ in 0..3 {
        let s = std::time::Instant::now();
        cpu.sample(&x, &plan, None, &opts).unwrap();
        println!("{:.3} ms/step", s.elapsed().as_secs_f64() * 1e3 / 200.0);
    }
}
