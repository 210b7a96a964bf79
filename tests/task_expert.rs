//! The scripted expert succeeds on random scenes, using contact.

use forcing::task::generate::{episode_seeds, rollout};
use forcing::task::{Expert, SimOptions, Simulator};

#[test]
fn expert_inserts_at_least_90_percent() {
    let mut ok = 0;
    let mut pressed = 0;
    for s in episode_seeds(2024, 20) {
        let r = rollout(s, false).unwrap();
        ok += r.success as usize;
        assert!(r
            .ticks
            .iter()
            .all(|t| (0.0..=1.0).contains(&t.obs.progress)));
        if r.success {
            assert_eq!(r.ticks.last().unwrap().obs.progress, 1.0);
        }
        // Episodes where the perceived hole was off enough to land on the
        // rim, found by the contact force.
        pressed += r.ticks.iter().any(|t| t.obs.wrench.unwrap()[2] > 2.0) as usize;
    }
    assert!(ok >= 18, "expert succeeded {ok}/20");
    assert!(pressed > 0, "no episode touched the rim");
}

/// Runs the expert under `opts`: (successes, total steps).
fn run(opts: &SimOptions, seeds: &[u64]) -> (usize, usize) {
    let (mut ok, mut steps) = (0, 0);
    for &s in seeds {
        let mut sim = Simulator::new(opts.clone()).unwrap();
        let mut obs = sim.reset(s);
        let mut expert = Expert::new(&obs);
        loop {
            let st = sim.step(expert.act(&obs)).unwrap();
            steps += 1;
            obs = st.obs;
            if st.done {
                ok += st.success as usize;
                break;
            }
        }
    }
    (ok, steps)
}

#[test]
fn wrench_guidance_recovers_a_calibration_error() {
    // A 5 mm (std) camera offset lands the peg on the rim; the centre of
    // pressure from the wrench leads it to the hole, the blind spiral is
    // slower and fails more.
    let seeds = episode_seeds(77, 20);
    let noisy = SimOptions {
        pc_noise: 0.005,
        ..Default::default()
    };
    let blind = SimOptions {
        no_wrench: true,
        ..noisy.clone()
    };
    let (ok_w, steps_w) = run(&noisy, &seeds);
    let (ok_b, steps_b) = run(&blind, &seeds);
    assert!(ok_w >= 19, "with the wrench {ok_w}/20");
    assert!(
        ok_b < ok_w || steps_b > 2 * steps_w,
        "blind {ok_b}/20 in {steps_b} steps, with the wrench {ok_w}/20 in {steps_w}"
    );
}
