//! Small PNG pictures without a plotting stack: a loss curve and a
//! time × modality heatmap, drawn into an RGB buffer and written atomically.

use crate::error::{Error, Result};
use std::path::Path;

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![255; w * h * 3],
        }
    }

    fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = (y * self.w + x) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x0: usize, y0: usize, x1: usize, y1: usize, c: [u8; 3]) {
        for y in y0..y1.min(self.h) {
            for x in x0..x1.min(self.w) {
                self.set(x, y, c);
            }
        }
    }

    /// A line by linear interpolation, thick enough to read.
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
                self.set(x as usize + dx, y as usize + dy, c);
            }
        }
    }

    fn save(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, self.w as u32, self.h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let err = |e: png::EncodingError| {
                Error::Msg(format!("{}: cannot encode PNG ({e})", path.display()))
            };
            let mut wr = enc.write_header().map_err(err)?;
            wr.write_image_data(&self.px).map_err(err)?;
        }
        crate::tensors::write_atomic(path, &bytes)
    }
}

/// A loss curve on a log scale (one point per value; 640×360, light grid at
/// every power of ten).
pub fn loss_curve(values: &[f32], path: &Path) -> Result<()> {
    let (w, h, pad) = (640usize, 360usize, 30usize);
    let mut c = Canvas::new(w, h);
    let finite: Vec<f64> = values
        .iter()
        .filter(|v| v.is_finite() && **v > 0.0)
        .map(|&v| (v as f64).log10())
        .collect();
    if finite.len() >= 2 {
        let lo = finite.iter().cloned().fold(f64::INFINITY, f64::min).floor();
        let hi = finite
            .iter()
            .cloned()
            .fold(f64::NEG_INFINITY, f64::max)
            .ceil()
            .max(lo + 1.0);
        let y_of = |v: f64| (h - pad) as f64 - (v - lo) / (hi - lo) * (h - 2 * pad) as f64;
        let x_of =
            |i: usize| pad as f64 + i as f64 / (finite.len() - 1) as f64 * (w - 2 * pad) as f64;
        let mut decade = lo;
        while decade <= hi {
            let y = y_of(decade) as usize;
            c.rect(pad, y, w - pad, y + 1, [225, 225, 225]);
            decade += 1.0;
        }
        for i in 1..finite.len() {
            c.line(
                (x_of(i - 1), y_of(finite[i - 1])),
                (x_of(i), y_of(finite[i])),
                [31, 119, 180],
            );
        }
    }
    c.rect(pad, pad, pad + 1, h - pad, [0, 0, 0]);
    c.rect(pad, h - pad, w - pad, h - pad + 1, [0, 0, 0]);
    c.save(path)
}

/// A heatmap of `values [rows, cols]` (rows = modalities, cols = steps),
/// white to dark red, `cell` pixels per entry; a black frame marks `mark`.
pub fn heatmap(
    values: &[f32],
    rows: usize,
    cols: usize,
    cell: usize,
    mark: Option<(usize, usize)>,
    path: &Path,
) -> Result<()> {
    let mut c = Canvas::new(cols * cell + 2, rows * cell + 2);
    let max = values
        .iter()
        .cloned()
        .filter(|v| v.is_finite())
        .fold(0.0f32, f32::max)
        .max(1e-12);
    for r in 0..rows {
        for col in 0..cols {
            let t = (values[r * cols + col] / max).clamp(0.0, 1.0);
            let color = [
                (255.0 - 75.0 * t) as u8,
                (255.0 - 235.0 * t) as u8,
                (255.0 - 225.0 * t) as u8,
            ];
            c.rect(
                1 + col * cell,
                1 + r * cell,
                1 + (col + 1) * cell - 1,
                1 + (r + 1) * cell - 1,
                color,
            );
        }
    }
    if let Some((r, col)) = mark {
        let (x0, y0) = (col * cell, r * cell);
        let (x1, y1) = (x0 + cell + 1, y0 + cell + 1);
        c.rect(x0, y0, x1 + 1, y0 + 2, [0, 0, 0]);
        c.rect(x0, y1 - 1, x1 + 1, y1 + 1, [0, 0, 0]);
        c.rect(x0, y0, x0 + 2, y1 + 1, [0, 0, 0]);
        c.rect(x1 - 1, y0, x1 + 1, y1 + 1, [0, 0, 0]);
    }
    c.save(path)
}
