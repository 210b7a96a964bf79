//! The scripted expert succeeds on random scenes, using contact.

use forcing::task::generate::{episode_seeds, rollout};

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
