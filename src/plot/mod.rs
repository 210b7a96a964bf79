//! Pictures a person can read: every PNG forcing writes has a title,
//! labelled axes with ticks and, where colour carries a value, a colour bar.
//!
//! Drawing is plotters' bitmap backend into an RGB buffer, encoded by the
//! `png` crate and written through a temporary file and a rename. Text comes
//! from a font embedded in the binary (`assets/fonts`, a subset of DejaVu
//! Sans) through ab_glyph, so a machine without fontconfig or system fonts
//! draws the same pixels. plotters' ab_glyph drawing drops each glyph's left
//! side bearing; the shipped font's glyph boxes start at x = 0
//! (`assets/fonts/prepare_font.py`), so letters stay evenly spaced.
//!
//! - [`loss_curve`]: a training loss over steps, log scale.
//! - [`Heatmap`]: a modality × step grid of scores with a colour bar.
//! - [`time_panels`]: stacked time series sharing a time axis.
//! - [`xy_panels`]: curves of y against x, panels side by side.
//! - [`FrameGrid`]: labelled rows of camera frames.

mod frames;
mod heatmap;
mod lines;

pub use frames::FrameGrid;
pub use heatmap::{colour, Heatmap};
pub use lines::{
    loss_curve, panels_size, time_panels, xy_panels, Panel, Series, XyPanel, XySeries, LOSS_SIZE,
};

use crate::error::{Error, Result};
use plotters::prelude::*;
use std::path::Path;

/// The family every text style names; registered once with the embedded font.
const FONT: &str = "sans-serif";
const FONT_BYTES: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-subset.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are compiled in, and tests/plot.rs checks that titles
        // and labels are drawn; a failure would only leave text out.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES);
    });
}

/// A text style in the embedded font at `size` pixels. Sizes are even:
/// plotters' ab_glyph drawing truncates `size / 2 + top` toward zero, so an
/// odd size sets glyphs that rise above half the size (digits) half a pixel
/// off those that do not (a full stop), by one pixel after rounding.
fn text(size: u32) -> TextStyle<'static> {
    debug_assert!(size.is_multiple_of(2), "odd text size {size}");
    (FONT, size).into_font().color(&BLACK)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draws a `w × h` picture with `draw` and writes it to `path` as an RGB PNG.
fn render(
    path: &Path,
    (w, h): (u32, u32),
    draw: impl FnOnce(&Area) -> std::result::Result<(), Box<dyn std::error::Error>>,
) -> Result<()> {
    let px = draw_rgb((w, h), draw)
        .map_err(|e| Error::Msg(format!("{}: cannot draw the plot ({e})", path.display())))?;
    save_png(path, (w, h), &px)
}

/// The pixels of a `w × h` picture drawn on white.
fn draw_rgb(
    (w, h): (u32, u32),
    draw: impl FnOnce(&Area) -> std::result::Result<(), Box<dyn std::error::Error>>,
) -> std::result::Result<Vec<u8>, Box<dyn std::error::Error>> {
    register_font();
    let mut px = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut px, (w, h)).into_drawing_area();
        draw(&root)?;
        root.present()?;
    }
    Ok(px)
}

fn save_png(path: &Path, (w, h): (u32, u32), px: &[u8]) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let err = |e: png::EncodingError| {
            Error::Msg(format!("{}: cannot encode PNG ({e})", path.display()))
        };
        let mut wr = enc.write_header().map_err(err)?;
        wr.write_image_data(px).map_err(err)?;
    }
    crate::tensors::write_atomic(path, &bytes)
}

/// A tick or colour-bar number in at most four significant digits.
pub fn number(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        return format!("{v:.1e}");
    }
    let digits = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}
