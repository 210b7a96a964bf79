//! Measures the expert table of docs/task.md: the scripted expert's success
//! and mean episode length over `episode_seeds(1, 200)` under each set of
//! simulator options.
//!
//! `cargo run --release --example task_expert_table`

use forcing::task::generate::episode_seeds;
use forcing::task::{Expert, SimOptions, Simulator};

fn main() -> forcing::Result<()> {
    let seeds = episode_seeds(1, 200);
    let clean = SimOptions::default();
    let rows = [
        ("clean (the dataset's setting)", clean.clone()),
        (
            "`no_wrench`",
            SimOptions {
                no_wrench: true,
                ..clean.clone()
            },
        ),
        (
            "`pc_noise` 5 mm",
            SimOptions {
                pc_noise: 0.005,
                ..clean.clone()
            },
        ),
        (
            "`pc_noise` 5 mm + `no_wrench`",
            SimOptions {
                pc_noise: 0.005,
                no_wrench: true,
                ..clean.clone()
            },
        ),
        (
            "`pc_noise` 10 mm",
            SimOptions {
                pc_noise: 0.01,
                ..clean.clone()
            },
        ),
        (
            "`pc_noise` 10 mm + `no_wrench`",
            SimOptions {
                pc_noise: 0.01,
                no_wrench: true,
                ..clean.clone()
            },
        ),
        (
            "`pc_occlusion` 0.2",
            SimOptions {
                pc_occlusion: 0.2,
                ..clean.clone()
            },
        ),
        (
            "`pc_distractors` 16",
            SimOptions {
                pc_distractors: 16,
                ..clean.clone()
            },
        ),
    ];
    println!("| simulator options | success | mean steps |");
    println!("| --- | --- | --- |");
    for (name, opts) in rows {
        let mut sim = Simulator::new(opts)?;
        let (mut ok, mut steps) = (0, 0);
        for &s in &seeds {
            let mut obs = sim.reset(s);
            let mut expert = Expert::new(&obs);
            loop {
                let st = sim.step(expert.act(&obs))?;
                steps += 1;
                obs = st.obs;
                if st.done {
                    ok += st.success as usize;
                    break;
                }
            }
        }
        let n = seeds.len();
        println!("| {name} | {ok}/{n} | {:.1} |", steps as f64 / n as f64);
    }
    Ok(())
}
