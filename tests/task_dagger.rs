//! DAgger relabelling (`forcing::dagger`): the shadow expert's labels.

use forcing::dagger::relabel;
use forcing::task::expert::Expert;
use forcing::task::generate::{episode_seeds, rollout};
use forcing::task::physics::BLOCK_HEIGHT;
use forcing::task::sim::{SimOptions, Simulator};

/// Driven by the expert itself, relabelling reproduces the demonstration
/// exactly: taking the controller's real setpoint changes nothing when the
/// expert's own commands put it there (up to the f32 rounding of its yaw).
#[test]
fn an_expert_driven_rollout_is_the_demonstration() {
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    for s in episode_seeds(23, 4) {
        let demo = rollout(s, false).unwrap();
        let mut driver: Option<Expert> = None;
        let r = relabel(&mut sim, s, |obs| {
            Ok(driver.get_or_insert_with(|| Expert::new(obs)).act(obs))
        })
        .unwrap();
        assert_eq!(r.success, demo.success);
        assert_eq!(r.ticks.len(), demo.ticks.len());
        for (k, (a, b)) in r.ticks.iter().zip(&demo.ticks).enumerate() {
            assert_eq!(a.obs, b.obs, "seed {s} tick {k}");
            // The real yaw setpoint is exact; the expert's own starts from
            // the f32 quaternion, so labels may differ by its rounding.
            for (x, y) in a.action.iter().zip(&b.action) {
                assert!(
                    (x - y).abs() < 1e-6,
                    "seed {s} tick {k}: {:?} vs {:?}",
                    a.action,
                    b.action
                );
            }
        }
    }
}

/// A driver that never moves: the episode runs out with the peg where it
/// started, while the labels are the expert's approach towards the hole.
#[test]
fn labels_are_the_experts_not_the_drivers() {
    let opts = SimOptions {
        max_steps: 30,
        ..SimOptions::default()
    };
    let mut sim = Simulator::new(opts).unwrap();
    let s = episode_seeds(7, 1)[0];
    let r = relabel(&mut sim, s, |_| Ok([0.0; 4])).unwrap();
    assert!(!r.success);
    assert_eq!(r.ticks.len(), 31);
    let start = &r.ticks[0].obs.proprio;
    for t in &r.ticks {
        for (p, s) in t.obs.proprio[..3].iter().zip(start) {
            assert!((p - s).abs() < 1e-3, "the peg moved");
        }
    }
    // After perceiving, the expert keeps asking to move towards the hole
    // (its setpoint is synced, so each label is the whole remaining step).
    let b = sim.physics().block;
    let moving: Vec<_> = r.ticks[10..30].iter().map(|t| t.action).collect();
    for a in &moving {
        let to_hole = [b.x - start[0] as f64, b.y - start[1] as f64];
        let dot = a[0] as f64 * to_hole[0] + a[1] as f64 * to_hole[1];
        assert!(dot > 0.0, "label {a:?} does not head for the hole");
    }
    assert_eq!(r.ticks[30].action, [0.0; 4]);
}

/// A driver that goes straight down: once the tip is below the expert's
/// hover height (and still above the block), the labels descend towards
/// the hole from there instead of climbing back to hover.
#[test]
fn below_the_hover_height_the_labels_descend() {
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let mut checked = 0;
    for s in episode_seeds(11, 6) {
        let r = relabel(&mut sim, s, |_| Ok([0.0, 0.0, -0.004, 0.0])).unwrap();
        let b = sim.physics().block;
        for t in &r.ticks {
            let p = t.obs.proprio;
            let z = p[2] as f64;
            let free = t.obs.wrench.unwrap()[2] < 1.0;
            if free && z > BLOCK_HEIGHT + 0.002 && z < BLOCK_HEIGHT + 0.006 {
                let a = t.action;
                let to_hole = [b.x - p[0] as f64, b.y - p[1] as f64];
                let dot = a[0] as f64 * to_hole[0] + a[1] as f64 * to_hole[1];
                assert!(a[2] < 0.0, "seed {s}: label {a:?} climbs at z {z}");
                assert!(
                    dot > 0.0,
                    "seed {s}: label {a:?} does not head for the hole"
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 0, "no tick below the hover height");
}
