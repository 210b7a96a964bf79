//! Writes `docs/task_episode.png`: one expert episode of the insertion task
//! (of the first 50 of `episode_seeds(1, ·)`, the one pressing on the rim
//! longest).
//! Three panels over time in seconds (control ticks at 10 Hz), top to
//! bottom: the tip's height above the block top in mm (−35 to +55, clipped;
//! grey lines: the top and the full insertion depth), the measured force fz
//! and |fxy| in N, the progress reward.
//!
//! `cargo run --release --example task_episode_plot`

use forcing::plot::{time_panels, Panel, Series};
use forcing::task::generate::{episode_seeds, rollout};
use forcing::task::physics::{BLOCK_HEIGHT, CONTROL_HZ, INSERT_DEPTH};

fn main() -> forcing::Result<()> {
    // The episode that pressed on the rim longest: the search at work.
    let mut chosen = None;
    let mut longest = 0;
    for s in episode_seeds(1, 50) {
        let r = rollout(s, false)?;
        let pressing = r
            .ticks
            .iter()
            .filter(|t| t.obs.progress == 0.0 && t.obs.wrench.is_some_and(|w| w[2] > 1.0))
            .count();
        if pressing > longest {
            longest = pressing;
            chosen = Some((s, r));
        }
    }
    let Some((seed, r)) = chosen else {
        forcing::bail!("no episode in the first 50 seeds touched the rim");
    };
    let height: Vec<f64> = r
        .ticks
        .iter()
        .map(|t| 1e3 * (t.obs.proprio[2] as f64 - BLOCK_HEIGHT))
        .collect();
    let w: Vec<[f32; 6]> = r
        .ticks
        .iter()
        .map(|t| t.obs.wrench.unwrap_or([0.0; 6]))
        .collect();
    let fz: Vec<f64> = w.iter().map(|w| w[2] as f64).collect();
    let fxy: Vec<f64> = w.iter().map(|w| (w[0] as f64).hypot(w[1] as f64)).collect();
    let progress: Vec<f64> = r.ticks.iter().map(|t| t.obs.progress as f64).collect();
    let n = height.len();
    let series = |name: &str, colour: [u8; 3], values: Vec<f64>| Series {
        name: name.into(),
        colour,
        values,
    };
    let depth_mm = -1e3 * INSERT_DEPTH;
    let f_hi = fz.iter().chain(&fxy).fold(1.0f64, |m, v| m.max(*v)) * 1.1;
    let panels = [
        Panel {
            label: "tip above block top (mm)".into(),
            range: (depth_mm - 5.0, 55.0),
            series: vec![
                series("block top", [200; 3], vec![0.0; n]),
                series("full insertion depth", [150; 3], vec![depth_mm; n]),
                series("tip height", [30, 80, 200], height),
            ],
        },
        Panel {
            label: "force (N)".into(),
            range: (-0.1 * f_hi, f_hi),
            series: vec![
                series("|fxy|", [240, 150, 30], fxy),
                series("fz", [200, 40, 40], fz.clone()),
            ],
        },
        Panel {
            label: "progress reward".into(),
            range: (-0.05, 1.05),
            series: vec![series("progress", [40, 160, 60], progress)],
        },
    ];
    let path = std::path::Path::new("docs/task_episode.png");
    time_panels(
        &format!("Expert insertion episode, seed {seed}"),
        1.0 / CONTROL_HZ,
        "time (s)",
        &panels,
        path,
    )?;
    println!(
        "{}: seed {seed}, {} ticks, {longest} pressing on the rim, success {}, peak fz {:.1} N",
        path.display(),
        r.ticks.len(),
        r.success,
        fz.iter().fold(0.0f64, |m, v| m.max(*v))
    );
    Ok(())
}
