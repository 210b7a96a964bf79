//! Camera frames side by side: labelled rows of frames (data above its
//! reconstruction or prediction), each frame enlarged with square pixels so
//! a 24 × 24 frame is readable.

use super::{render, text};
use crate::ensure;
use crate::error::Result;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

/// Rows of frames to draw; every frame is `channels × height × width` values
/// in [0, 1] (clamped; one channel is drawn grey).
pub struct FrameGrid<'a> {
    pub title: &'a str,
    /// `(row name, frames [n, C, H, W])`, top to bottom, `n` equal.
    pub rows: &'a [(String, Vec<f32>)],
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    /// Printed under each column (e.g. "frame 12" or "step +3"), one per
    /// frame of a row.
    pub columns: &'a [String],
}

const TOP: u32 = 44;
const GAP: u32 = 6;
const NAMES: u32 = 130;
const BOTTOM: u32 = 30;
/// Frames are drawn at least this tall.
const MIN_SIDE: u32 = 96;

impl FrameGrid<'_> {
    fn frame_dim(&self) -> usize {
        self.channels * self.height * self.width
    }

    fn cols(&self) -> usize {
        self.rows
            .first()
            .map_or(0, |r| r.1.len() / self.frame_dim().max(1))
    }

    /// Screen pixels per frame pixel.
    fn zoom(&self) -> u32 {
        (MIN_SIDE as usize).div_ceil(self.height.max(1)).max(1) as u32
    }

    /// One frame's size on screen.
    fn frame_size(&self) -> (u32, u32) {
        let z = self.zoom();
        (self.width as u32 * z, self.height as u32 * z)
    }

    /// The picture's width and height in pixels.
    pub fn size(&self) -> (u32, u32) {
        let (fw, fh) = self.frame_size();
        let (rows, cols) = (self.rows.len() as u32, self.cols() as u32);
        (
            NAMES + cols * (fw + GAP) + GAP,
            TOP + rows * (fh + GAP) + BOTTOM,
        )
    }

    /// The top-left corner and side of the square that draws pixel (`y`,
    /// `x`) of the frame in row `r`, column `c`.
    pub fn pixel(&self, r: usize, c: usize, y: usize, x: usize) -> (u32, u32, u32) {
        let ((fw, fh), z) = (self.frame_size(), self.zoom());
        let (x0, y0) = (NAMES + c as u32 * (fw + GAP), TOP + r as u32 * (fh + GAP));
        (x0 + x as u32 * z, y0 + y as u32 * z, z)
    }

    /// Draws the grid to `path` as a PNG.
    pub fn write(&self, path: &Path) -> Result<()> {
        let (rows, cols, dim) = (self.rows.len(), self.cols(), self.frame_dim());
        ensure!(
            (self.channels == 1 || self.channels == 3) && dim > 0,
            "{}: frames of {} channels cannot be drawn",
            path.display(),
            self.channels
        );
        ensure!(
            rows > 0
                && cols > 0
                && self.rows.iter().all(|r| r.1.len() == cols * dim)
                && self.columns.len() == cols,
            "{}: every row needs the same number of whole frames, one column name each",
            path.display()
        );
        ensure!(
            rows <= 16 && cols <= 32 && self.height <= 512 && self.width <= 512,
            "{}: {rows} rows of {cols} frames of {} × {} are too many to draw (at most 16 × 32 of 512 × 512)",
            path.display(),
            self.height,
            self.width
        );
        let (fw, fh) = self.frame_size();
        let (w, h) = self.size();
        let plane = self.height * self.width;
        render(path, (w, h), |root| {
            root.fill(&WHITE)?;
            root.draw(&Text::new(
                self.title,
                (w as i32 / 2, 12),
                text(20).pos(Pos::new(HPos::Center, VPos::Top)),
            ))?;
            for (r, (name, frames)) in self.rows.iter().enumerate() {
                let y0 = TOP + r as u32 * (fh + GAP);
                root.draw(&Text::new(
                    name.as_str(),
                    (NAMES as i32 - 8, (y0 + fh / 2) as i32),
                    text(14).pos(Pos::new(HPos::Right, VPos::Center)),
                ))?;
                for c in 0..cols {
                    let f = &frames[c * dim..(c + 1) * dim];
                    for y in 0..self.height {
                        for x in 0..self.width {
                            let at = |ch: usize| {
                                let v = f[ch * plane + y * self.width + x];
                                (v.clamp(0.0, 1.0) * 255.0).round() as u8
                            };
                            let rgb = if self.channels == 3 {
                                RGBColor(at(0), at(1), at(2))
                            } else {
                                RGBColor(at(0), at(0), at(0))
                            };
                            let (px, py, z) = self.pixel(r, c, y, x);
                            let (px, py, z) = (px as i32, py as i32, z as i32);
                            root.draw(&Rectangle::new([(px, py), (px + z, py + z)], rgb.filled()))?;
                        }
                    }
                }
            }
            let ly = (TOP + rows as u32 * (fh + GAP) + 4) as i32;
            for (c, label) in self.columns.iter().enumerate() {
                let x0 = NAMES + c as u32 * (fw + GAP);
                root.draw(&Text::new(
                    label.as_str(),
                    ((x0 + fw / 2) as i32, ly),
                    text(14).pos(Pos::new(HPos::Center, VPos::Top)),
                ))?;
            }
            Ok(())
        })
    }
}
