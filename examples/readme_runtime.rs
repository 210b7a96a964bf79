//! The README's streaming-runtime example, run as written: the insertion
//! simulator stands in for the robot (`read_sensors` reads its last
//! observation, `send_to_robot` steps it), and the example ends when the
//! episode does. `tests/readme.rs` checks that the README's block is the
//! part between the markers below, and runs this example (`main` is public
//! for that).
//!
//! `cargo run --release --example readme_runtime`

use forcing::task::sim::{Observation, SimOptions, Simulator};
use std::cell::RefCell;

pub fn main() -> forcing::Result<()> {
    let mut sim = Simulator::new(SimOptions::default())?;
    let first = sim.reset(0);
    let robot = RefCell::new((sim, first, 0usize));
    let read_sensors = || {
        let (_, obs, _): &(Simulator, Observation, usize) = &robot.borrow();
        (
            obs.pc_partial.clone().unwrap_or_default(),
            obs.wrench.unwrap_or_default().to_vec(),
            obs.proprio.to_vec(),
        )
    };
    let send_to_robot = |action: &[f32]| {
        let (sim, obs, steps) = &mut *robot.borrow_mut();
        let a = forcing::evaluate::task_action(action).expect("a 4-value action");
        let step = sim.step(a).expect("the episode goes on");
        *obs = step.obs;
        *steps += 1;
        if step.done {
            println!(
                "episode over after {steps} steps: {}",
                if step.success {
                    "inserted"
                } else {
                    "not inserted"
                }
            );
            std::process::exit(0);
        }
    };
    // README begin
    use forcing::device::DeviceChoice;
    use forcing::runtime::{PolicyRuntime, Reading, RuntimeOptions};
    use forcing::{checkpoint, tokenizer::Tokenizer};

    let model = checkpoint::load("assets/demo/denoiser.safetensors".as_ref())?;
    let tokenizer = Tokenizer::load("assets/demo/tokenizer.safetensors".as_ref())?;
    let opts = RuntimeOptions::for_model(&model.config)?; // the sampler the model was tuned with
    let mut policy = PolicyRuntime::new(model, Some(tokenizer), DeviceChoice::Auto, opts)?;
    loop {
        let (cloud, wrench, pose) = read_sensors(); // raw units: xyz points, N and N·m, m and quaternion
        policy.observe_named(&[
            ("pc_partial", Reading::Points(cloud)),
            ("wrench", Reading::Features(wrench)),
            ("proprio", Reading::Features(pose)),
        ])?; // a modality left out (privileged, action, reward, a sensor that is down) is discarded
        let action = policy.act()?; // raw units; replans every `execute` steps
        send_to_robot(&action);
    }
    // README end
}
