//! How a policy's closed-loop episodes end: for each of 50 episodes (the
//! evaluation's seeds), how far from the hole's axis the tip was when it
//! came down to 8 mm above the block top (the expert hovers over its
//! estimate, a median 1.2 mm off, before it descends), when and how far off
//! the peg first touched, its closest approach near the block top, where it
//! ended, the simulator regions it passed through (A above, B in the
//! bore, S beside) and how many of its steps were in contact (measured
//! fz > 1 N) and pressing hard (fz > 10 N; the expert presses 3 N); then
//! the medians of the first two and the contact totals.
//! The diagnosis in docs/benchmarks.md is read off this table.
//!
//! `cargo run --release --example task_failures -- CHECKPOINT [TOKENIZER [OBS_CLIP]]`

use forcing::device::DeviceChoice;
use forcing::evaluate::policy_action;
use forcing::runtime::{PolicyRuntime, RuntimeOptions};
use forcing::task::generate::episode_seeds;
use forcing::task::physics::{Region, BLOCK_HEIGHT};
use forcing::task::sim::{SimOptions, Simulator};
use forcing::tokenizer::Tokenizer;
use std::path::Path;

fn main() -> forcing::Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(ck) = args.next() else {
        forcing::bail!("usage: task_failures CHECKPOINT [TOKENIZER [OBS_CLIP]]");
    };
    let tok = args
        .next()
        .unwrap_or("assets/demo/tokenizer.safetensors".into());
    let model = forcing::checkpoint::load(Path::new(&ck))?;
    let tok = Tokenizer::load(Path::new(&tok))?;
    // The observation clip the model was trained with (`train --obs-clip`).
    let clip = match args.next() {
        Some(c) => match c.parse::<f32>() {
            Ok(v) => Some(v),
            Err(_) => forcing::bail!("OBS_CLIP must be a number, got {c:?}"),
        },
        None => RuntimeOptions::default().clip,
    };
    let opts = RuntimeOptions {
        seed: 1000,
        clip,
        ..Default::default()
    };
    let mut rt = PolicyRuntime::new(model.clone(), Some(tok.clone()), DeviceChoice::Cpu, opts)?;
    let mut sim = Simulator::new(SimOptions::default())?;
    println!("| episode | result | steps | offset 8 mm above the top (mm) | first touch: step, offset (mm) | closest near the top (mm) | final offset (mm) | final height (mm) | regions | contact steps, of them > 10 N |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let (mut at_8mm, mut at_touch) = (Vec::new(), Vec::new());
    // [inserted, failed] × (contact steps, hard-pressing steps)
    let mut pressing = [(0, 0); 2];
    for (e, s) in episode_seeds(1000, 50).into_iter().enumerate() {
        rt.reset();
        let mut obs = sim.reset(s);
        let (mut steps, mut closest, mut touch, mut low) = (0, f64::INFINITY, None, None);
        let (mut contact, mut hard) = (0, 0);
        let mut regions = String::new();
        let success = loop {
            let step = sim.step(policy_action(&mut rt, &model.config, &obs)?)?;
            steps += 1;
            let p = sim.physics();
            if p.state.tip[2] < BLOCK_HEIGHT + 0.002 {
                closest = closest.min(p.axis_offset());
            }
            // Over the block (its half-diagonal is 57 mm), not beside it.
            if low.is_none() && p.state.tip[2] < BLOCK_HEIGHT + 0.008 && p.axis_offset() < 0.057 {
                low = Some(p.axis_offset());
            }
            let fz = step.obs.wrench.map_or(0.0, |w| w[2]);
            contact += (fz > 1.0) as usize;
            hard += (fz > 10.0) as usize;
            if touch.is_none() && step.obs.wrench.is_some_and(|w| w[2].abs() > 0.5) {
                touch = Some((steps, p.axis_offset()));
            }
            let r = match p.region() {
                Region::Above => 'A',
                Region::Bore => 'B',
                Region::Beside => 'S',
            };
            if !regions.ends_with(r) {
                regions.push(r);
            }
            obs = step.obs;
            if step.done {
                break step.success;
            }
        };
        let p = sim.physics();
        let tally = &mut pressing[(!success) as usize];
        tally.0 += contact;
        tally.1 += hard;
        at_8mm.extend(low.map(|o| o * 1e3));
        at_touch.extend(touch.map(|(_, o)| o * 1e3));
        let low = low.map_or("—".into(), |o| format!("{:.1}", o * 1e3));
        let touch = touch.map_or("—".into(), |(s, o)| format!("{s}, {:.1}", o * 1e3));
        println!(
            "| {e} | {} | {steps} | {low} | {touch} | {:.1} | {:.1} | {:.1} | {regions} | {contact}, {hard} |",
            if success { "inserted" } else { "failed" },
            closest * 1e3,
            p.axis_offset() * 1e3,
            p.state.tip[2] * 1e3
        );
    }
    println!(
        "\nmedian offset 8 mm above the top {:.1} mm ({} episodes), at the first touch {:.1} mm ({})",
        median(&mut at_8mm),
        at_8mm.len(),
        median(&mut at_touch),
        at_touch.len()
    );
    for (name, (contact, hard)) in ["inserted", "failed"].iter().zip(pressing) {
        println!(
            "{name}: {contact} contact steps, {hard} of them above 10 N ({:.0}%)",
            100.0 * hard as f64 / contact.max(1) as f64
        );
    }
    Ok(())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}
