//! A rows × columns grid of scores (modalities × steps), white through
//! orange to dark red, each cell printed with its value, a colour bar with
//! ticks on the right and an optional framed cell (the injected anomaly).

use super::{number, render, text};
use crate::ensure;
use crate::error::Result;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

/// A heatmap to draw: `values [rows, cols]` row-major, `rows` names the
/// rows (top to bottom), columns are steps `first_step..`.
pub struct Heatmap<'a> {
    pub title: &'a str,
    pub values: &'a [f32],
    pub rows: &'a [String],
    /// The step of column 0.
    pub first_step: usize,
    /// What a column is (x axis title), e.g. "step".
    pub col_label: &'a str,
    /// What the colour measures (the colour bar's title).
    pub value_label: &'a str,
    /// (row, col) of a cell to frame in black.
    pub mark: Option<(usize, usize)>,
}

const CELL_W: u32 = 48;
const CELL_H: u32 = 34;
const TOP: u32 = 46;
const BOTTOM: u32 = 56;
/// The y axis title's column, left of the row names.
const AXIS_TITLE: u32 = 30;
const NAME_PAD: u32 = 10;
const BAR_GAP: u32 = 24;
const BAR_W: u32 = 18;
const BAR_RIGHT: u32 = 96;

/// The colour of `t ∈ [0, 1]` (clamped): white, orange at ½, dark red at 1.
pub fn colour(t: f32) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let stops = [
        [255.0, 255.0, 255.0],
        [253.0, 141.0, 60.0],
        [128.0, 0.0, 38.0],
    ];
    let (a, b, u) = if t < 0.5 {
        (stops[0], stops[1], t * 2.0)
    } else {
        (stops[1], stops[2], t * 2.0 - 1.0)
    };
    std::array::from_fn(|i| (a[i] + (b[i] - a[i]) * u).round() as u8)
}

impl Heatmap<'_> {
    fn cols(&self) -> usize {
        self.values.len() / self.rows.len().max(1)
    }

    /// The width the row names take, measured in the embedded font.
    fn names_w(&self) -> u32 {
        super::register_font();
        let widest = self
            .rows
            .iter()
            .map(|n| {
                plotters::style::FontDesc::new(super::FONT.into(), 14.0, FontStyle::Normal)
                    .box_size(n)
                    .map(|(w, _)| w)
                    .unwrap_or(8 * n.len() as u32)
            })
            .max()
            .unwrap_or(0);
        widest + NAME_PAD
    }

    fn grid_x0(&self) -> u32 {
        AXIS_TITLE + self.names_w()
    }

    /// The picture's width and height in pixels.
    pub fn size(&self) -> (u32, u32) {
        let grid_w = self.cols() as u32 * CELL_W;
        (
            self.grid_x0() + grid_w + BAR_GAP + BAR_W + BAR_RIGHT,
            TOP + self.rows.len() as u32 * CELL_H + BOTTOM,
        )
    }

    /// The pixel rectangle `[x0, x1) × [y0, y1)` of cell (row, col); cells
    /// are drawn one pixel inside it, so neighbours keep a white gap.
    pub fn cell(&self, row: usize, col: usize) -> (u32, u32, u32, u32) {
        let x0 = self.grid_x0() + col as u32 * CELL_W;
        let y0 = TOP + row as u32 * CELL_H;
        (x0, y0, x0 + CELL_W, y0 + CELL_H)
    }

    /// The colour scale: 0 (or the least value, if negative) to the largest.
    fn scale(&self) -> (f32, f32) {
        let finite = self.values.iter().copied().filter(|v| v.is_finite());
        let lo = finite.clone().fold(0.0f32, f32::min);
        let hi = finite.fold(lo, f32::max);
        (lo, if hi > lo { hi } else { lo + 1.0 })
    }

    /// Draws the heatmap to `path` (a PNG of [`Heatmap::size`]).
    pub fn write(&self, path: &Path) -> Result<()> {
        let (rows, cols) = (self.rows.len(), self.cols());
        ensure!(
            rows > 0 && cols > 0 && rows * cols == self.values.len(),
            "{}: {} values do not fill {rows} rows of at least one column",
            path.display(),
            self.values.len()
        );
        // A picture far wider than a screen reads no better; refuse it
        // rather than allocate it.
        ensure!(
            rows <= 64 && cols <= 200,
            "{}: a {rows} × {cols} heatmap is too large to draw (at most 64 × 200)",
            path.display()
        );
        if let Some((r, c)) = self.mark {
            ensure!(
                r < rows && c < cols,
                "{}: marked cell ({r}, {c}) is outside {rows} × {cols}",
                path.display()
            );
        }
        let (w, h) = self.size();
        let (lo, hi) = self.scale();
        let t_of = |v: f32| (v - lo) / (hi - lo);
        render(path, (w, h), |root| {
            root.fill(&WHITE)?;
            root.draw(&Text::new(
                self.title,
                (w as i32 / 2, 12),
                text(20).pos(Pos::new(HPos::Center, VPos::Top)),
            ))?;
            let x0 = self.grid_x0() as i32;
            let grid_w = (cols as u32 * CELL_W) as i32;
            let grid_h = (rows as u32 * CELL_H) as i32;
            let top = TOP as i32;
            for r in 0..rows {
                let (_, y0, _, y1) = self.cell(r, 0);
                root.draw(&Text::new(
                    self.rows[r].as_str(),
                    (x0 - NAME_PAD as i32 / 2 - 2, (y0 + y1) as i32 / 2),
                    text(14).pos(Pos::new(HPos::Right, VPos::Center)),
                ))?;
                for c in 0..cols {
                    let v = self.values[r * cols + c];
                    let (cx0, cy0, cx1, cy1) = self.cell(r, c);
                    let t = t_of(v);
                    let [cr, cg, cb] = colour(t);
                    root.draw(&Rectangle::new(
                        [
                            (cx0 as i32 + 1, cy0 as i32 + 1),
                            (cx1 as i32 - 1, cy1 as i32 - 1),
                        ],
                        RGBColor(cr, cg, cb).filled(),
                    ))?;
                    let ink = if t > 0.6 { WHITE } else { BLACK };
                    let label = if v.is_finite() {
                        number(v as f64)
                    } else {
                        "–".into()
                    };
                    root.draw(&Text::new(
                        label,
                        ((cx0 + cx1) as i32 / 2, (cy0 + cy1) as i32 / 2),
                        text(10)
                            .color(&ink)
                            .pos(Pos::new(HPos::Center, VPos::Center)),
                    ))?;
                }
            }
            // Step ticks under the columns, then the axis titles.
            for c in 0..cols {
                let (cx0, _, cx1, _) = self.cell(0, c);
                let xm = (cx0 + cx1) as i32 / 2;
                let yb = top + grid_h;
                root.draw(&PathElement::new(vec![(xm, yb), (xm, yb + 5)], BLACK))?;
                root.draw(&Text::new(
                    (self.first_step + c).to_string(),
                    (xm, yb + 8),
                    text(14).pos(Pos::new(HPos::Center, VPos::Top)),
                ))?;
            }
            root.draw(&Text::new(
                self.col_label,
                (x0 + grid_w / 2, top + grid_h + 30),
                text(16).pos(Pos::new(HPos::Center, VPos::Top)),
            ))?;
            root.draw(&Text::new(
                "modality",
                (8, top + grid_h / 2),
                text(16)
                    .transform(FontTransform::Rotate270)
                    .pos(Pos::new(HPos::Center, VPos::Top)),
            ))?;
            if let Some((r, c)) = self.mark {
                let (cx0, cy0, cx1, cy1) = self.cell(r, c);
                for k in 0..2 {
                    root.draw(&Rectangle::new(
                        [
                            (cx0 as i32 - k, cy0 as i32 - k),
                            (cx1 as i32 + k, cy1 as i32 + k),
                        ],
                        BLACK.stroke_width(1),
                    ))?;
                }
            }
            // The colour bar: one row of pixels per step of the scale, top = high.
            let bx = x0 + grid_w + BAR_GAP as i32;
            for y in 0..grid_h {
                let t = 1.0 - y as f32 / (grid_h - 1).max(1) as f32;
                let [cr, cg, cb] = colour(t);
                root.draw(&PathElement::new(
                    vec![(bx, top + y), (bx + BAR_W as i32 - 1, top + y)],
                    RGBColor(cr, cg, cb),
                ))?;
            }
            root.draw(&Rectangle::new(
                [(bx - 1, top - 1), (bx + BAR_W as i32, top + grid_h)],
                BLACK.stroke_width(1),
            ))?;
            let ticks = 4;
            for k in 0..=ticks {
                let y = top + grid_h - 1 - (k * (grid_h - 1)) / ticks;
                let v = lo + (hi - lo) * k as f32 / ticks as f32;
                let xr = bx + BAR_W as i32;
                root.draw(&PathElement::new(vec![(xr, y), (xr + 4, y)], BLACK))?;
                root.draw(&Text::new(
                    number(v as f64),
                    (xr + 7, y),
                    text(12).pos(Pos::new(HPos::Left, VPos::Center)),
                ))?;
            }
            root.draw(&Text::new(
                self.value_label,
                (w as i32 - 6, top + grid_h / 2),
                text(14)
                    .transform(FontTransform::Rotate90)
                    .pos(Pos::new(HPos::Center, VPos::Top)),
            ))?;
            Ok(())
        })
    }
}
