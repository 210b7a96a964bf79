//! Writes `docs/task_episode.png`: one expert episode of the insertion task
//! (of the first 50 of `episode_seeds(1, ·)`, the one pressing on the rim
//! longest).
//! Three panels over time, top to bottom: the tip's height above the block
//! top (blue, −35 to +55 mm, clipped; grey lines: the top and full insertion
//! depth), the measured force fz (red)
//! and |fxy| (orange), the progress reward (green). Control ticks at 10 Hz.
//!
//! `cargo run --release --example task_episode_plot`

use forcing::task::generate::{episode_seeds, rollout};
use forcing::task::physics::{BLOCK_HEIGHT, INSERT_DEPTH};

const W: usize = 600;
const PANEL: usize = 120;
const H: usize = 3 * PANEL;
const MARGIN: usize = 12;

struct Canvas(Vec<[u8; 3]>);

impl Canvas {
    fn dot(&mut self, x: i64, y: i64, c: [u8; 3]) {
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (x, y) = (x + dx, y + dy);
            if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
                self.0[y as usize * W + x as usize] = c;
            }
        }
    }

    /// A line by uniform steps along its longer axis.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
        let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let x = a.0 + t * (b.0 - a.0);
            let y = a.1 + t * (b.1 - a.1);
            self.dot(x.round() as i64, y.round() as i64, c);
        }
    }

    /// Series `ys` in panel `p` scaled so [lo, hi] fills it.
    fn series(&mut self, p: usize, ys: &[f64], lo: f64, hi: f64, c: [u8; 3]) {
        let n = ys.len().max(2) - 1;
        let px = |i: usize| MARGIN as f64 + i as f64 * (W - 2 * MARGIN) as f64 / n as f64;
        let py = |v: f64| {
            let top = (p * PANEL + MARGIN) as f64;
            let h = (PANEL - 2 * MARGIN) as f64;
            top + h * (1.0 - ((v - lo) / (hi - lo)).clamp(0.0, 1.0))
        };
        for i in 1..ys.len() {
            self.line((px(i - 1), py(ys[i - 1])), (px(i), py(ys[i])), c);
        }
    }
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A palette PNG (one byte per pixel; the plot uses under ten colours, far
/// below the 256 a palette holds) with the image data in
/// stored (uncompressed) deflate blocks.
fn png(pixels: &[[u8; 3]]) -> Vec<u8> {
    let mut palette: Vec<[u8; 3]> = vec![];
    let mut raw = Vec::with_capacity(H * (1 + W));
    for row in pixels.chunks_exact(W) {
        raw.push(0); // filter: none
        for px in row {
            let i = match palette.iter().position(|p| p == px) {
                Some(i) => i,
                None => {
                    palette.push(*px);
                    palette.len() - 1
                }
            };
            raw.push(i as u8);
        }
    }
    let mut z = vec![0x78, 0x01];
    for (i, block) in raw.chunks(65_535).enumerate() {
        let last = (i + 1) * 65_535 >= raw.len();
        z.push(last as u8);
        let n = block.len() as u16;
        z.extend(n.to_le_bytes());
        z.extend((!n).to_le_bytes());
        z.extend(block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &v in &raw {
        a = (a + v as u32) % 65_521;
        b = (b + a) % 65_521;
    }
    z.extend(((b << 16) | a).to_be_bytes());
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = |kind: &[u8], data: &[u8]| {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend(data);
        out.extend(&body);
        out.extend(crc32(&body).to_be_bytes());
    };
    let mut ihdr = vec![];
    ihdr.extend((W as u32).to_be_bytes());
    ihdr.extend((H as u32).to_be_bytes());
    ihdr.extend([8, 3, 0, 0, 0]); // 8-bit palette indices
    chunk(b"IHDR", &ihdr);
    chunk(b"PLTE", &palette.concat());
    chunk(b"IDAT", &z);
    chunk(b"IEND", &[]);
    out
}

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
    let mut c = Canvas(vec![[255; 3]; W * H]);
    for p in 1..3 {
        c.line(
            (0.0, (p * PANEL) as f64),
            (W as f64, (p * PANEL) as f64),
            [200; 3],
        );
    }
    let (h_lo, h_hi) = (-1e3 * INSERT_DEPTH - 5.0, 55.0);
    let depth = vec![-1e3 * INSERT_DEPTH; height.len()];
    let zero = vec![0.0; height.len()];
    c.series(0, &depth, h_lo, h_hi, [170; 3]);
    c.series(0, &zero, h_lo, h_hi, [220; 3]);
    c.series(0, &height, h_lo, h_hi, [30, 80, 200]);
    let f_hi = fz.iter().chain(&fxy).fold(1.0f64, |m, v| m.max(*v)) * 1.1;
    c.series(1, &vec![0.0; fz.len()], -0.1 * f_hi, f_hi, [220; 3]);
    c.series(1, &fxy, -0.1 * f_hi, f_hi, [240, 150, 30]);
    c.series(1, &fz, -0.1 * f_hi, f_hi, [200, 40, 40]);
    c.series(2, &progress, -0.05, 1.05, [40, 160, 60]);
    let path = std::path::Path::new("docs/task_episode.png");
    forcing::tensors::write_atomic(path, &png(&c.0))?;
    println!(
        "{}: seed {seed}, {} ticks, {longest} pressing on the rim, success {}, peak fz {:.1} N",
        path.display(),
        r.ticks.len(),
        r.success,
        fz.iter().fold(0.0f64, |m, v| m.max(*v))
    );
    Ok(())
}
