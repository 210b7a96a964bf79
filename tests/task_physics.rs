//! The insertion task's physics and simulator: determinism, bounded motion,
//! contact forces, jamming when misaligned.

use forcing::task::physics::{Block, Physics, BLOCK_HEIGHT, MAX_DELTA, TRACK_LIMIT};
use forcing::task::{SimOptions, Simulator};

fn block() -> Block {
    Block {
        x: 0.5,
        y: 0.0,
        yaw: 0.3,
    }
}

#[test]
fn same_seed_same_episode() {
    let run = |seed| {
        let mut sim = Simulator::new(SimOptions::default()).unwrap();
        let mut obs = vec![sim.reset(seed)];
        for k in 0..20 {
            let a = [0.004, -0.003, -0.006 + 0.0005 * k as f32, 0.02];
            obs.push(sim.step(a).unwrap().obs);
        }
        obs
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}

#[test]
fn no_teleporting() {
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let mut rng = forcing::rng::Rng::new(3);
    let mut prev = sim.reset(11).proprio;
    let mut largest: f32 = 0.0;
    for _ in 0..150 {
        // Random full-scale commands, also far out of range (clamped).
        let a = [0, 1, 2, 3].map(|_| (0.05 * (2.0 * rng.uniform() - 1.0)) as f32);
        let step = sim.step(a).unwrap();
        let p = step.obs.proprio;
        let d =
            ((p[0] - prev[0]).powi(2) + (p[1] - prev[1]).powi(2) + (p[2] - prev[2]).powi(2)).sqrt();
        largest = largest.max(d);
        prev = p;
    }
    // The setpoint moves at most MAX_DELTA per axis per step and stays within
    // TRACK_LIMIT of the tip, so the tip cannot jump further than that.
    let bound = (3.0f64.sqrt() * MAX_DELTA + TRACK_LIMIT) as f32;
    assert!(largest > 0.005, "the peg barely moved ({largest})");
    assert!(
        largest <= bound,
        "moved {largest} m in one step (bound {bound})"
    );
}

#[test]
fn force_only_in_contact_and_grows_with_penetration() {
    // Far above the block: no force.
    let mut free = Physics::new(block(), [0.5, 0.0, 0.15], 0.0);
    let out = free.step([0.0, 0.0, -0.005, 0.0], [0.0; 3]);
    assert_eq!(out.wrench, [0.0; 6]);
    assert_eq!(out.max_penetration, 0.0);
    // On the block top, off the hole: pressing harder (setpoint deeper)
    // means more penetration and more upward force, after settling.
    let press = |depth: f64| {
        let mut p = Physics::new(block(), [0.53, 0.0, BLOCK_HEIGHT + 0.002], 0.0);
        let mut out = p.step([0.0; 4], [0.0; 3]);
        let mut sp = 0.0;
        while sp < depth + 0.002 {
            let d = (depth + 0.002 - sp).min(MAX_DELTA);
            out = p.step([0.0, 0.0, -d, 0.0], [0.0; 3]);
            sp += d;
        }
        for _ in 0..10 {
            out = p.step([0.0; 4], [0.0; 3]);
        }
        (BLOCK_HEIGHT - p.state.tip[2], out.wrench[2])
    };
    let (pen1, f1) = press(0.003);
    let (pen2, f2) = press(0.012);
    assert!(pen1 > 0.0 && pen2 > pen1, "penetration {pen1} then {pen2}");
    // 1000 N/m impedance pressing 3 mm and 12 mm.
    assert!(
        (f1 - 3.0).abs() < 0.3 && (f2 - 12.0).abs() < 1.0,
        "forces {f1} {f2}"
    );
}

#[test]
fn misaligned_peg_jams_aligned_peg_inserts() {
    let descend = |offset: f64| {
        let (lx, ly) = (offset, 0.0);
        let b = block();
        let (x, y) = b.to_world(lx, ly);
        let mut p = Physics::new(b, [x, y, BLOCK_HEIGHT + 0.01], 0.0);
        // Push down 5 mm per step for 4 s: up to 20 N against the top.
        let mut fz: f64 = 0.0;
        for _ in 0..40 {
            fz = p.step([0.0, 0.0, -0.005, 0.0], [0.0; 3]).wrench[2];
        }
        (p.progress(), p.state.tip[2], fz)
    };
    // 3 mm off: beyond clearance (0.5 mm) and chamfer (1 mm): it sits on the rim.
    let (prog, z, fz) = descend(0.003);
    assert_eq!(prog, 0.0);
    assert!(z > BLOCK_HEIGHT - 0.001, "sank to {z}");
    assert!(fz > 15.0, "only {fz} N on the rim");
    // Centred, and 1 mm off (caught by the chamfer): fully inserted.
    for off in [0.0, 0.001] {
        let (prog, _, _) = descend(off);
        assert_eq!(prog, 1.0, "offset {off}");
    }
}

#[test]
fn bad_inputs_are_errors() {
    let err = |o: SimOptions| Simulator::new(o).err().map(|e| e.to_string());
    assert!(err(SimOptions {
        pc_noise: -1.0,
        ..Default::default()
    })
    .unwrap()
    .contains("pc_noise"));
    assert!(err(SimOptions {
        pc_occlusion: 2.0,
        ..Default::default()
    })
    .unwrap()
    .contains("pc_occlusion"));
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    assert!(sim
        .step([0.0; 4])
        .unwrap_err()
        .to_string()
        .contains("reset"));
    sim.reset(1);
    assert!(sim
        .step([f32::NAN, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string()
        .contains("finite"));
}

#[test]
fn options_corrupt_only_what_they_name() {
    let run = |o: SimOptions| {
        let mut sim = Simulator::new(o).unwrap();
        let mut v = vec![sim.reset(5)];
        for _ in 0..30 {
            v.push(sim.step([0.002, 0.0, -0.004, 0.0]).unwrap().obs);
        }
        v
    };
    let clean = run(SimOptions::default());
    let nw = run(SimOptions {
        no_wrench: true,
        ..Default::default()
    });
    assert!(nw.iter().all(|o| o.wrench.is_none()));
    assert!(clean
        .iter()
        .zip(&nw)
        .all(|(a, b)| a.proprio == b.proprio && a.pc_partial == b.pc_partial));
    let occ = run(SimOptions {
        pc_occlusion: 0.3,
        ..Default::default()
    });
    let missing = occ.iter().filter(|o| o.pc_partial.is_none()).count();
    assert!(missing >= 3, "{missing} clouds missing");
    let noisy = run(SimOptions {
        pc_noise: 0.01,
        ..Default::default()
    });
    let shift: Vec<f32> = (0..3)
        .map(|i| {
            noisy[0].pc_partial.as_ref().unwrap()[i] - clean[0].pc_partial.as_ref().unwrap()[i]
        })
        .collect();
    // One translation for the whole episode.
    let last_n = noisy[30].pc_partial.as_ref().unwrap();
    let last_c = clean[30].pc_partial.as_ref().unwrap();
    for i in 0..3 {
        assert!((last_n[3 + i] - last_c[3 + i] - shift[i]).abs() < 1e-6);
    }
    assert!(shift.iter().any(|s| s.abs() > 1e-4));
}

#[test]
fn side_walls_and_table_stop_the_peg() {
    // Beside the block (yaw 0 here), low, driven sideways into it.
    let b = Block {
        x: 0.5,
        y: 0.0,
        yaw: 0.0,
    };
    let start_x = 0.5 - 0.04 - 0.02;
    let mut p = Physics::new(b, [start_x, 0.0, 0.02], 0.0);
    let mut fx: f64 = 0.0;
    let mut z_max: f64 = 0.0;
    for _ in 0..40 {
        fx = p.step([0.01, 0.0, 0.0, 0.0], [0.0; 3]).wrench[0];
        z_max = z_max.max(p.state.tip[2]);
    }
    let wall = 0.5 - 0.04;
    let x = p.state.tip[0];
    assert!(
        x + 0.010 < wall + 0.0005,
        "the peg went into the wall: axis at {x}"
    );
    assert!(
        x + 0.010 > wall - 0.0005,
        "the peg stopped short of the wall: axis at {x}"
    );
    // The wall pushes back with the controller's 30 mm × 1000 N/m, and
    // does not throw the peg up.
    assert!((fx + 30.0).abs() < 2.0, "wall force {fx}");
    assert!(z_max < 0.0201, "rose to {z_max}");
    // Driven down onto the table: it stops at z = 0.
    for _ in 0..20 {
        p.step([0.0, 0.0, -0.01, 0.0], [0.0; 3]);
    }
    let z = p.state.tip[2];
    assert!(z < 0.0 && z > -0.0005, "tip at {z} on the table");
}
